"""`crhil execute` through the console script, on the emulated rig."""

from __future__ import annotations

import json

from crhil.records.run_log import read_run_log


def test_scenario2_plan_reaches_the_goal(run_crhil, scenario2_plan, tmp_path) -> None:
    log_path = tmp_path / "run.mcap"
    out = run_crhil("execute", scenario2_plan, "--sim", "--fast", "--log", log_path, "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    for key in ("completed", "final_tip_error_mm", "duration_s", "cycles", "overruns", "max_tension_n",
                "limit_violations", "frames_sent", "frames_received", "frames_logged", "replans"):
        assert key in s
    assert s["completed"] and s["limit_violations"] == 0
    assert s["final_tip_error_mm"] < 0.5  # stated tolerance for an exact world: 0.5 mm
    assert s["replans"] == 0
    assert s["frames_logged"] == s["emulator_frames_received"] + s["emulator_frames_sent"]
    assert s["frames_logged"] == s["frames_sent"] + s["frames_received"]
    log = read_run_log(log_path)
    assert log.complete and len(log.frames()) == s["frames_logged"]
    assert log.config()["plan"]["planner_name"] == "atlas-rrt-star"


def test_a_plan_for_another_robot_is_refused(run_crhil, scenario2_plan, tmp_path) -> None:
    robot = tmp_path / "robot.toml"
    robot.write_text("[robot]\ntendon_offset_m = 0.016\n")
    out = run_crhil("execute", scenario2_plan, "--sim", "--fast", "--robot", robot)
    assert out.returncode == 2
    line = out.stderr.strip().splitlines()
    assert len(line) == 1 and "different robot configuration" in line[0] and "tendon_offset_m" in line[0]


def test_bad_plan_files_are_one_line_errors(run_crhil, scenario2_plan, tmp_path) -> None:
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(scenario2_plan.read_bytes()[:2000])
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a plan")
    for path in (truncated, junk, tmp_path / "missing.mcap"):
        out = run_crhil("execute", path, "--sim", "--fast")
        assert out.returncode == 2, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


def test_flags_that_need_sim_are_refused(run_crhil, scenario2_plan) -> None:
    out = run_crhil("execute", scenario2_plan, "--fast")
    assert out.returncode == 2 and "need --sim" in out.stderr
