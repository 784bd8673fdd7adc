"""Calibration applied by `crhil execute`: a mis-parameterized rig ends closer to the goal."""

from __future__ import annotations

import json

import pytest

RIG_TOML = """\
[rig]
load_cell_offset_n = [0.3, -0.25, 0.12, -0.4]
load_cell_gain = [1.03, 0.97, 1.05, 0.955]
load_cell_noise_n = 0.02
spool_radius_m = [0.0051, 0.0049, 0.00505, 0.00497]
nominal_spool_radius_m = 0.005
tendon_slack_m = [0.001, 0.002, 0.0, 0.0015]
slack_taut_tension_n = 0.5
seed = 7
"""


@pytest.mark.slow
def test_calibration_brings_the_tip_closer_to_the_goal(run_crhil, tmp_path) -> None:
    import subprocess

    from tests.conftest import PLANS, _crhil_command

    plan = PLANS / "bar.mcap"
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG_TOML)
    cal = tmp_path / "calibration.toml"

    def execute(name: str, *extra: object) -> subprocess.Popen[str]:
        return subprocess.Popen([*_crhil_command(), "execute", str(plan), "--sim", "--fast", "--rig", str(rig),
                                 *map(str, extra), "--log", str(tmp_path / f"{name}.mcap"), "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    # The uncalibrated run needs no calibration: it runs beside the calibration, not after it.
    procs = {"plain": execute("plain")}
    try:
        out = run_crhil("calibrate", "all", "--sim", "--fast", "--rig", rig, "-o", cal, "--json", timeout=300)
        assert out.returncode == 0, out.stderr
        procs["calibrated"] = execute("calibrated", "--calibration", cal)
        runs = {}
        for name, proc in procs.items():
            stdout, stderr = proc.communicate(timeout=600)
            runs[name] = s = json.loads(stdout)
            # Completed means within the goal tolerance (1 mm); a miss exits 7.
            assert proc.returncode == (0 if s["final_tip_error_mm"] <= 1.0 else 7), stderr
            assert s["completed"] == (proc.returncode == 0) and s["limit_violations"] == 0
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    plain, calibrated = runs["plain"]["final_tip_error_mm"], runs["calibrated"]["final_tip_error_mm"]
    print(f"final tip error: {plain:.3f} mm without calibration, {calibrated:.3f} mm with it")  # noqa: T201
    # Measured on the bar problem: 0.427 mm without, 0.006 mm with (the drives
    # close their tension loops on miscalibrated load cells; calibration
    # pre-compensates).
    assert calibrated < 0.5 * plain
    assert calibrated < 0.1 and runs["calibrated"]["completed"]


def test_a_calibration_for_another_robot_is_refused(run_crhil, scenario2_plan, tmp_path) -> None:
    from calibration import Calibration, write_calibration
    from crhil.model import RobotParameters

    cal = tmp_path / "other.toml"
    write_calibration(Calibration.nominal(RobotParameters(tendon_offset_m=0.02)), cal)
    out = run_crhil("execute", scenario2_plan, "--sim", "--fast", "--calibration", cal)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "tendon_offset_m" in lines[0]
