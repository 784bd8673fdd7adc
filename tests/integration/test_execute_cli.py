"""`crhil execute` through the console script, on the emulated rig."""

from __future__ import annotations

import json

import pytest

from crhil.records.run_log import read_run_log


def test_scenario2_plan_reaches_the_goal(run_crhil, scenario2_plan, tmp_path) -> None:
    import numpy as np

    from crhil.execution.plan_view import ExecutionPlan

    log_path = tmp_path / "run.mcap"
    out = run_crhil("execute", scenario2_plan, "--sim", "--fast", "--log", log_path, "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["completed"] is True and s["reason"] == "completed" and s["exit_code"] == 0
    assert s["limit_violations"] == 0 and s["replans"] == 0
    assert 0.0 <= s["final_tip_error_mm"] < 0.5  # stated tolerance for an exact world: 0.5 mm
    assert s["final_tip_error_source"] == "emulator ground truth"
    assert f"{s['final_tip_error_mm']:.3f} mm from the goal" in s["message"]
    assert s["log"] == str(log_path)
    log = read_run_log(log_path)
    assert log.complete and log.config()["plan"]["planner_name"] == "atlas-birrt-star"
    # Each number in the summary is what the log shows.
    frames = log.frames()
    assert len(frames) == s["frames_logged"] == s["frames_sent"] + s["frames_received"]
    assert s["frames_sent"] == sum(f["direction"] == "tx" for f in frames)
    assert s["frames_received"] == sum(f["direction"] == "rx" for f in frames)
    assert s["frames_logged"] == s["emulator_frames_received"] + s["emulator_frames_sent"]
    assert s["cycles"] == len(log.payloads("/loop/timing")) == len(log.payloads("/setpoints"))
    assert s["overruns"] == sum(p["overrun"] for p in log.payloads("/loop/timing"))
    # The period figures are the log's: start to start within each phase's loop
    # (its cycle count restarts at 0), at the nominal (default) 500 Hz.
    from crhil.execution.executor import DEFAULT_RATE_HZ

    assert s["control_rate_hz"] == DEFAULT_RATE_HZ == 500.0
    period_us = 1e6 / DEFAULT_RATE_HZ
    timing = log.messages["/loop/timing"]
    periods_us = [(t - t_prev) / 1e3 for (t_prev, _), (t, p) in zip(timing[:-1], timing[1:], strict=True)
                  if p["cycle"] > 0]
    assert s["worst_period_us"] == pytest.approx(max(periods_us)) and s["worst_period_us"] >= period_us
    assert s["period_jitter_us_p99"] == pytest.approx(np.percentile(np.abs(np.array(periods_us) - period_us), 99))
    # Every cycle sends a tension setpoint, a length setpoint and a heartbeat.
    assert s["frames_sent"] >= 3 * s["cycles"]
    # The simulated clock runs at the control rate: the run took its cycles' time.
    assert s["duration_s"] == pytest.approx(s["cycles"] / DEFAULT_RATE_HZ, rel=0.2)
    measured = max(max(p["tensions_n"]) for p in log.payloads("/feedback"))
    assert s["max_tension_n"] == pytest.approx(measured)
    plan = ExecutionPlan.from_plan_file(scenario2_plan)
    planned = max(float(np.max(plan.robot.tendon_tensions(t))) for t in plan.taus)
    assert 0.9 * planned <= s["max_tension_n"] <= plan.robot.max_tension_n
    ends = [e for e in log.payloads("/events") if e["kind"] == "end"]
    assert len(ends) == 1 and ends[0]["reason"] == "completed" and ends[0]["exit_code"] == 0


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
