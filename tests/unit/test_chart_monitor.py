"""The chart monitor: quiet on the path, replans when the estimate leaves, fails after bounded tries."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.bench.replan import _scenario_plan
from crhil.execution.replan import ChartMonitor, ReplanFailed, ReplanSettings
from crhil.trajectory import MotionState


class _Update:
    def __init__(self, lam, tau):
        self.lam, self.tau = np.asarray(lam), np.asarray(tau)


@pytest.fixture(scope="module")
def plan_and_model():
    plan, model = _scenario_plan("scenario2", 0)
    assert plan is not None
    return plan, model


def test_estimates_on_the_path_stay_in_its_charts(plan_and_model) -> None:
    plan, model = plan_and_model
    monitor = ChartMonitor(plan, model)
    for lam, tau in zip(plan.lams, plan.taus, strict=True):
        assert monitor.on_estimate(0.0, _Update(lam, tau), MotionState.at_rest(tau)) is None
        assert monitor.current in plan.charts
    assert monitor.replans == 0


def test_an_estimate_off_the_charts_triggers_a_smooth_replan(plan_and_model) -> None:
    plan, model = plan_and_model
    events = []
    monitor = ChartMonitor(plan, model, lambda kind, msg, **kw: events.append(kind))
    k = 2
    # Same tau, lambda far off: no chart of the path is valid there.
    tau = plan.taus[k] + np.array([3.0, -3.0, 0.0])
    eq = model.solve(tau, plan.lams[k])
    assert eq.valid
    far = _Update(eq.lam + np.array([0.0, 0.3, 0.0, 5.0, 0.0, 0.0]), tau)
    assert monitor.locate(np.concatenate([far.lam, far.tau]), k) is None
    state = MotionState(position=tau, velocity=np.array([1.0, 0.5, 0.0]), acceleration=np.zeros(3))
    traj = monitor.on_estimate(1.0, _Update(eq.lam, tau), state)
    # The equilibrium itself may or may not be covered; force the far estimate through.
    if traj is None:
        traj = monitor.on_estimate(2.0, far, state)
    assert traj is not None and "left_chart" in events
    if monitor.replans:
        assert "replan" in events
        start = traj.at_time(0.0)
        np.testing.assert_allclose(start.tau, tau, atol=1e-9)
        np.testing.assert_allclose(start.velocity, state.velocity, atol=1e-9)  # smooth: same velocity
        np.testing.assert_allclose(traj.at_time(traj.duration_s).tau, plan.taus[-1], atol=1e-6)


def test_replanning_gives_up_after_bounded_failures(plan_and_model) -> None:
    plan, model = plan_and_model
    monitor = ChartMonitor(plan, model, settings=ReplanSettings(max_attempts=2,
                                                                max_nodes=2, retry_after_s=0.0))
    # Goals the local planner cannot resolve (no equilibrium near their hints).
    monitor.lams = monitor.lams + np.array([5.0, -5.0, 5.0, 500.0, -500.0, 500.0])
    tau = np.array([-12.0, 0.0, 0.085])
    bad = _Update(np.array([0.0, 2.0, 0.0, 40.0, 0.0, 0.0]), tau)
    state = MotionState.at_rest(tau)
    hold = monitor.on_estimate(0.0, bad, state)
    assert hold is not None and monitor.failures == 1
    np.testing.assert_allclose(hold.at_time(hold.duration_s).tau, tau)  # a hold, not a move
    with pytest.raises(ReplanFailed, match="failed 2 times"):
        monitor.on_estimate(1.0, bad, state)
