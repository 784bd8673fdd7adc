"""crhil.trajectory: ruckig segments chained per waypoint, setpoints, ramp-down.

``check_stream`` is the one checker of a sampled setpoint stream; the
property test (test_trajectory_properties.py) reuses it.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import ruckig

from crhil.bench.trajectory import planner_like_path, run_trajectory_bench
from crhil.errors import CrhilError, LimitError, TrajectoryError
from crhil.model import RobotParameters
from crhil.trajectory import (
    MotionLimits,
    MotionState,
    SetpointArrays,
    Trajectory,
    TrajectoryOptions,
    plan_trajectory,
    ramp_down,
    tendon_setpoints,
)
from crhil.trajectory.motion import calculate

ROBOT = RobotParameters()
DT_S = 0.002

# Finite differences of ruckig's positions are averages of the true velocity,
# acceleration and jerk over the stencil, so they obey the limits up to
# floating-point rounding only.
RELATIVE_SLACK = 1e-6


def fd_limits_hold(tau: np.ndarray, dt_s: float, limits: MotionLimits) -> None:
    """Velocity, acceleration and jerk from finite differences of positions (N, 3)."""
    scale = np.max(np.abs(tau), axis=0) + 1e-3
    rounding = 1e-13 * scale  # position rounding, per DoF
    for order, limit in ((1, limits.max_velocity), (2, limits.max_acceleration), (3, limits.max_jerk)):
        if len(tau) <= order:
            continue
        diff = np.diff(tau, n=order, axis=0) / dt_s**order
        allowed = limit * (1.0 + RELATIVE_SLACK) + (2**order) * rounding / dt_s**order
        worst = np.max(np.abs(diff) / allowed, axis=0)
        assert np.all(worst <= 1.0), f"finite-difference order {order} exceeds its limit: {worst}"


def profile_jerks_hold(trajectory: Trajectory, limits: MotionLimits | None = None) -> None:
    """ruckig's own jerk values of every phase of every segment."""
    jmax = (limits or trajectory.limits).max_jerk * (1.0 + 1e-9)
    for seg in trajectory.segments:
        assert np.all(seg.motion.max_abs_jerk() <= jmax)


def stream_deviation(trajectory: Trajectory, arrays: SetpointArrays) -> np.ndarray:
    """Per sample, the distance (in path tolerances) from its segment's straight line."""
    times = trajectory.segment_times_s
    path = trajectory.path
    tol = trajectory.path_tolerance
    index = np.clip(np.searchsorted(times, arrays.time_s, side="right") - 1, 0, len(path) - 2)
    a, b = path[index], path[index + 1]
    p = (arrays.tau - a) / tol
    d = (b - a) / tol
    dd = np.sum(d * d, axis=1)
    s = np.clip(np.sum(p * d, axis=1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return np.linalg.norm(p - s[:, None] * d, axis=1), index


def check_stream(
    trajectory: Trajectory,
    robot: RobotParameters,
    *,
    dt_s: float = DT_S,
    pretension_n: float = 0.0,
    waypoints: np.ndarray | None = None,
    moving_start: bool = False,
) -> SetpointArrays:
    """Every property a path trajectory's setpoint stream must have; returns the stream."""
    # The checks below use the robot's own limits, not what the trajectory claims.
    lim = MotionLimits.from_robot(robot)
    for name in ("max_velocity", "max_acceleration", "max_jerk"):
        np.testing.assert_array_equal(getattr(trajectory.limits, name), getattr(lim, name))
    arrays = trajectory.sample(dt_s)
    n = len(arrays)
    assert n == trajectory.sample_count(dt_s) >= 1
    assert arrays.time_s.shape == (n,) and arrays.elongation_m.shape == (n,)
    assert arrays.tau.shape == arrays.velocity.shape == arrays.acceleration.shape == (n, 3)
    assert arrays.tensions_n.shape == (n, 4)
    assert n == 1 or arrays.time_s[-1] >= trajectory.duration_s - 1e-12

    # Setpoints within the robot's limits: strictly, no tolerance.
    assert np.all(arrays.tensions_n >= 0.0)
    assert np.all(arrays.tensions_n <= robot.max_tension_n)
    assert np.all(arrays.elongation_m >= robot.min_length_m)
    assert np.all(arrays.elongation_m <= robot.max_length_m)
    # The mapping: pairs carry the net tau exactly.
    np.testing.assert_allclose(arrays.tensions_n, tendon_setpoints(arrays.tau, pretension_n), rtol=0, atol=0)
    np.testing.assert_allclose(
        arrays.tensions_n[:, :2] - arrays.tensions_n[:, 2:], arrays.tau[:, :2], rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(arrays.elongation_m, arrays.tau[:, 2])

    # ruckig's own state within the limits.
    assert np.all(np.abs(arrays.velocity) <= lim.max_velocity * (1.0 + 1e-9))
    assert np.all(np.abs(arrays.acceleration) <= lim.max_acceleration * (1.0 + 1e-9))
    profile_jerks_hold(trajectory, lim)
    # ... and the same from finite differences of the positions alone.
    fd_limits_hold(arrays.tau, dt_s, lim)
    # ruckig's velocities integrate to its positions.
    if n > 1:
        mean_v = 0.5 * (arrays.velocity[1:] + arrays.velocity[:-1])
        step_err = np.abs(np.diff(arrays.tau, axis=0) - mean_v * dt_s)
        assert np.all(step_err <= lim.max_jerk * dt_s**3 + 1e-12 * (np.abs(arrays.tau[1:]) + 1e-3))

    # Ends: from the start state, at rest at the last waypoint.
    np.testing.assert_allclose(arrays.tau[0], trajectory.start_state.position, rtol=0, atol=1e-12)
    assert np.all(arrays.velocity[-1] == 0.0) or np.allclose(arrays.velocity[-1], 0.0, atol=1e-9)
    if waypoints is not None:
        # ruckig meets its target to its own precision, and targets on a bound
        # are moved inside by that much: 1e-9 of the DoF's range.
        # A hold (every waypoint merged into the start) is within the merge distance.
        span = trajectory.upper - trajectory.lower
        allowed = (2e-9 if trajectory.segments else 1.1e-8) * span
        assert np.all(np.abs(arrays.tau[-1] - waypoints[-1]) <= allowed)

    # Close to the straight segments between waypoints.
    dev, index = stream_deviation(trajectory, arrays)
    enforced = index > 0 if moving_start else np.ones(n, dtype=bool)
    assert np.all(dev[enforced] <= 1.02), f"deviation {dev[enforced].max():.3f} path tolerances"
    return arrays


# ---------------------------------------------------------------- shapes and values


def test_setpoint_fields_and_random_access_match_the_stream() -> None:
    path = planner_like_path(ROBOT, 12, seed=3)
    traj = plan_trajectory(path, ROBOT)
    arrays = check_stream(traj, ROBOT, waypoints=path)
    for k in (0, 1, len(arrays) // 3, len(arrays) - 1):
        sp = traj.at_time(float(arrays.time_s[k]))
        assert sp.time_s == arrays.time_s[k]
        assert sp.tau.shape == sp.velocity.shape == sp.acceleration.shape == (3,)
        assert sp.tensions_n.shape == (4,)
        np.testing.assert_array_equal(sp.tau, arrays.tau[k])
        np.testing.assert_array_equal(sp.tensions_n, arrays.tensions_n[k])
        assert sp.elongation_m == arrays.elongation_m[k]
        assert not sp.tau.flags.writeable
        row = arrays[k]
        np.testing.assert_array_equal(row.velocity, sp.velocity)
    streamed = list(traj.setpoints(DT_S))
    assert len(streamed) == len(arrays)
    np.testing.assert_array_equal(np.array([s.tau for s in streamed]), arrays.tau)
    with pytest.raises(AttributeError):
        sp.time_s = 1.0  # type: ignore[misc]


def test_times_outside_the_trajectory_hold_its_ends() -> None:
    path = planner_like_path(ROBOT, 5, seed=1)
    traj = plan_trajectory(path, ROBOT)
    before, after = traj.at_time(-1.0), traj.at_time(traj.duration_s + 5.0)
    np.testing.assert_array_equal(before.tau, path[0])
    np.testing.assert_allclose(after.tau, path[-1], atol=1e-12)
    assert np.all(after.velocity == 0.0) and np.all(after.acceleration == 0.0)
    with pytest.raises(TrajectoryError):
        traj.at_time(float("nan"))
    for bad in (0.0, -0.001, float("inf")):
        with pytest.raises(TrajectoryError, match="dt_s"):
            traj.sample(bad)


def test_tendon_mapping_and_pretension() -> None:
    tau = np.array([[5.0, -3.0, 0.05], [-70.0, 0.0, 0.1], [0.0, 0.0, 0.03]])
    np.testing.assert_array_equal(
        tendon_setpoints(tau), [[5.0, 0.0, 0.0, 3.0], [0.0, 0.0, 70.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
    )
    np.testing.assert_array_equal(tendon_setpoints(tau, 1.5)[2], [1.5, 1.5, 1.5, 1.5])
    for row in tau:
        np.testing.assert_array_equal(tendon_setpoints(row), ROBOT.tendon_tensions(row))

    # With pretension the active tendon carries |tau| + p: the reachable |tau| shrinks by p.
    path = np.array([[60.0, -60.0, 0.05], [-60.0, 60.0, 0.06]])
    traj = plan_trajectory(path, ROBOT, options=TrajectoryOptions(pretension_n=5.0))
    arrays = check_stream(traj, ROBOT, pretension_n=5.0, waypoints=path)
    assert np.min(arrays.tensions_n) == pytest.approx(5.0)
    assert np.max(arrays.tensions_n) == pytest.approx(65.0)
    with pytest.raises(LimitError, match="waypoint 0"):
        plan_trajectory(np.array([[68.0, 0.0, 0.05]]), ROBOT, options=TrajectoryOptions(pretension_n=5.0))


# ---------------------------------------------------------------- limits, continuity, path


def test_planner_like_path_respects_every_limit_and_stays_near_the_path() -> None:
    path = planner_like_path(ROBOT, 30, seed=0)
    traj = plan_trajectory(path, ROBOT)
    check_stream(traj, ROBOT, waypoints=path)
    assert traj.max_deviation <= 1.0
    assert np.all(traj.max_deviation_tau <= np.array(TrajectoryOptions().path_tolerance))


def test_waypoints_on_the_bounds_give_setpoints_on_the_bounds_not_beyond() -> None:
    lo, hi = ROBOT.tau_lower, ROBOT.tau_upper
    path = np.array([lo, [hi[0], lo[1], hi[2]], hi, [lo[0], hi[1], lo[2]], lo])
    traj = plan_trajectory(path, ROBOT)
    arrays = check_stream(traj, ROBOT, waypoints=path)
    # On the bounds to 1e-9 of the range (targets on a bound are moved that far
    # inside, so that ruckig's precision cannot carry them out).
    assert np.max(arrays.tensions_n) == pytest.approx(ROBOT.max_tension_n, abs=2e-9 * 140)
    assert np.min(arrays.elongation_m) == pytest.approx(ROBOT.min_length_m, abs=2e-9 * 0.075)
    assert np.max(arrays.elongation_m) == pytest.approx(ROBOT.max_length_m, abs=2e-9 * 0.075)


def test_segments_join_with_continuous_position_velocity_acceleration() -> None:
    traj = plan_trajectory(planner_like_path(ROBOT, 20, seed=5), ROBOT)
    assert len(traj.segments) == 19
    for before, after in zip(traj.segments, traj.segments[1:], strict=False):
        end = np.array(before.motion.at_time(before.duration_s))
        start = np.array(after.motion.at_time(0.0))
        np.testing.assert_allclose(end, start, rtol=1e-9, atol=1e-9)
        assert after.start_time_s == pytest.approx(before.start_time_s + before.duration_s)
        # Around the junction, through Trajectory.at_time.
        t = after.start_time_s
        a, b = traj.at_time(t - 1e-7), traj.at_time(t + 1e-7)
        assert np.all(np.abs(b.tau - a.tau) <= 2e-7 * traj.limits.max_velocity * 1.01)
        assert np.all(np.abs(b.velocity - a.velocity) <= 2e-7 * traj.limits.max_acceleration * 1.01)
        assert np.all(np.abs(b.acceleration - a.acceleration) <= 2e-7 * traj.limits.max_jerk * 1.01)


def test_rest_to_rest_segments_are_straight_lines() -> None:
    path = planner_like_path(ROBOT, 10, seed=2)
    traj = plan_trajectory(path, ROBOT, options=TrajectoryOptions(pass_velocity_fraction=0.0))
    assert traj.stops == len(path) - 2
    arrays = check_stream(traj, ROBOT, waypoints=path)
    dev, _ = stream_deviation(traj, arrays)
    assert dev.max() < 1e-9
    assert traj.max_deviation < 1e-9


def test_passing_waypoints_in_motion_is_faster_on_a_smooth_path() -> None:
    th = np.linspace(0.0, 1.5 * np.pi, 30)
    path = np.stack([20 * np.cos(th), 20 * np.sin(th), 0.06 + 0.01 * th / th[-1]], axis=1)
    fast = plan_trajectory(path, ROBOT)
    slow = plan_trajectory(path, ROBOT, options=TrajectoryOptions(pass_velocity_fraction=0.0))
    assert fast.stops == 0
    assert fast.duration_s < 0.7 * slow.duration_s
    check_stream(fast, ROBOT, waypoints=path)
    # A tighter tolerance is honoured too (by slowing down where needed).
    tight = plan_trajectory(path, ROBOT, options=TrajectoryOptions(path_tolerance=(0.05, 0.05, 0.05e-3)))
    check_stream(tight, ROBOT, waypoints=path)
    assert tight.duration_s >= fast.duration_s - 1e-9


def test_a_path_that_reverses_stops_at_the_reversal() -> None:
    path = np.array([[0.0, 0.0, 0.05], [10.0, 0.0, 0.05], [20.0, 0.0, 0.05], [5.0, 0.0, 0.05]])
    traj = plan_trajectory(path, ROBOT)
    check_stream(traj, ROBOT, waypoints=path)
    turn = traj.segments[1].target
    assert np.array_equal(turn.position, path[2]) and turn.is_at_rest
    # A straight pass keeps moving along the line, so that segment is exact.
    assert traj.segments[0].target.velocity[0] > 0.0
    assert traj.segments[0].deviation < 1e-9


def test_scenario1_like_path_with_equal_start_and_goal_still_moves() -> None:
    start = np.array([3.0, 0.0, 0.080])
    path = np.array([start, [-8.0, 2.0, 0.07], [-15.0, 4.0, 0.065], [-4.0, -3.0, 0.075], start])
    traj = plan_trajectory(path, ROBOT)
    check_stream(traj, ROBOT, waypoints=path)
    assert traj.duration_s > 1.0
    assert len(traj.segments) == 4


def test_duplicate_and_nearly_equal_waypoints() -> None:
    a, b = np.array([1.0, 2.0, 0.05]), np.array([8.0, -2.0, 0.06])
    # Repeats and points within 1e-8 of the range (1.4e-6 N, 7.5e-10 m) merge;
    # anything farther apart is kept as a (tiny) segment.
    path = np.array([a, a, a + [1e-7, 0.0, 0.0], a + [2e-5, 0.0, 0.0], b, b, b + [0.0, 0.0, 1e-8], b])
    traj = plan_trajectory(path, ROBOT)
    check_stream(traj, ROBOT, waypoints=path)
    # a -> a'', a'' -> b, b -> b', b' -> b.
    assert len(traj.segments) == 4
    single = plan_trajectory(np.array([a]), ROBOT)
    assert single.duration_s == 0.0 and single.segments == ()
    arrays = check_stream(single, ROBOT)
    assert len(arrays) == 1 and np.array_equal(arrays.tau[0], a)


# ---------------------------------------------------------------- validation


def test_waypoints_outside_the_limits_are_refused_naming_the_waypoint() -> None:
    good = planner_like_path(ROBOT, 6, seed=4)
    for k, dof, value, text in (
        (3, 0, 70.5, "waypoint 3: tau1 = 70.5 N"),
        (0, 1, -71.0, "waypoint 0: tau2 = -71 N"),
        (5, 2, 0.0249, "waypoint 5: length = 0.0249 m"),
        (2, 2, float("nan"), "waypoint 2: length = nan"),
    ):
        bad = good.copy()
        bad[k, dof] = value
        with pytest.raises(LimitError, match=text) as info:
            plan_trajectory(bad, ROBOT)
        assert isinstance(info.value, CrhilError) and info.value.exit_code == 2
    for shape in ((0, 3), (4, 2), (3,)):
        with pytest.raises(TrajectoryError, match="waypoints must be"):
            plan_trajectory(np.zeros(shape), ROBOT)


def test_start_states_outside_the_limits_are_refused() -> None:
    path = planner_like_path(ROBOT, 4, seed=4)
    lim = MotionLimits.from_robot(ROBOT)
    for state, text in (
        (MotionState.at_rest(np.array([0.0, 0.0, 0.2])), "start state: length"),
        (
            MotionState(
                position=path[0], velocity=[1.5 * lim.max_velocity[0], 0, 0], acceleration=np.zeros(3)
            ),
            "start state: tau1 velocity",
        ),
        (
            MotionState(
                position=path[0], velocity=np.zeros(3), acceleration=[0, 0, -2 * lim.max_acceleration[2]]
            ),
            "start state: length acceleration",
        ),
    ):
        with pytest.raises(LimitError, match=text):
            plan_trajectory(path, ROBOT, start=state)
    with pytest.raises(LimitError, match="motion state velocity"):
        MotionState(position=path[0], velocity=[np.inf, 0, 0], acceleration=np.zeros(3))


def test_bad_options_and_limits_are_refused() -> None:
    with pytest.raises(TrajectoryError, match="path_tolerance"):
        TrajectoryOptions(path_tolerance=(0.5, 0.0, 1e-3))
    with pytest.raises(TrajectoryError, match="pass_velocity_fraction"):
        TrajectoryOptions(pass_velocity_fraction=1.5)
    with pytest.raises(CrhilError, match="pretension_n"):
        plan_trajectory(np.array([[0.0, 0.0, 0.05]]), ROBOT, options=TrajectoryOptions(pretension_n=-1.0))
    with pytest.raises(CrhilError, match="max_jerk"):
        MotionLimits(max_velocity=[1, 1, 1], max_acceleration=[1, 1, 1], max_jerk=[1, 0, 1])


def test_a_ruckig_error_becomes_a_trajectory_error() -> None:
    inp = ruckig.InputParameter(3)
    inp.current_position, inp.target_position = [0.0, 0.0, 0.05], [1.0, 0.0, 0.05]
    inp.target_velocity = [100.0, 0.0, 0.0]  # above the limit below
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [20.0] * 3, [100.0] * 3, [1000.0] * 3
    with pytest.raises(
        TrajectoryError, match=r"ruckig rejected the test segment: target velocity 100"
    ) as info:
        calculate(ruckig.Ruckig(3), inp, "the test segment")
    assert "\n" not in str(info.value)


# ---------------------------------------------------------------- starting from a state (replanning)


def splice(first: Trajectory, t_switch_s: float, second: Trajectory, dt_s: float) -> np.ndarray:
    """Positions commanded when ``second`` takes over from ``first`` at ``t_switch_s``."""
    k = int(round(t_switch_s / dt_s))
    head = first.sample(dt_s).tau[:k]
    return np.vstack([head, second.sample(dt_s).tau])


def test_replanning_from_a_moving_setpoint_is_smooth() -> None:
    path = planner_like_path(ROBOT, 15, seed=7)
    first = plan_trajectory(path, ROBOT)
    dt = DT_S
    for fraction in (0.21, 0.5, 0.77):
        t_switch = round(fraction * first.duration_s / dt) * dt
        state = first.state_at(t_switch)
        assert not state.is_at_rest
        # A new path from "the estimate" (here: the current setpoint, nudged) back onto the plan.
        k = int(np.searchsorted(first.segment_times_s, t_switch))
        new_path = np.vstack([state.position + [0.1, -0.1, 1e-5], [5.0, 5.0, 0.07], path[min(k + 2, 14) :]])
        second = plan_trajectory(new_path, ROBOT, start=state)
        np.testing.assert_array_equal(second.start_state.position, state.position)
        sp = second.at_time(0.0)
        np.testing.assert_allclose(sp.velocity, state.velocity, atol=1e-12)
        np.testing.assert_allclose(sp.acceleration, state.acceleration, atol=1e-12)
        check_stream(second, ROBOT, waypoints=new_path, moving_start=True)
        # The commanded stream across the switch obeys every limit.
        fd_limits_hold(splice(first, t_switch, second, dt), dt, second.limits)


def test_a_moving_start_heading_for_a_bound_brakes_first() -> None:
    lim = MotionLimits.from_robot(ROBOT)
    # 1 N below the upper bound at full speed towards it: going straight for
    # the next waypoint would overshoot (braking needs about 2-3 N).
    state = MotionState(
        position=[69.0, 0.0, 0.05], velocity=[lim.max_velocity[0], 0.0, 0.0], acceleration=np.zeros(3)
    )
    path = np.array([[69.0, 10.0, 0.05], [0.0, 0.0, 0.05]])
    with pytest.raises(TrajectoryError, match="cannot be brought to rest"):
        plan_trajectory(path, ROBOT, start=state)
    state = MotionState(
        position=[64.0, 0.0, 0.05], velocity=[lim.max_velocity[0], 0.0, 0.0], acceleration=np.zeros(3)
    )
    traj = plan_trajectory(path, ROBOT, start=state)
    arrays = check_stream(traj, ROBOT, waypoints=path, moving_start=True)
    assert traj.segments[0].target.is_at_rest
    assert np.max(arrays.tau[:, 0]) <= 70.0


# ---------------------------------------------------------------- ramp-down


def test_ramp_down_from_a_moving_state_reaches_zero_tension_within_limits() -> None:
    path = planner_like_path(ROBOT, 15, seed=9)
    run = plan_trajectory(path, ROBOT)
    dt = DT_S
    for fraction in (0.1, 0.45, 0.9):
        t_stop = round(fraction * run.duration_s / dt) * dt
        state = run.state_at(t_stop)
        ramp = ramp_down(state, ROBOT)
        assert ramp.kind == "ramp_down"
        arrays = ramp.sample(dt)
        # Zero to ruckig's precision (it reaches targets to ~1e-15 N here).
        assert np.all(arrays.tensions_n[-1] <= 1e-9)
        assert np.all(arrays.velocity[-1] == 0.0) and np.all(arrays.acceleration[-1] == 0.0)
        # The length is held where its stage comes to rest braking at its limits.
        l_end = arrays.elongation_m[-1]
        if state.velocity[2] == 0.0 and state.acceleration[2] == 0.0:
            assert l_end == state.position[2]
        else:
            assert abs(l_end - state.position[2]) <= abs(state.velocity[2]) * ramp.duration_s + 1e-12
            assert np.sign(l_end - state.position[2]) in (0.0, np.sign(state.velocity[2]))
        assert np.all((arrays.tensions_n >= 0.0) & (arrays.tensions_n <= ROBOT.max_tension_n))
        assert np.all(
            (arrays.elongation_m >= ROBOT.min_length_m) & (arrays.elongation_m <= ROBOT.max_length_m)
        )
        assert np.all(np.abs(arrays.velocity) <= ramp.limits.max_velocity * (1 + 1e-9))
        assert np.all(np.abs(arrays.acceleration) <= ramp.limits.max_acceleration * (1 + 1e-9))
        profile_jerks_hold(ramp)
        fd_limits_hold(splice(run, t_stop, ramp, dt), dt, ramp.limits)


def test_ramp_down_from_rest_is_a_straight_line_and_from_safe_is_nothing() -> None:
    state = MotionState.at_rest(np.array([30.0, -20.0, 0.07]))
    ramp = ramp_down(state, ROBOT)
    assert len(ramp.segments) == 1 and ramp.segments[0].deviation < 1e-9
    np.testing.assert_allclose(ramp.final_state.position, [0.0, 0.0, 0.07], atol=1e-12)
    safe = ramp_down(MotionState.at_rest(np.array([0.0, 0.0, 0.07])), ROBOT)
    assert safe.duration_s == 0.0 and np.all(safe.at_time(0.0).tensions_n == 0.0)


def test_ramp_down_heading_for_a_bound_brakes_then_goes_to_safety() -> None:
    lim = MotionLimits.from_robot(ROBOT)
    state = MotionState(
        position=[-68.0, 10.0, 0.099],
        velocity=[-lim.max_velocity[0], 5.0, lim.max_velocity[2]],
        acceleration=np.zeros(3),
    )
    ramp = ramp_down(state, ROBOT)
    assert len(ramp.segments) == 2 and ramp.segments[0].target.is_at_rest
    arrays = ramp.sample(DT_S)
    # Braking at full speed from 2 N inside the bound cannot stay inside it:
    # the ramp overshoots by the least any motion within the limits could.
    assert ramp.lower[0] < -ROBOT.max_tension_n
    assert np.min(arrays.tau[:, 0]) >= ramp.lower[0]
    assert ramp.upper[2] > ROBOT.max_length_m
    assert np.all(arrays.tensions_n[-1] <= 1e-9)
    fd_limits_hold(arrays.tau, DT_S, lim)


def test_ramp_down_from_beyond_a_bound_goes_no_further_out() -> None:
    # A limit breach is one reason to ramp down: it must still work.
    state = MotionState(position=[71.0, 0.0, 0.05], velocity=[2.0, 0.0, 0.0], acceleration=np.zeros(3))
    ramp = ramp_down(state, ROBOT)
    arrays = ramp.sample(DT_S)
    assert np.max(arrays.tau[:, 0]) <= 71.0 + 1e-9 + 2.0**2 / (2 * 100.0) + 0.1
    assert np.all(arrays.tensions_n[-1] <= 1e-9)


# ---------------------------------------------------------------- purity and bench


def test_importing_the_trajectory_leaves_io_libraries_out() -> None:
    code = (
        "import sys, crhil.trajectory\n"
        "bad = [m for m in ('can', 'mcap', 'cantools', 'crhil.clock') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_bench_function_reports_its_figures() -> None:
    report = run_trajectory_bench(samples=200, repeats=2)
    values = report.as_json()
    assert values["waypoints"] == 30
    for key in ("trajectory_plan_ms_median", "setpoint_us_median", "setpoint_us_p99", "ramp_down_us_median"):
        assert values[key] > 0.0
    assert values["trajectory_duration_s"] <= values["trajectory_duration_stop_all_s"] + 1e-9
    assert values["trajectory_max_deviation"] <= 1.0
    assert "30-waypoint" in report.as_text()


def test_tau_bounds_keep_pretension_plus_tension_within_the_maximum_in_floating_point() -> None:
    # max - p, added back to p, can round one ulp above max (49.184317985870145 N
    # with p = 2.459 N did): the bound on |τ| must leave p + |τ| <= max exactly.
    from crhil.trajectory.state import tau_bounds

    rounded_up = 0
    for max_tension in np.linspace(20.0, 80.0, 61) + 0.184317985870145:
        robot = dataclasses.replace(ROBOT, max_tension_n=float(max_tension))
        for pretension in np.linspace(0.0, max_tension, 200, endpoint=False):
            rounded_up += pretension + (max_tension - pretension) > max_tension
            _, upper = tau_bounds(robot, float(pretension))
            tensions = tendon_setpoints(np.array([upper[0], -upper[1], upper[2]]), pretension)
            assert np.all(tensions <= robot.max_tension_n)
    assert rounded_up > 0  # the grid holds cases the plain difference gets wrong


@pytest.mark.parametrize("tau1_n", [2.0, -2.0, 2.0 + 1e-15])
def test_ramp_down_from_the_displacement_ruckig_refuses_is_found_within_limits(tau1_n: float) -> None:
    # From rest, 2 N is exactly 2 a^3 / j^2 of the paper's tension stage:
    # ruckig 0.19 answers "error in step 1" at that profile boundary.
    ramp = ramp_down(MotionState.at_rest(np.array([tau1_n, -1.47e-16, 0.085])), ROBOT)
    arrays = ramp.sample(DT_S)
    assert np.all(np.abs(arrays.tensions_n[-1]) <= 1e-9)
    assert np.all(np.abs(arrays.velocity) <= ramp.limits.max_velocity * (1 + 1e-9))
    assert np.all(np.abs(arrays.acceleration) <= ramp.limits.max_acceleration * (1 + 1e-9))
    profile_jerks_hold(ramp)
    fd_limits_hold(arrays.tau, DT_S, ramp.limits)
    # The same displacement inside a path is timed too.
    plan_trajectory(np.array([[0.0, 0.0, 0.085], [tau1_n, 0.0, 0.085]]), ROBOT)


def test_ramp_down_from_a_hair_off_zero_tension_is_a_ramp() -> None:
    # ruckig answers a displacement of 1e-16 N with a motion of zero duration.
    ramp = ramp_down(MotionState.at_rest(np.array([0.0, 1e-16, 0.085])), ROBOT)
    assert ramp.duration_s < 1e-6 and np.all(np.abs(ramp.at_time(ramp.duration_s).tensions_n) <= 1e-12)
