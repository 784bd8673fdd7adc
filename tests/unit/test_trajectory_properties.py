"""Property test: for random valid plans and limits, no setpoint exceeds the
robot's limits and the trajectory respects velocity, acceleration and jerk
limits (checked from ruckig's state and from finite differences of the
sampled positions), continuously, close to the planned path.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crhil.model import RobotParameters
from crhil.trajectory import TrajectoryOptions, plan_trajectory, ramp_down, tau_bounds
from tests.unit.test_trajectory import check_stream, fd_limits_hold, profile_jerks_hold

SETTINGS = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


def log_uniform(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(math.log(lo), math.log(hi)).map(math.exp)


@st.composite
def robots(draw: st.DrawFn) -> RobotParameters:
    min_length = draw(st.floats(0.01, 0.05))
    return RobotParameters(
        max_tension_n=draw(st.floats(5.0, 100.0)),
        min_length_m=min_length,
        max_length_m=min_length + draw(st.floats(0.005, 0.1)),
        max_tension_rate_n_per_s=draw(log_uniform(2.0, 100.0)),
        max_tension_accel_n_per_s2=draw(log_uniform(10.0, 2000.0)),
        max_tension_jerk_n_per_s3=draw(log_uniform(100.0, 50000.0)),
        max_length_rate_m_per_s=draw(log_uniform(1e-3, 0.05)),
        max_length_accel_m_per_s2=draw(log_uniform(5e-3, 1.0)),
        max_length_jerk_m_per_s3=draw(log_uniform(0.02, 20.0)),
    )


@st.composite
def plans(draw: st.DrawFn) -> tuple[RobotParameters, float, np.ndarray]:
    """A robot, a pretension and a valid waypoint path for it, with the awkward
    cases a planner produces: repeats, near-repeats, points on the bounds."""
    robot = draw(robots())
    pretension = draw(st.sampled_from([0.0, 0.0, 0.05 * robot.max_tension_n]))
    lower, upper = tau_bounds(robot, pretension)
    fraction = st.one_of(st.floats(0.0, 1.0), st.sampled_from([0.0, 1.0, 0.5]))
    n = draw(st.integers(1, 7))
    points: list[np.ndarray] = []
    for _ in range(n):
        kind = draw(st.sampled_from(["new", "new", "new", "repeat", "near", "step"])) if points else "new"
        if kind == "new":
            f = np.array([draw(fraction) for _ in range(3)])
            points.append(lower + f * (upper - lower))
        elif kind == "repeat":
            points.append(points[-1].copy())
        else:
            size = 1e-7 if kind == "near" else 0.03
            offset = np.array([draw(st.floats(-1.0, 1.0)) for _ in range(3)]) * size * (upper - lower)
            points.append(np.clip(points[-1] + offset, lower, upper))
    return robot, pretension, np.array(points)


def control_period(duration_s: float) -> float:
    # A real control rate for short runs; coarser for very slow random robots
    # so the test stays fast (the finite-difference bounds hold for any dt).
    return max(0.002, duration_s / 3000.0)


@SETTINGS
@given(plan=plans(), fraction=st.sampled_from([0.0, 0.6, 1.0]))
def test_random_plans_respect_every_limit(
    plan: tuple[RobotParameters, float, np.ndarray], fraction: float
) -> None:
    robot, pretension, waypoints = plan
    options = TrajectoryOptions(pretension_n=pretension, pass_velocity_fraction=fraction)
    traj = plan_trajectory(waypoints, robot, options=options)
    check_stream(
        traj, robot, dt_s=control_period(traj.duration_s), pretension_n=pretension, waypoints=waypoints
    )
    assert traj.max_deviation <= 1.0


@SETTINGS
@given(plan=plans(), other=plans(), when=st.floats(0.0, 1.0))
def test_replans_and_ramp_downs_from_any_setpoint_respect_every_limit(
    plan: tuple[RobotParameters, float, np.ndarray],
    other: tuple[RobotParameters, float, np.ndarray],
    when: float,
) -> None:
    robot, pretension, waypoints = plan
    options = TrajectoryOptions(pretension_n=pretension)
    first = plan_trajectory(waypoints, robot, options=options)
    dt = control_period(first.duration_s)
    t_switch = round(when * first.duration_s / dt) * dt
    state = first.state_at(t_switch)
    head = first.sample(dt).tau[: int(round(t_switch / dt))]

    # Replan onto another valid path for the same robot (rescaled into its bounds).
    lower, upper = tau_bounds(robot, pretension)
    other_robot, other_pretension, other_path = other
    o_lower, o_upper = tau_bounds(other_robot, other_pretension)
    new_path = lower + (other_path - o_lower) / (o_upper - o_lower) * (upper - lower)
    new_path = np.clip(new_path, lower, upper)
    second = plan_trajectory(new_path, robot, start=state, options=options)
    arrays = check_stream(
        second,
        robot,
        dt_s=dt,
        pretension_n=pretension,
        waypoints=new_path,
        moving_start=not state.is_at_rest,
    )
    fd_limits_hold(np.vstack([head, arrays.tau]), dt, second.limits)

    # ... and the ramp-down from the same setpoint.
    ramp = ramp_down(state, robot, pretension_n=pretension)
    ramp_arrays = ramp.sample(dt)
    assert np.all(ramp_arrays.tensions_n >= 0.0)
    assert np.all(ramp_arrays.tensions_n <= robot.max_tension_n)
    assert np.all(ramp_arrays.elongation_m >= robot.min_length_m)
    assert np.all(ramp_arrays.elongation_m <= robot.max_length_m)
    assert np.all(np.abs(ramp_arrays.velocity) <= ramp.limits.max_velocity * (1 + 1e-9))
    assert np.all(np.abs(ramp_arrays.acceleration) <= ramp.limits.max_acceleration * (1 + 1e-9))
    profile_jerks_hold(ramp)
    fd_limits_hold(np.vstack([head, ramp_arrays.tau]), dt, ramp.limits)
    np.testing.assert_allclose(ramp_arrays.tensions_n[-1], pretension, atol=1e-9 * robot.max_tension_n)
