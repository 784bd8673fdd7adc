"""Plans for the robot that was calibrated: a rod 20 % softer than nominal."""

from __future__ import annotations

import json

import pytest

RIG_TOML = """\
[rig]
load_cell_noise_n = 0.02
seed = 3

[rig.robot]
youngs_modulus_pa = 40e9   # the nominal robot's is 50e9
"""


@pytest.mark.slow
def test_a_calibration_that_identified_another_stiffness_needs_a_new_plan(run_crhil, tmp_path) -> None:
    from tests.conftest import PLANS

    rig = tmp_path / "rig.toml"
    rig.write_text(RIG_TOML)
    cal = tmp_path / "cal.toml"
    out = run_crhil("calibrate", "stiffness", "--sim", "--fast", "--rig", rig, "-o", cal, "--json", timeout=300)
    assert out.returncode == 0, out.stderr
    # The nominal plan is refused for this rod, before anything moves, in one line.
    log = tmp_path / "refused.mcap"
    out = run_crhil("execute", PLANS / "bar.mcap", "--sim", "--fast", "--rig", rig, "--calibration", cal,
                    "--log", log)
    assert out.returncode == 2, out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert "youngs_modulus_pa" in line and "re-plan" in line and "--calibration" in line
    assert not log.exists()
    # Planned for the identified rod, the same problem runs to its goal.
    plan = tmp_path / "calibrated.mcap"
    out = run_crhil("plan", PLANS / "bar.toml", "--calibration", cal, "-o", plan, "--json")
    assert out.returncode == 0, out.stderr
    out = run_crhil("execute", plan, "--sim", "--fast", "--rig", rig, "--calibration", cal,
                    "--log", tmp_path / "run.mcap", "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["completed"] and s["final_tip_error_mm"] < 0.1 and s["limit_violations"] == 0
    # Without the calibration, open loop, the nominal plan runs on the soft rod and misses by millimetres.
    out = run_crhil("execute", PLANS / "bar.mcap", "--sim", "--fast", "--rig", rig, "--no-estimator",
                    "--log", tmp_path / "nominal.mcap", "--json")
    s = json.loads(out.stdout)
    assert out.returncode == 7 and s["reason"] == "goal_missed" and s["final_tip_error_mm"] > 1.0
    # Closed loop the estimator learns the rod's stiffness on the way and aims at the goal there.
    out = run_crhil("execute", PLANS / "bar.mcap", "--sim", "--fast", "--rig", rig,
                    "--log", tmp_path / "closed.mcap", "--json")
    s = json.loads(out.stdout)
    assert out.returncode == 0 and s["completed"] and s["final_tip_error_mm"] < 1.0, s["message"]
