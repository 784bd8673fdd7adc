"""Scenario 1's shipped plan on the emulated rig: through the zero-tension point to the other branch."""

from __future__ import annotations

import json

from crhil.records.run_log import read_run_log
from tests.conftest import PLANS


def test_scenario1_plan_reaches_the_goal_branch(run_crhil, tmp_path) -> None:
    log_path = tmp_path / "run.mcap"
    out = run_crhil("execute", PLANS / "scenario1.mcap", "--sim", "--fast", "--log", log_path, "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["completed"] and s["limit_violations"] == 0
    assert s["final_tip_error_mm"] < 0.5  # the goal branch, not the start's (32 mm away)
    kinds = [e["kind"] for e in read_run_log(log_path).payloads("/events")]
    # The plan crosses tau ~ (0, 0), where the ball's axisymmetry leaves the
    # deflection's azimuth free (F_lambda singular): the rig snaps round the
    # ball there, the estimate leaves the charts, and local replans rejoin the path.
    assert s["replans"] == kinds.count("replan") <= 5
    assert "left_chart" in kinds
    # Leaving the charts is what sets the replanner to work, and it does work.
    assert s["replans"] + kinds.count("replan_failed") >= 1
    first_left = kinds.index("left_chart")
    assert all(i > first_left for i, k in enumerate(kinds) if k in ("replan", "replan_failed"))
    assert s["reason"] == "completed" and kinds[-3:] == ["ramp_down", "end", "summary"]


def test_a_different_true_world_still_reaches_the_goal_region(run_crhil, tmp_path) -> None:
    world = tmp_path / "lower_ball.toml"
    world.write_text((PLANS / "scenario1.toml").read_text().replace(
        "center_m = [0.0, 0.0, 0.060]", "center_m = [0.0, 0.0, 0.059]"))
    out = run_crhil("execute", PLANS / "scenario1.mcap", "--sim", "--fast", "--world", world,
                    "--log", tmp_path / "run.mcap", "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["completed"] and s["limit_violations"] == 0
    assert s["final_tip_error_mm"] < 1.0  # the goal region: within 1 mm
