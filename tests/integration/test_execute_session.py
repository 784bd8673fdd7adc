"""The executor on the emulated rig (simulated clock): completion, faults, SIGINT, frame counts."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from crhil.execution.executor import StopReason
from crhil.execution.plan_view import ExecutionPlan
from crhil.execution.session import SessionOptions, run_session
from crhil.model import StaticsModel
from crhil.records.run_log import read_run_log
from tests.conftest import straight_line_plan


@pytest.fixture(scope="module")
def line_plan(scenario2) -> ExecutionPlan:
    """Scenario 2's start to goal along a straight tau line, solved by continuation."""
    return straight_line_plan(scenario2, 12)


def _run(plan, tmp_path, **kwargs):
    options = SessionOptions(sim=True, fast=True, log_path=tmp_path / "run.mcap", estimator=kwargs.pop("estimator", True))
    return run_session(plan, plan.robot, options, plan_path=tmp_path / "plan.mcap", **kwargs)


def test_a_plan_runs_to_the_goal_and_every_frame_is_logged(line_plan, tmp_path) -> None:
    summary, details = _run(line_plan, tmp_path)
    assert summary.completed, summary.message
    assert summary.final_tip_error_mm < 0.5
    assert summary.limit_violations == 0
    assert summary.max_tension_n <= line_plan.robot.max_tension_n
    log = read_run_log(tmp_path / "run.mcap")
    assert log.complete
    frames = log.frames()
    # The log holds exactly the frames the emulator saw and sent.
    assert len(frames) == summary.frames_logged
    assert summary.frames_logged == details["emulator_frames_received"] + details["emulator_frames_sent"]
    assert sum(f["direction"] == "tx" for f in frames) == details["emulator_frames_received"]
    kinds = [e["kind"] for e in log.payloads("/events")]
    for kind in ("connected", "enabled", "start_verified", "execute", "goal", "end"):
        assert kind in kinds
    assert log.payloads("/estimate") and log.payloads("/backbone")


def test_a_driver_fault_ramps_down_and_stops(line_plan, tmp_path) -> None:
    def inject(emulator):
        # Reset a drive mid-run: the host sees a RESET fault.
        emulator.clock.every(1_500_000_000, lambda t: emulator.reset("tendon2"), first_ns=1_500_000_000)

    summary, _ = _run(line_plan, tmp_path, on_emulator=inject)
    assert summary.reason is StopReason.DRIVER_FAULT and summary.exit_code == 3
    assert "tendon2" in summary.message
    log = read_run_log(tmp_path / "run.mcap")
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert "ramp_down" in kinds and kinds[-2:] == ["end", "summary"]
    # The last setpoints sent are the ramp's: zero tension.
    assert np.allclose(log.payloads("/setpoints")[-1]["tensions_n"], 0.0, atol=1e-9)


def test_a_silent_node_ramps_down_and_stops(line_plan, tmp_path) -> None:
    def inject(emulator):
        emulator.clock.every(1_200_000_000, lambda t: emulator.silence("elongation"), first_ns=1_200_000_000)

    summary, _ = _run(line_plan, tmp_path, on_emulator=inject)
    assert summary.reason is StopReason.NODE_SILENT and summary.exit_code == 3
    assert "elongation" in summary.message
    kinds = [e["kind"] for e in read_run_log(tmp_path / "run.mcap").payloads("/events")]
    assert "ramp_down" in kinds


def test_sigint_ramps_down_with_exit_code_130(line_plan, tmp_path) -> None:
    stop = threading.Event()

    def inject(emulator):
        emulator.clock.every(1_000_000_000, lambda t: stop.set(), first_ns=1_000_000_000)

    summary, _ = _run(line_plan, tmp_path, on_emulator=inject, stop_event=stop)
    assert summary.reason is StopReason.INTERRUPTED and summary.exit_code == 130
    log = read_run_log(tmp_path / "run.mcap")
    assert log.complete
    assert np.allclose(log.payloads("/setpoints")[-1]["tensions_n"], 0.0, atol=1e-9)


def test_the_wrong_branch_is_refused_before_moving(bar, tmp_path) -> None:
    # A plan that starts on scenario 1's goal branch, run on a rig left on the start branch.
    model = StaticsModel(bar.robot, bar.world)
    start = model.solve(np.array(bar.start.tau), bar.start.lambda_guess)
    goal = model.solve(np.array(bar.goal.tau), bar.goal.lambda_guess)
    plan = ExecutionPlan.through([goal, goal], robot=bar.robot, world=bar.world, source="wrong-branch")
    options = SessionOptions(sim=True, fast=True, log_path=tmp_path / "run.mcap", estimator=False)

    def start_on_the_other_branch(emulator):
        emulator.plant.__init__(bar.robot, bar.world, tensions_n=bar.robot.tendon_tensions(start.tau),
                                length_m=float(start.tau[2]), lambda_guess=start.lam)

    summary, _ = run_session(plan, plan.robot, options, plan_path=tmp_path / "p.mcap",
                             on_emulator=start_on_the_other_branch)
    assert summary.reason is StopReason.START_MISMATCH and summary.exit_code == 5
    assert "another branch" in summary.message


def test_each_phase_reports_its_end_once(line_plan, tmp_path) -> None:
    # The execute phase's end waits for the supervisor's last answers (its
    # latency): the 100 % line is still written once, not every cycle.
    reports: list[tuple[str, float]] = []
    summary, _ = _run(line_plan, tmp_path, progress=lambda phase, fraction, text: reports.append((phase, fraction)))
    assert summary.completed, summary.message
    ends = [phase for phase, fraction in reports if fraction >= 1.0]
    assert "execute" in ends and "approach" in ends
    assert len(ends) == len(set(ends)), ends
