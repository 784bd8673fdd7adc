"""The controlled ramp-down: from any current state to zero tensions, length held.

Every abnormal end of a run (SIGINT, a driver fault, a silent node, a limit
breach) ends in this trajectory. It starts from the current setpoint state
(position, velocity, acceleration), so the drives see no step, and it obeys
the same velocity, acceleration and jerk limits as the plan.

The length held is where the elongation stage comes to rest braking as hard
as its limits allow (ruckig's velocity control, target velocity zero). τ1
and τ2 go to zero. The three DoFs run phase-synchronized, which from rest is
the straight line to (0, 0, l_stop). If that motion would leave the bounds
(possible only when the start moves fast towards one), every DoF first
brakes to rest on its own time-optimal stop, which travels least far, and
the ramp then goes straight to the safe state.
"""

from __future__ import annotations

import numpy as np

from crhil.model import RobotParameters
from crhil.trajectory.motion import MotionSolver, State3
from crhil.trajectory.state import MotionLimits, MotionState, tau_bounds
from crhil.trajectory.trajectory import (
    Segment,
    Trajectory,
    check_positions,
    end_state,
    extrema_violation,
    line_deviation,
)


def ramp_down(
    state: MotionState,
    robot: RobotParameters,
    *,
    limits: MotionLimits | None = None,
    pretension_n: float = 0.0,
    path_tolerance: tuple[float, float, float] = (0.5, 0.5, 0.5e-3),
) -> Trajectory:
    """A trajectory from ``state`` to rest at τ = (0, 0, l_stop).

    Parameters
    ----------
    state
        The current setpoint state. It may lie outside the robot's bounds (a
        limit breach is one reason to ramp down). The ramp stays within the
        robot's bounds widened to include ``state`` and, if even braking
        as hard as the limits allow overshoots them, that stop; the
        returned ``lower`` and ``upper`` are that box.
    robot
        Bounds and (unless ``limits`` is given) the kinematic limits.
    limits
        Velocity, acceleration and jerk limits; default ``MotionLimits.from_robot(robot)``.
    pretension_n
        Tension kept on every tendon at the end [N].
    path_tolerance
        Unit of the reported deviation from the straight line to the safe state.

    Returns
    -------
    Trajectory
        ``kind == "ramp_down"``, one segment (none if already safe and at rest).

    Raises
    ------
    TrajectoryError
        Only if ruckig itself fails (it does not for finite states).
    """
    lim = limits or MotionLimits.from_robot(robot)
    lower, upper = tau_bounds(robot, pretension_n)
    solver = MotionSolver(lim, upper - lower)
    # Never refuse to ramp down from a state that is already out of bounds.
    lower = np.minimum(lower, state.position)
    upper = np.maximum(upper, state.position)
    tol = np.array(path_tolerance, dtype=float)

    l_stop = _length_at_rest(state, solver)
    target = MotionState.at_rest(np.array([0.0, 0.0, l_stop]))
    if state.is_at_rest and np.array_equal(state.position, target.position):
        return Trajectory(
            segments=(),
            start_state=state,
            limits=lim,
            lower=lower,
            upper=upper,
            pretension_n=pretension_n,
            path_tolerance=tol,
            kind="ramp_down",
        )

    direct = solver.segment(triple(state), triple(target), "the ramp-down")
    if extrema_violation(direct, lower, upper) is None:
        motions = [(state, target, direct)]
    else:
        # Heading for the safe state at once would overshoot a bound: brake
        # to rest first (the stop that goes least far), then go straight there.
        stop = solver.brake(state)
        if extrema_violation(stop, lower, upper) is not None:
            # Even the hardest stop overshoots: no motion within the limits can
            # do better, and holding still would be a step. Widen the box to
            # where the stop goes (``lower``/``upper`` report it).
            lower = np.minimum(lower, [e.min for e in stop.position_extrema])
            upper = np.maximum(upper, [e.max for e in stop.position_extrema])
        rest = end_state(stop, lim)
        motions = [
            (state, rest, stop),
            (rest, target, solver.segment(triple(rest), triple(target), "the ramp-down")),
        ]

    segments = []
    t0 = 0.0
    for seg_start, seg_target, motion in motions:
        dev, dev_tau = line_deviation(
            check_positions(motion, motion.duration / 32), seg_start.position, seg_target.position, tol
        )
        dev_tau.setflags(write=False)
        segments.append(
            Segment(
                start_time_s=t0,
                duration_s=motion.duration,
                start=seg_start,
                target=seg_target,
                deviation=dev,
                deviation_tau=dev_tau,
                motion=motion,
            )
        )
        t0 += motion.duration
    return Trajectory(
        segments=tuple(segments),
        start_state=state,
        limits=lim,
        lower=lower,
        upper=upper,
        pretension_n=pretension_n,
        path_tolerance=tol,
        kind="ramp_down",
    )


def triple(state: MotionState) -> State3:
    return state.position, state.velocity, state.acceleration


def _length_at_rest(state: MotionState, solver: MotionSolver) -> float:
    """Where the elongation stage comes to rest braking at its limits [m]."""
    if state.velocity[2] == 0.0 and state.acceleration[2] == 0.0:
        return float(state.position[2])
    stop = solver.brake(state)
    return float(stop.at_time(stop.duration)[0][2])
