"""Every abnormal end of `crhil execute` is the same safe end, through the CLI.

SIGINT, SIGTERM and SIGHUP mid-run, a stop requested before motion, and a
run that misses its goal: each gives its documented exit code, and the log
says the same (``end`` event reason and exit code) and is complete.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import can
import numpy as np
import pytest

from crhil.execution.executor import EXIT_CODES, StopReason
from crhil.records.run_log import RunLog, read_run_log
from firmware_interface.protocol import Codec, Command, HostState
from tests.conftest import PLANS, _crhil_command, signal_while_executing

_CODEC = Codec()


def decoded_tx(log: RunLog) -> list[tuple[int, str, dict]]:
    """(t_ns, message name, signals) of every frame the host sent, in order."""
    out = []
    for f in log.frames():
        if f["direction"] != "tx":
            continue
        msg = can.Message(arbitration_id=f["arbitration_id"], is_extended_id=f["is_extended_id"],
                          data=bytes.fromhex(f["data"]))
        d = _CODEC.decode(msg)
        out.append((f["t_ns"], d.name, d.signals))
    return out


def commands(log: RunLog) -> list[Command]:
    return [Command(int(s["Command"])) for _, name, s in decoded_tx(log) if name == "HostCommand"]


def end_event(log: RunLog) -> dict:
    ends = [e for e in log.payloads("/events") if e["kind"] == "end"]
    assert len(ends) == 1 and log.end() == ends[0], ends
    return ends[0]


def tension_rate_in_ramps(log: RunLog) -> float:
    """Largest tendon tension rate [N/s] between consecutive ramp setpoints.

    Over the ramp's own time (``t_s``): the log time of a real-time run is
    when each frame left, which jitters by a few ms against its deadline.
    """
    starts = [t for t, e in log.messages["/events"] if e["kind"] == "ramp_down"]
    if not starts:
        return 0.0
    sp = [(p["t_s"], np.asarray(p["tensions_n"])) for t, p in log.messages["/setpoints"] if t >= starts[0]]
    rates = [np.max(np.abs(b - a)) / (tb - ta) for (ta, a), (tb, b) in zip(sp, sp[1:], strict=False) if tb > ta]
    return float(max(rates, default=0.0))


def assert_safe_end(log: RunLog, exit_code: int, *, enabled: bool = True) -> dict:
    """The log of a run that ended with ``exit_code``: complete, its end says the same, the drives safe."""
    assert log.complete, "no footer"
    end = end_event(log)
    assert EXIT_CODES[StopReason(end["reason"])] == exit_code == end["exit_code"], end
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert kinds[-2:] == ["end", "summary"], kinds[-5:]
    summary = log.payloads("/events")[-1]["summary"]
    assert summary["exit_code"] == exit_code and summary["reason"] == end["reason"]
    cmds = commands(log)
    assert cmds[-1] is Command.DISABLE, cmds
    if not enabled:
        assert Command.ENABLE not in cmds
        return end
    assert Command.ENABLE in cmds
    # A ramp to zero tension, heartbeat STOPPING throughout, feedback logged meanwhile, then DISABLE.
    assert "ramp_down" in kinds
    assert np.allclose(log.payloads("/setpoints")[-1]["tensions_n"], 0.0, atol=1e-9)
    ramp_t = next(t for t, e in log.messages["/events"] if e["kind"] == "ramp_down")
    tx = decoded_tx(log)
    last_setpoint_t = max(t for t, name, _ in tx if name == "TensionSetpoint")
    # In bus order: from the first STOPPING heartbeat to DISABLE, every
    # heartbeat is STOPPING, one per ramp setpoint (DISABLE's own wait for
    # DISABLED beats IDLE after it).
    beats = [(i, t, HostState(int(s["HostState"]))) for i, (t, name, s) in enumerate(tx) if name == "HostHeartbeat"]
    first = next(i for i, _, b in beats if b is HostState.STOPPING)
    assert tx[first][0] >= ramp_t
    disable_i = next(i for i, (_, name, s) in enumerate(tx)
                     if i > first and name == "HostCommand" and int(s["Command"]) == Command.DISABLE)
    ramp_beats = [b for i, _, b in beats if first <= i < disable_i]
    assert all(b is HostState.STOPPING for b in ramp_beats), set(ramp_beats)
    assert all(b is not HostState.RUNNING for i, _, b in beats if i > first)
    ramp_setpoints = sum(t >= ramp_t for t, _ in log.messages["/setpoints"])
    assert len(ramp_beats) >= ramp_setpoints - 1
    disable_t = max(t for t, name, s in tx if name == "HostCommand" and int(s["Command"]) == Command.DISABLE)
    assert disable_t >= last_setpoint_t
    robot = log.config()["robot"]
    assert tension_rate_in_ramps(log) <= robot["max_tension_rate_n_per_s"] * 1.01
    return end


@pytest.mark.parametrize("signum,code,word", [
    (signal.SIGINT, 130, "interrupted"),
    (signal.SIGTERM, 143, "terminated"),
    (signal.SIGHUP, 129, "hung up"),
])
def test_a_signal_mid_run_ends_safe_with_its_exit_code(tmp_path, signum, code, word) -> None:
    log_path = tmp_path / "run.mcap"
    proc = subprocess.Popen([*_crhil_command(), "execute", str(PLANS / "scenario2.mcap"), "--sim",
                             "--log", str(log_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        head = signal_while_executing(proc, signum)
        _, err = proc.communicate(timeout=120)
        err = head + err
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert word in err.strip().splitlines()[-1]
    log = read_run_log(log_path)
    end = assert_safe_end(log, code)
    assert end["reason"] == {130: "interrupted", 143: "terminated", 129: "hangup"}[code]
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert kinds.index("execute") < kinds.index("stop") < kinds.index("ramp_down") < kinds.index("end")


def test_a_stop_requested_before_motion_never_enables_the_drives(tmp_path, monkeypatch, capsys) -> None:
    from crhil.cli import main
    from crhil.execution.executor import Executor

    prepare = Executor._prepare

    def prepare_then_interrupt(self):  # type: ignore[no-untyped-def]
        traj = prepare(self)
        os.kill(os.getpid(), signal.SIGINT)  # handled by crhil's handler: a stop request
        return traj

    monkeypatch.setattr(Executor, "_prepare", prepare_then_interrupt)
    log_path = tmp_path / "run.mcap"
    # Whatever held SIGINT before (Python's handler, or SIG_IGN in a shell's background job).
    before = signal.getsignal(signal.SIGINT)
    code = main(["execute", str(PLANS / "scenario2.mcap"), "--sim", "--fast", "--log", str(log_path), "--json"])
    assert code == 130
    s = json.loads(capsys.readouterr().out)
    assert s["reason"] == "interrupted" and not s["completed"]
    log = read_run_log(log_path)
    assert_safe_end(log, 130, enabled=False)
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert "enabled" not in kinds and "ramp_down" not in kinds
    assert not log.payloads("/setpoints")
    assert signal.getsignal(signal.SIGINT) is before  # crhil's handler is gone, the previous one back


def test_a_stop_while_enabling_ramps_down_from_the_measured_state(tmp_path, monkeypatch, capsys) -> None:
    from crhil.cli import main
    from firmware_interface.driver import HostDriver

    enable = HostDriver.enable

    def enable_then_interrupt(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        enable(self, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(HostDriver, "enable", enable_then_interrupt)
    log_path = tmp_path / "run.mcap"
    code = main(["execute", str(PLANS / "scenario2.mcap"), "--sim", "--fast", "--log", str(log_path), "--json"])
    assert code == 130
    log = read_run_log(log_path)
    assert_safe_end(log, 130)
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert "approach" not in kinds and "enabled" in kinds
    # The ramp starts where the drives hold: the tensions measured before ENABLE.
    first = np.asarray(log.payloads("/setpoints")[0]["tensions_n"])
    measured = np.asarray(log.payloads("/feedback")[0]["tensions_n"])
    assert np.max(np.abs(first - measured)) < 0.5 and np.max(first) > 1.0


def test_a_run_that_misses_the_goal_says_by_how_much(run_crhil, scenario2_plan, tmp_path) -> None:
    # The true robot is 20 % stiffer than the plan's: the same tensions bend it less.
    from crhil.execution.plan_view import ExecutionPlan

    e = ExecutionPlan.from_plan_file(scenario2_plan).robot.youngs_modulus_pa
    rig = tmp_path / "rig.toml"
    rig.write_text(f"[rig.robot]\nyoungs_modulus_pa = {1.2 * e!r}\n")
    log_path = tmp_path / "run.mcap"
    out = run_crhil("execute", scenario2_plan, "--sim", "--fast", "--rig", rig, "--no-estimator",
                    "--log", log_path, "--json")
    assert out.returncode == 7, out.stderr
    s = json.loads(out.stdout)
    assert s["completed"] is False and s["reason"] == "goal_missed" and s["exit_code"] == 7
    assert s["final_tip_error_mm"] > 1.0
    assert f"{s['final_tip_error_mm']:.2f} mm from the goal" in s["message"]
    assert f"{s['final_tip_error_mm'] - 1.0:.2f} mm beyond" in s["message"]
    assert "goal_missed" in out.stderr.strip().splitlines()[-1]
    assert_safe_end(read_run_log(log_path), 7)


def test_a_plan_with_an_out_of_limit_waypoint_is_refused_before_moving(run_crhil, scenario2, tmp_path) -> None:
    # A plan file whose middle waypoint asks for more tension than the robot allows.
    import dataclasses

    from crhil import __version__
    from crhil.model import StaticsModel
    from crhil.planning import config_from_mapping, plan
    from crhil.records.plan_file import write_plan

    model = StaticsModel(scenario2.robot, scenario2.world, n_steps=scenario2.n_steps)
    result = plan(model, scenario2.start, [scenario2.goal], config_from_mapping(scenario2.planner),
                  rng=np.random.default_rng(0), seed=0, clock=time.perf_counter)
    assert result.success
    k = len(result.path) // 2
    # An extra continuation point inside an edge (node_id -1): the file stays consistent with its tree.
    bad = dataclasses.replace(result.path[k], node_id=-1, tau=np.array([scenario2.robot.max_tension_n + 20.0,
                                                                        *result.path[k].tau[1:]]))
    result = dataclasses.replace(result, path=(*result.path[:k + 1], bad, *result.path[k + 1:]))
    k += 1
    plan_path = tmp_path / "over.mcap"
    write_plan(plan_path, result, robot=scenario2.robot.fingerprint(), problem=scenario2.as_dict(),
               backbones_m=[model.shape(w.lam, w.tau).positions_m for w in result.path], crhil_version=__version__)
    log_path = tmp_path / "run.mcap"
    out = run_crhil("execute", plan_path, "--sim", "--fast", "--log", log_path, "--json")
    assert out.returncode == 4, out.stderr
    s = json.loads(out.stdout)
    assert s["reason"] == "limit_breach" and not s["completed"]
    assert "before moving" in s["message"] and f"waypoint {k}" in s["message"]
    log = read_run_log(log_path)
    assert_safe_end(log, 4, enabled=False)
    assert end_event(log)["reason"] == "limit_breach"


def test_a_non_finite_reading_mid_run_ends_safe(tmp_path, monkeypatch, capsys) -> None:
    # A reading that turns NaN (a corrupt calibration, a driver bug) after the
    # feedback was trusted: the run stops (exit 3) through the same safe end.
    from crhil.cli import main
    from crhil.execution.control import ControlCycle

    measured = ControlCycle.measured
    first_ns: list[int] = []

    def corrupted(self):  # type: ignore[no-untyped-def]
        tensions, excursions, length = measured(self)
        first_ns[:] = first_ns or [self.clock.now_ns()]
        if self.clock.now_ns() - first_ns[0] > 2_000_000_000:
            tensions = np.array([np.nan, *tensions[1:]])
        return tensions, excursions, length

    monkeypatch.setattr(ControlCycle, "measured", corrupted)
    log_path = tmp_path / "run.mcap"
    code = main(["execute", str(PLANS / "scenario2.mcap"), "--sim", "--fast", "--log", str(log_path), "--json"])
    s = json.loads(capsys.readouterr().out)
    assert code == 3 and s["reason"] == "bad_feedback", s["message"]
    assert "non-finite feedback" in s["message"]
    log = read_run_log(log_path)
    assert_safe_end(log, 3)
    # Logged as null, not NaN: the log stays strict JSON.
    assert any(p["tensions_n"][0] is None for p in log.payloads("/feedback"))


def test_crhil_sim_stops_cleanly_on_sighup(tmp_path) -> None:
    # The emulator drives no motors: a closed terminal ends it the way Ctrl-C
    # and SIGTERM do, with its counters printed.
    signum = signal.SIGHUP
    proc = subprocess.Popen([*_crhil_command(), "sim", "--interface", "virtual", "--channel", "sighup-test"],
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        assert "Ctrl-C stops" in proc.stderr.readline()
        time.sleep(0.2)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped; frames received" in err and "Traceback" not in err


_CALIBRATE_SIGTERM = """
import json, os, signal, sys
import calibration.session as cs
import calibration.simulated as simulated
from crhil.cli import main

moves = []
move_to = cs.RigSession.move_to

def move_then_terminate(self, *args, **kwargs):
    moves.append(1)
    if len(moves) == 3:  # mid-routine, the drives enabled and under tension
        os.kill(os.getpid(), signal.SIGTERM)
    return move_to(self, *args, **kwargs)

cs.RigSession.move_to = move_then_terminate
seen = {}
close = simulated.SimulatedCalibrationRig.close

def close_and_look(self):
    truth = self.control.truth()
    seen["states"] = [s.name for s in truth.states]
    seen["tensions_n"] = truth.tensions_n.tolist()
    close(self)

simulated.SimulatedCalibrationRig.close = close_and_look
code = main(["calibrate", "all", "--sim", "--fast", "-o", sys.argv[1]])
print(json.dumps({"code": code, "moves": len(moves), **seen}))
"""


def test_sigterm_during_calibration_stops_the_rig_safely(tmp_path) -> None:
    import sys

    out_path = tmp_path / "cal.toml"
    proc = subprocess.run([sys.executable, "-c", _CALIBRATE_SIGTERM, str(out_path)], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["code"] == 143 and r["moves"] > 3  # the safe stop moved to zero tension itself
    assert "stopped by SIGTERM" in proc.stderr.strip().splitlines()[-1]
    assert "ENABLED" not in r["states"] and max(r["tensions_n"]) < 0.05
    assert not out_path.exists()
