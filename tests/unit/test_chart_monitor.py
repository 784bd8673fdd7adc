"""The chart monitor: quiet on the path, replans when the estimate leaves, fails after bounded tries."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.bench.replan import _scenario_plan
from crhil.clock import SimulatedClock, WallClock
from crhil.execution.replan import ChartMonitor, ReplanFailed, ReplanSettings, monitor_factory
from crhil.trajectory import MotionState


class _Update:
    def __init__(self, lam, tau):
        self.lam, self.tau = np.asarray(lam), np.asarray(tau)


@pytest.fixture(scope="module")
def plan_and_model():
    plan, model = _scenario_plan("scenario2", 0)
    assert plan is not None
    return plan, model


def _far_estimate(plan, model, k: int):
    """An estimate at the path's node ``k`` moved in tau, its lambda far off: no chart of the path
    holds it. (The two-tree planner's atlas reaches 1x this offset; 1.5x is off it.)"""
    tau = plan.taus[k] + np.array([3.0, -3.0, 0.0])
    eq = model.solve(tau, plan.lams[k])
    assert eq.rank_valid
    return _Update(eq.lam + 1.5 * np.array([0.0, 0.3, 0.0, 5.0, 0.0, 0.0]), tau), tau


def test_estimates_on_the_path_stay_in_its_charts(plan_and_model) -> None:
    plan, model = plan_and_model
    monitor = ChartMonitor(plan, model)
    for lam, tau in zip(plan.lams, plan.taus, strict=True):
        assert monitor.on_estimate(0.0, _Update(lam, tau), MotionState.at_rest(tau)) is None
        generation, cid = monitor.current
        assert generation == 0 and cid in plan.charts
    assert monitor.replans == 0


def test_an_estimate_off_the_charts_triggers_a_smooth_replan(plan_and_model) -> None:
    plan, model = plan_and_model
    events = []
    monitor = ChartMonitor(plan, model, lambda kind, msg, **kw: events.append(kind))
    k = 2
    far, tau = _far_estimate(plan, model, k)
    assert monitor.locate(np.concatenate([far.lam, far.tau]), k) is None
    state = MotionState(position=tau, velocity=np.array([1.0, 0.5, 0.0]), acceleration=np.zeros(3))
    traj = monitor.on_estimate(2.0, far, state)
    # Off the charts, the monitor must replan (a work budget, no wall clock:
    # this outcome is the same on every machine) and rejoin the path smoothly.
    assert traj is not None and events == ["left_chart", "replan"]
    assert monitor.replans == 1 and monitor.failures == 0 and not monitor.holding
    start = traj.at_time(0.0)
    np.testing.assert_allclose(start.tau, tau, atol=1e-9)
    np.testing.assert_allclose(start.velocity, state.velocity, atol=1e-9)  # smooth: same velocity
    np.testing.assert_allclose(traj.at_time(traj.duration_s).tau, plan.taus[-1], atol=1e-6)
    # The new path is now the monitor's: the far estimate's equilibrium starts it.
    # Its charts are the replan's generation (1), keyed apart from the plan's (0).
    assert monitor.current in monitor.charts and monitor.current[0] == 1
    assert monitor.charts[monitor.current].key == monitor.current
    assert {k for k in monitor.charts if k[0] == 0} == {(0, c) for c in plan.charts}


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


# A local planner given one sample: every replan from off the path fails.
NO_LOCAL_PLAN = ReplanSettings(max_attempts=2, max_nodes=2, max_samples=1, retry_after_s=0.0)


def test_hold_and_resume_cannot_take_turns_without_end(plan_and_model) -> None:
    """A held robot whose estimate drifts back into a chart resumes the path; if it leaves the charts
    again before it gets past the node where the failures began, the failures go on counting, and the
    run stops after ``max_attempts``. Progress past that node ends the streak."""
    plan, model = plan_and_model
    events = []
    monitor = ChartMonitor(plan, model, lambda kind, msg, **kw: events.append(kind),
                           settings=NO_LOCAL_PLAN)
    k = 2
    far, tau = _far_estimate(plan, model, k)
    on_path = _Update(plan.lams[k], plan.taus[k])
    state = MotionState.at_rest(tau)
    monitor.on_estimate(0.0, _Update(plan.lams[k], plan.taus[k]), MotionState.at_rest(plan.taus[k]))
    assert monitor.on_estimate(1.0, far, state) is not None and monitor.holding and monitor.failures == 1
    resumed = monitor.on_estimate(2.0, on_path, MotionState.at_rest(plan.taus[k]))
    assert resumed is not None and not monitor.holding and events[-1] == "resume"
    assert monitor.failures == 1  # back in a chart, but no further along the path
    with pytest.raises(ReplanFailed, match=r"failed 2 times in a row, the robot not past path node \d+ between"):
        monitor.on_estimate(3.0, far, state)
    # Progress past the node ends the streak: a departure after it is a first failure again.
    ev2 = []
    monitor = ChartMonitor(plan, model, lambda kind, msg, **kw: ev2.append((kind, msg)), settings=NO_LOCAL_PLAN)
    monitor.on_estimate(0.0, on_path, MotionState.at_rest(plan.taus[k]))
    monitor.on_estimate(1.0, far, state)
    j = monitor._failed_at + 1  # the first node past where the streak began
    assert monitor.failures == 1 and j < len(plan.taus) - 1
    monitor.on_estimate(2.0, _Update(plan.lams[j], plan.taus[j]), MotionState.at_rest(plan.taus[j]))
    assert monitor.failures == 0
    assert ev2[-1][0] == "resume" and not monitor.holding


def test_the_wall_time_cap_applies_on_a_real_clock_only(plan_and_model) -> None:
    plan, _ = plan_and_model
    sim = monitor_factory(plan, lambda *a, **k: None, clock=SimulatedClock())
    real = monitor_factory(plan, lambda *a, **k: None, clock=WallClock())
    assert sim is not None and real is not None
    assert not sim.realtime and sim._config.time_limit_s is None
    assert real.realtime and real._config.time_limit_s == ReplanSettings().wall_time_cap_s


def test_a_wall_time_cap_that_binds_is_reported_and_ignored_off_the_real_clock(plan_and_model) -> None:
    plan, model = plan_and_model
    cap = ReplanSettings(wall_time_cap_s=1e-9)
    k = 2
    # Too far for a direct hop to the path (a hop would succeed before the
    # cap is first checked): 14 N off in tau, beyond goal_radius of node k.
    tau = plan.taus[k] + np.array([10.0, -10.0, 0.0])
    eq = model.solve(tau, plan.lams[k])
    assert eq.rank_valid
    far = _Update(eq.lam + np.array([0.0, 0.3, 0.0, 5.0, 0.0, 0.0]), tau)
    outcomes = {}
    for realtime in (True, False):
        events: list = []
        monitor = ChartMonitor(plan, model, lambda kind, msg, _to=events, **kw: _to.append((kind, msg, kw)),
                               settings=cap, realtime=realtime)
        assert monitor.on_estimate(0.0, far, MotionState.at_rest(tau)) is not None
        outcomes[realtime] = (monitor, events[-1])
    real, (kind, message, extra) = outcomes[True]
    assert kind == "replan_failed" and extra["deadline_hit"] is True and "real-clock cap" in message
    assert real.deadline_hits == 1 and real.failures == 1 and real.holding
    # Off the real clock the same cap never binds: only work ends the replan.
    sim, (kind, _, extra) = outcomes[False]
    assert sim.deadline_hits == 0 and kind in ("replan", "replan_failed")
    assert extra.get("deadline_hit", False) is False


def test_a_replan_starts_from_the_estimate_clamped_into_the_limits(plan_and_model) -> None:
    plan, model = plan_and_model
    monitor = ChartMonitor(plan, model)
    robot = plan.robot
    # The EKF may put the length a hair past max_length_m while the robot sits on it.
    tau = np.array([plan.taus[0][0], plan.taus[0][1], robot.max_length_m + 2e-6])
    assert robot.tau_violation(tau) is not None
    start = monitor._valid_start(np.concatenate([plan.lams[0], tau]))
    assert robot.tau_violation(start.tau) is None
    np.testing.assert_allclose(start.tau, [tau[0], tau[1], robot.max_length_m])
    assert model.solve(start.tau, start.lam).rank_valid
    # Through the monitor: the replan from there is planned, not refused as an invalid start.
    events = []
    monitor = ChartMonitor(plan, model, lambda kind, msg, **kw: events.append((kind, msg, kw)))
    eq = model.solve(start.tau, plan.lams[0])
    monitor.on_estimate(0.0, _Update(eq.lam + np.array([0.0, 0.3, 0.0, 5.0, 0.0, 0.0]), tau),
                        MotionState.at_rest(start.tau))
    kind, message, extra = events[-1]
    assert kind == "replan" and "outside" not in message, (message, extra)


def test_a_replan_off_the_real_clock_is_the_same_beside_a_busy_loop(plan_and_model) -> None:
    import subprocess
    import sys

    plan, model = plan_and_model
    k = 2
    tau = plan.taus[k] + np.array([8.0, -8.0, 0.0])
    eq = model.solve(tau, plan.lams[k])
    far = _Update(eq.lam + np.array([0.0, 0.3, 0.0, 5.0, 0.0, 0.0]), tau)

    def replan() -> tuple:
        monitor = ChartMonitor(plan, model)
        traj = monitor.on_estimate(0.0, far, MotionState.at_rest(tau))
        assert traj is not None
        return monitor.replans, monitor.failures, monitor.taus.tobytes(), monitor.lams.tobytes()

    quiet = replan()
    busy = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
    try:
        loaded = replan()
    finally:
        busy.kill()
        busy.wait()
    assert quiet == loaded


class _World:
    """A world estimate as the monitor sees it (``crhil.estimation.joint.WorldEstimate``'s fields)."""

    def __init__(self, model, updates: int, status: str = "accepted") -> None:
        self.model, self.updates, self.status = model, updates, status


class _WorldUpdate(_Update):
    def __init__(self, lam, tau, world):
        super().__init__(lam, tau)
        self.world = world


def test_a_collision_the_world_puts_ahead_is_seen_before_the_robot_gets_there(plan_and_model) -> None:
    from dataclasses import replace

    from crhil.model import StaticsModel

    plan, model = plan_and_model
    k = 2
    # A small ball at the tip of a node ahead that the robot's shape at node k clears by a millimetre.
    for j in range(k + 2, len(plan.taus)):
        at = tuple(float(v) for v in model.solve(plan.taus[j], plan.lams[j]).tip_position_m)
        ball = replace(plan.world.obstacles[0], shape="sphere", start_m=at, end_m=at, radius_m=0.002,
                       field_radius_m=0.0021)
        moved = StaticsModel(plan.robot, replace(plan.world, obstacles=(*plan.world.obstacles, ball)),
                             n_steps=plan.n_steps)
        here = moved.solve(plan.taus[k], plan.lams[k])
        if here.converged and here.clearance_m > 1e-3:
            break
    assert j <= k + ReplanSettings().look_ahead
    events = []
    monitor = ChartMonitor(plan, model, lambda kind, msg, **kw: events.append(kind))
    for i in range(k + 1):  # along the path to node k, in the file's world
        monitor.on_estimate(0.1 * i, _Update(plan.lams[i], plan.taus[i]), MotionState.at_rest(plan.taus[i]))
    # A world estimate that does not explain its readings is no ground to look ahead from.
    update = _WorldUpdate(here.lam, here.tau, _World(moved, 1, "held"))
    assert monitor.on_estimate(1.0, update, MotionState.at_rest(here.tau)) is None and events.count("look_ahead") == 0
    assert monitor.on_estimate(1.1, _WorldUpdate(here.lam, here.tau, _World(moved, 2)),
                               MotionState.at_rest(here.tau)) is None
    assert "look_ahead" in events and monitor.replans == 0
    # The next estimate replans past the collision, or keeps the path when nothing better is found:
    # advice, never a hold or a failed replan.
    after = monitor.on_estimate(1.12, _WorldUpdate(here.lam, here.tau, _World(moved, 2)),
                                MotionState.at_rest(here.tau))
    assert events[-1] in ("replan", "look_ahead_kept")
    assert (after is not None) == (events[-1] == "replan")
    assert not monitor.holding and monitor.failures == 0


def test_a_replan_is_deferred_when_the_world_puts_its_start_off_the_estimate(plan_and_model) -> None:
    plan, model = plan_and_model
    events = []
    monitor = ChartMonitor(plan, model, lambda kind, msg, **kw: events.append(kind))
    far, tau = _far_estimate(plan, model, 2)
    # An estimate sure of its lambda to 1 mN: the equilibrium Newton finds from it there is far
    # beyond its sigma (the estimated world has none near it), so no plan starts from that one.
    far.covariance = np.eye(9) * 1e-6
    state = MotionState(position=tau, velocity=np.array([1.0, 0.5, 0.0]), acceleration=np.zeros(3))
    assert monitor.on_estimate(2.0, far, state) is None
    assert events == ["left_chart", "replan_deferred"]
    assert monitor.replans == 0 and monitor.failures == 0 and not monitor.holding
