"""The honest end, through ``crhil execute --sim --fast``: what the estimate knows of the final tip.

In simulation the truth judges the run; the estimate's tip error, its
1-sigma and its own verdict (error + 3 sigma within the tolerance) are
recorded beside it. No run may be complete by its estimate while the
truth is out of tolerance: the bar moved 7 mm along +x puts the true tip
17.6 mm off, and the estimate must not call that a success.
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

from crhil.execution.executor import ExecutionSettings, Executor, StopReason
from crhil.records.run_log import read_run_log
from tests.conftest import PLANS, ROOT


def _execute(tmp_path, capsys, plan: str, *extra: str) -> tuple[int, dict]:
    from crhil.cli import main

    code = main(["execute", str(PLANS / plan), "--sim", "--fast", "--log", str(tmp_path / "run.mcap"), "--json",
                 *extra])
    return code, json.loads(capsys.readouterr().out)


def test_the_nominal_world_is_complete_by_truth_and_by_estimate(tmp_path, capsys) -> None:
    code, s = _execute(tmp_path, capsys, "scenario2.mcap")
    assert code == 0 and s["completed"] and s["final_tip_error_source"] == "emulator ground truth"
    assert s["completed_by_estimate"] is True
    error, sigma = s["final_tip_error_estimated_mm"], s["final_tip_error_estimated_sigma_mm"]
    assert math.isfinite(error) and math.isfinite(sigma) and sigma > 0.0
    assert error + 3.0 * sigma <= 1.0
    kinds = [e["kind"] for e in read_run_log(tmp_path / "run.mcap").payloads("/events")]
    assert "goal_estimate" in kinds


def test_a_true_tip_out_of_tolerance_is_not_complete_by_its_estimate(tmp_path, capsys) -> None:
    world = tmp_path / "bar-moved.toml"
    text = (ROOT / "plans" / "bar.toml").read_text()
    moved = text.replace("start_m = [0.0, -0.040, 0.062]", "start_m = [0.007, -0.040, 0.062]").replace(
        "end_m = [0.0, 0.040, 0.062]", "end_m = [0.007, 0.040, 0.062]")
    assert moved != text
    world.write_text(moved)
    code, s = _execute(tmp_path, capsys, "bar.mcap", "--world", str(world))
    # The bar 7 mm along +x puts the robot on the other branch: the estimate moves there, and
    # the run either ends off the goal (exit 7) or stops when the local replans from that branch
    # find no way (exit 6, measured: the estimate 21.5 mm from the goal). Neither is complete.
    assert code in (6, 7) and not s["completed"], s
    if code == 7:
        assert s["final_tip_error_mm"] > 1.0
    assert s["completed_by_estimate"] is False
    # Either its bound is out of tolerance or the readings refuse the estimate (another branch).
    assert (s["final_tip_error_estimated_mm"] + 3.0 * s["final_tip_error_estimated_sigma_mm"] > 1.0
            or s["estimate_explains_readings"] is False)


def test_without_an_estimator_there_is_no_estimate(tmp_path, capsys) -> None:
    code, s = _execute(tmp_path, capsys, "scenario2.mcap", "--no-estimator")
    assert code == 0 and s["completed"]
    assert s["final_tip_error_estimated_mm"] is None and s["final_tip_error_estimated_sigma_mm"] is None
    assert s["completed_by_estimate"] is None


def _rig(estimated_mm: float | None, sigma_mm: float | None, explained: bool = True) -> SimpleNamespace:
    """An executor's end on a rig (no truth) whose estimate ended ``estimated_mm`` +- ``sigma_mm`` off
    (``explained``: the last readings fit it)."""
    settings = ExecutionSettings()
    verdict = None if estimated_mm is None else (
        estimated_mm + 3 * sigma_mm <= settings.goal_tip_tolerance_mm and explained)
    return SimpleNamespace(truth=None, settings=settings, _estimated_end=lambda: (estimated_mm, sigma_mm, verdict),
                           _readings_explained=lambda: explained)


def test_on_a_rig_the_estimates_3_sigma_bound_decides() -> None:
    judge = Executor._judge_goal
    # Within at 3 sigma: completed.
    assert judge(_rig(0.2, 0.1), 0.2, "estimate")[0] is StopReason.COMPLETED  # type: ignore[arg-type]
    # The mean within, but it cannot be sure: missed, and the message says why.
    reason, message = judge(_rig(0.5, 0.3), 0.5, "estimate")  # type: ignore[arg-type]
    assert reason is StopReason.GOAL_MISSED and "cannot confirm" in message
    # A sure estimate that the last readings refuse (another branch): missed.
    reason, message = judge(_rig(0.1, 0.01, explained=False), 0.1, "estimate")  # type: ignore[arg-type]
    assert reason is StopReason.GOAL_MISSED and "refuse" in message
    # No estimator: the model at the measured tau, named as such.
    reason, message = judge(_rig(None, None), 0.3, "model at the measured tau (no estimator)")  # type: ignore[arg-type]
    assert reason is StopReason.COMPLETED and "no estimator" in message
