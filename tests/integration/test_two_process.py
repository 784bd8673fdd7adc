"""The emulator in its own process: `crhil sim` and `crhil execute` over a real inter-process bus.

udp_multicast on loopback (TTL 0) in CI; socketcan on vcan0 where the kernel has it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from crhil.records.run_log import read_run_log
from firmware_interface.simrig import READY_PREFIX, private_multicast_channel
from tests.conftest import PLANS, _crhil_command, signal_while_executing

SCENARIO2 = PLANS / "scenario2.mcap"


def _start_sim(*args: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([*_crhil_command(), "sim", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stderr is not None
    line = proc.stderr.readline()
    if not line.startswith(READY_PREFIX):
        proc.kill()
        raise AssertionError(f"crhil sim gave no ready line: {line!r} {proc.stderr.read()}")
    return proc, line


def _stop_sim(proc: subprocess.Popen[str]) -> str:
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    return err


def _sim_counts(err: str) -> tuple[int, int]:
    """(frames received, frames sent) from `crhil sim`'s last line."""
    last = next(line for line in err.splitlines() if "stopped; frames received" in line)
    received = int(last.split("frames received ")[1].split(",")[0])
    sent = int(last.split("sent ")[1].split(",")[0])
    return received, sent


def _two_process_run(tmp_path: Path, interface: str, channel: str) -> None:
    sim, ready = _start_sim("--interface", interface, "--channel", channel, "--plan", str(SCENARIO2),
                            "--rate", "500")
    assert "feedback 500 Hz" in ready and "3 obstacles" in ready
    log_path = tmp_path / "run.mcap"
    try:
        out = subprocess.run([*_crhil_command(), "execute", str(SCENARIO2), "--interface", interface,
                              "--channel", channel, "--rate", "500", "--json", "--log", str(log_path)],
                             capture_output=True, text=True, timeout=600)
    finally:
        sim_err = _stop_sim(sim)
    assert out.returncode == 0, out.stderr
    assert f"crhil execute: CAN bus {interface}:{channel}" in out.stderr
    assert "(from --interface, --channel)" in out.stderr
    s = json.loads(out.stdout)
    assert s["completed"] and s["limit_violations"] == 0
    assert s["cycles"] > 0 and s["max_tension_n"] <= 70.0
    # Every frame either way is in the log, and the other process saw exactly what the host sent.
    assert s["frames_logged"] == s["frames_sent"] + s["frames_received"]
    log = read_run_log(log_path)
    assert log.complete and len(log.frames()) == s["frames_logged"]
    assert sum(f["direction"] == "tx" for f in log.frames()) == s["frames_sent"]
    received_by_sim, sent_by_sim = _sim_counts(sim_err)
    assert received_by_sim == s["frames_sent"]
    assert sent_by_sim >= s["frames_received"]  # it kept sending feedback until it was stopped
    config = log.config()
    assert config["run"]["interface"] == interface and config["run"]["channel"] == channel
    assert config["settings"]["rate_hz"] == 500.0


@pytest.mark.slow
def test_sim_and_execute_in_two_processes_at_500_hz_on_udp_multicast(tmp_path) -> None:
    _two_process_run(tmp_path, "udp_multicast", private_multicast_channel())


@pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(), reason="the kernel has no vcan0 here")
def test_sim_and_execute_in_two_processes_at_500_hz_on_vcan0(tmp_path) -> None:
    _two_process_run(tmp_path, "socketcan", "vcan0")


@pytest.mark.slow
def test_execute_sim_runs_the_emulator_in_its_own_process_and_counts_agree(tmp_path) -> None:
    log_path = tmp_path / "run.mcap"
    out = subprocess.run([*_crhil_command(), "execute", str(SCENARIO2), "--sim", "--json", "--log", str(log_path)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["completed"] and s["limit_violations"] == 0
    assert s["final_tip_error_source"] == "emulator ground truth"  # over the control channel
    assert s["emulator_frames_received"] == s["frames_sent"]
    assert s["emulator_frames_sent"] == s["frames_received"]
    assert s["frames_logged"] == s["frames_sent"] + s["frames_received"]
    log = read_run_log(log_path)
    sim_events = [e for e in log.payloads("/events") if e["kind"] == "sim"]
    assert "emulator process" in sim_events[0]["message"] and "udp_multicast 239.255." in sim_events[0]["message"]
    assert log.config()["run"]["interface"] == "udp_multicast"
    assert log.payloads("/truth"), "the truth recorder gets the other process's ground truth"


def _emulator_pid(log_path: Path, timeout_s: float = 120.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.2)
        if not log_path.exists():
            continue
        try:
            events = read_run_log(log_path).payloads("/events")
        except Exception:  # noqa: BLE001 — the file is being written
            continue
        kinds = [e["kind"] for e in events]
        if "execute" in kinds:
            sim = next(e for e in events if e["kind"] == "sim")
            return int(sim["message"].split("emulator process ")[1].split()[0])
    raise AssertionError("the run never started executing")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_sigterm_to_execute_sim_ramps_down_and_stops_its_emulator_process(tmp_path) -> None:
    log_path = tmp_path / "run.mcap"
    proc = subprocess.Popen([*_crhil_command(), "execute", str(SCENARIO2), "--sim", "--log", str(log_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pid = _emulator_pid(log_path)
        assert _alive(pid)
        head = signal_while_executing(proc, signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
        err = head + err
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert not _alive(pid), "the emulator process outlived crhil execute"
    log = read_run_log(log_path)
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert "ramp_down" in kinds and kinds[-1] == "summary"
    # The drives answered through the ramp-down: it ended safe, not on a silent node.
    assert np.allclose(log.payloads("/setpoints")[-1]["tensions_n"], 0.0, atol=1e-9)
    end = next(e for e in log.payloads("/events") if e["kind"] == "end")
    assert "silent" not in end["message"], end


def test_a_killed_execute_leaves_no_emulator_process_behind(tmp_path) -> None:
    log_path = tmp_path / "run.mcap"
    proc = subprocess.Popen([*_crhil_command(), "execute", str(SCENARIO2), "--sim", "--log", str(log_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        pid = _emulator_pid(log_path)
    finally:
        proc.kill()  # SIGKILL: no handler, no finally; the emulator sees its stdin close
        proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    if _alive(pid):
        os.kill(pid, signal.SIGKILL)
        raise AssertionError("the emulator process outlived a killed crhil execute")


def test_the_control_channel_injects_a_fault_in_the_other_process(tmp_path) -> None:
    from crhil.execution.executor import StopReason
    from crhil.execution.plan_view import ExecutionPlan
    from crhil.execution.session import SessionOptions, run_session

    plan = ExecutionPlan.from_plan_file(SCENARIO2)
    injected = []

    def silence_the_stage(control):  # type: ignore[no-untyped-def]
        # SimControl of the emulator process: the stage goes quiet before the host connects.
        control.silence("elongation")
        injected.append(control.truth().states)

    options = SessionOptions(sim=True, fast=False, log_path=tmp_path / "run.mcap", estimator=False)
    summary, details = run_session(plan, plan.robot, options, plan_path=SCENARIO2, on_emulator=silence_the_stage)
    assert injected and len(injected[0]) == 5
    assert summary.reason is StopReason.NODE_SILENT and summary.exit_code == 3, summary.message
    assert "elongation" in summary.message
    assert details["emulator_frames_received"] == summary.frames_sent


def test_rig_faults_fire_in_the_emulator_process(tmp_path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text('[faults]\nsilence = { node = "tendon2", at_s = 3.0 }\n')
    out = subprocess.run([*_crhil_command(), "execute", str(SCENARIO2), "--sim", "--rig", str(rig), "--json",
                          "--log", str(tmp_path / "run.mcap")], capture_output=True, text=True, timeout=600)
    assert out.returncode == 3, out.stderr
    s = json.loads(out.stdout)
    assert s["reason"] == "node_silent" and "tendon2" in s["message"]
    assert [(f["kind"], f["node"]) for f in s["faults_injected"]] == [("silence", "tendon2")]
    assert s["faults_injected"][0]["t_s"] >= 3.0


def test_placing_the_robot_on_another_branch_through_the_control_channel(bar, tmp_path) -> None:
    # The plan starts on the bar's goal branch; the operator left the rod on the start branch (same tau).
    from crhil.execution.executor import StopReason
    from crhil.execution.plan_view import ExecutionPlan
    from crhil.execution.session import SessionOptions, run_session
    from crhil.model import StaticsModel

    model = StaticsModel(bar.robot, bar.world)
    start = model.solve(np.array(bar.start.tau), bar.start.lambda_guess)
    goal = model.solve(np.array(bar.goal.tau), bar.goal.lambda_guess)
    plan = ExecutionPlan.through([goal, goal], robot=bar.robot, world=bar.world, source="wrong-branch")
    truths = []

    def push_onto_the_start_branch(control):  # type: ignore[no-untyped-def]
        truths.append(control.truth().tip_position_m)
        control.place(start.lam)
        truths.append(control.truth().tip_position_m)

    options = SessionOptions(sim=True, fast=False, log_path=tmp_path / "run.mcap", estimator=False)
    summary, _ = run_session(plan, plan.robot, options, plan_path=tmp_path / "p.mcap",
                             on_emulator=push_onto_the_start_branch)
    assert np.linalg.norm(truths[0] - goal.tip_position_m) < 1e-4
    assert np.linalg.norm(truths[1] - start.tip_position_m) < 1e-4
    assert summary.reason is StopReason.START_MISMATCH and summary.exit_code == 5, summary.message


def test_the_host_builds_the_emulator_process_plant_model_before_spawning_it() -> None:
    # A first run for a world must not compile in the child while the host
    # waits for its ready line (a busy machine outlasted the wait).
    from crhil.model import World
    from crhil.model.statics import StaticsModel, backend_for
    from firmware_interface.rig import RigParameters
    from firmware_interface.simrig import prepare_plant_model

    rig = RigParameters(world=World())
    prepare_plant_model(rig)
    backend = backend_for(StaticsModel(rig.robot, rig.world, n_steps=rig.n_steps).layout)
    if not backend.compiled:
        pytest.skip("no C compiler: the model runs on the CasADi VM, nothing to build")
    for kind in ("solve", "full", "stability"):
        assert backend._target(kind).exists(), kind


def test_a_real_time_hosts_emulator_process_runs_below_its_cycle() -> None:
    # The drives are another machine's: at the cycle's priority the emulator's
    # threads could hold both cores while the cycle waits.
    from crhil.execution.realtime import EMULATOR_PRIORITY, REALTIME_PRIORITY, WORKER_PRIORITY
    from firmware_interface.rig import RigParameters
    from firmware_interface.simrig import EmulatorProcess

    assert EMULATOR_PRIORITY < WORKER_PRIORITY < REALTIME_PRIORITY
    with EmulatorProcess(RigParameters(), fifo_priority=EMULATOR_PRIORITY) as process:
        notice = next(line for line in process.stderr_lines if "SCHED_FIFO" in line)
        if "not real-time scheduled" in notice:
            pytest.skip(f"no real-time scheduling here: {notice}")
        assert os.sched_getscheduler(process.pid) == os.SCHED_FIFO
        assert os.sched_getparam(process.pid).sched_priority == EMULATOR_PRIORITY
        tasks = Path(f"/proc/{process.pid}/task")
        for tid in (int(t.name) for t in tasks.iterdir()):
            assert os.sched_getparam(tid).sched_priority == EMULATOR_PRIORITY, f"thread {tid}"


def test_crhil_sim_refuses_an_out_of_range_fifo_priority() -> None:
    proc = subprocess.run([*_crhil_command(), "sim", "--fifo-priority", "0", "--duration", "1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == "crhil: error: --fifo-priority must be in [1, 99], got 0"
