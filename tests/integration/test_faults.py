"""Faults rehearsed from a RIG.toml's [faults] table, through `crhil execute --sim --fast`.

Whatever the fault, a run either completes or stops safe, with an exit code
from the documented set and the log's end reason saying the same.
"""

from __future__ import annotations

import json
import subprocess
from typing import Any

import pytest

from crhil.records.run_log import read_run_log
from tests.integration.test_safe_end import assert_safe_end, end_event

SAFE_CODES = {0, 3, 4, 6, 7}


def _execute(run_crhil, plan, tmp_path, rig_text: str, name: str = "run"):
    rig = tmp_path / f"{name}.toml"
    rig.write_text(rig_text)
    log_path = tmp_path / f"{name}.mcap"
    out = run_crhil("execute", plan, "--sim", "--fast", "--rig", rig, "--log", log_path, "--json")
    assert "Traceback" not in out.stderr, out.stderr
    return out, log_path


def _execute_at_once(plan, tmp_path, rig_texts: dict[str, str]) -> dict[str, tuple[Any, Any]]:
    """``crhil execute --sim --fast`` for every rig at the same time (separate processes, deterministic
    each): name -> (completed process, log path). The runs share nothing; run side by side, they take
    the time of about one on a machine with a core to spare."""
    from tests.conftest import _crhil_command

    procs = {}
    for name, text in rig_texts.items():
        rig = tmp_path / f"{name}.toml"
        rig.write_text(text)
        log_path = tmp_path / f"{name}.mcap"
        args = [*_crhil_command(), "execute", str(plan), "--sim", "--fast", "--rig", str(rig), "--log", str(log_path),
                "--json"]
        procs[name] = (subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), log_path)
    results = {}
    try:
        for name, (proc, log_path) in procs.items():
            stdout, stderr = proc.communicate(timeout=600)
            results[name] = (subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), log_path)
    finally:
        for proc, _ in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for out, _ in results.values():
        assert "Traceback" not in out.stderr, out.stderr
    return results


@pytest.mark.slow
@pytest.mark.parametrize("loss", [0.05, 0.2])
def test_frame_loss_up_to_a_fifth_of_the_frames_still_completes(scenario2_plan, tmp_path, loss) -> None:
    # Each run is deterministic (simulated clock, seeded loss): on these four seeds every run
    # completes, at 5 % and at 20 % loss, with the drives' safe end.
    runs = _execute_at_once(scenario2_plan, tmp_path, {
        f"seed{seed}": f"[rig]\nseed = {seed}\n\n[faults]\nframe_loss = {loss}\n" for seed in range(4)})
    for seed in range(4):
        out, log_path = runs[f"seed{seed}"]
        assert out.returncode == 0, (seed, out.returncode, out.stderr)
        s = json.loads(out.stdout)
        assert s["limit_violations"] == 0, (seed, s["message"])
        assert s["exit_code"] == 0 and s["completed"]
        log = read_run_log(log_path)
        assert_safe_end(log, 0)
        # The loss really happened, at about the rate asked for.
        total = s["emulator_frames_received"] + s["emulator_frames_sent"] + s["emulator_frames_dropped"]
        assert 0.5 * loss < s["emulator_frames_dropped"] / total < 1.5 * loss
        assert log.config()["run"]["rig"]["faults"]["frame_loss"] == loss


@pytest.mark.parametrize("fault,node,code,word", [
    ("reset", "tendon1", 3, "tendon1"),
    ("silence", "tendon2", 3, "tendon2"),
])
def test_a_timed_drive_fault_stops_safe(run_crhil, scenario2_plan, tmp_path, fault, node, code, word) -> None:
    out, log_path = _execute(run_crhil, scenario2_plan, tmp_path,
                             f'[faults]\n{fault} = {{ node = "{node}", at_s = 2.0 }}\n')
    assert out.returncode == code, out.stderr
    s = json.loads(out.stdout)
    assert word in s["message"] and s["limit_violations"] == 0
    assert [(f["kind"], f["node"]) for f in s["faults_injected"]] == [(fault, node)]
    log = read_run_log(log_path)
    assert_safe_end(log, code)
    assert end_event(log)["reason"] in ("driver_fault", "node_silent")


def test_a_stuck_load_cell_ends_safe(run_crhil, scenario2_plan, tmp_path) -> None:
    out, log_path = _execute(run_crhil, scenario2_plan, tmp_path,
                             '[faults]\nstuck_load_cell = [{ node = "tendon0", at_s = 2.0 }]\ndelay_s = 0.002\n')
    assert out.returncode in SAFE_CODES, out.stderr
    s = json.loads(out.stdout)
    assert s["limit_violations"] == 0
    assert_safe_end(read_run_log(log_path), out.returncode)


@pytest.mark.parametrize("text,key", [
    ("[faults]\nframe_loss = 1.5\n", "faults.frame_loss"),
    ("[faults]\nframe_loss = \"lots\"\n", "faults.frame_loss"),
    ("[faults]\ndelay_s = -0.1\n", "faults.delay_s"),
    ("[faults]\njitter_s = 0.1\n", "faults.jitter_s"),
    ('[faults]\nreset = { node = "tendon9", at_s = 1.0 }\n', "faults.reset.node"),
    ('[faults]\nsilence = { node = "tendon1" }\n', "faults.silence.at_s"),
    ('[faults]\nsilence = { node = "tendon1", at_s = -2 }\n', "faults.silence.at_s"),
    ('[faults]\nstuck_load_cell = { node = "elongation", at_s = 1.0 }\n', "faults.stuck_load_cell.node"),
    ('[faults]\nreset = { node = "tendon1", at_s = 1.0, when = 2 }\n', "faults.reset.when"),
    ("[faults]\nreset = 3\n", "faults.reset"),
    ("faults = 3\n", "faults"),
])
def test_bad_fault_tables_are_one_line_errors(run_crhil, scenario2_plan, tmp_path, text, key) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    out = run_crhil("execute", scenario2_plan, "--sim", "--fast", "--rig", rig)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(rig) in lines[0] and key in lines[0], lines
