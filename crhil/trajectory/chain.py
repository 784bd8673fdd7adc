"""Time-parameterize a τ path: one ruckig target per waypoint, chained.

How segments chain
------------------
Every waypoint is one ruckig target (never ruckig's intermediate-waypoint
feature: in the PyPI build it sends the problem to a remote service).
Consecutive waypoints within 1e-8 of every DoF's range are merged. A
waypoint is passed with zero acceleration and a velocity chosen per DoF:

* zero where the path turns by 90° or more (measured with each DoF scaled by
  its velocity limit), at the last waypoint, and for every DoF that reverses
  there (so no DoF is asked to overshoot a waypoint);
* otherwise, as in monotone (Fritsch-Carlson) interpolation, the smaller of
  that DoF's average rates on the two neighbouring segments, the segments
  being timed as if cruising at ``pass_velocity_fraction`` of the slowest
  DoF's limit; so at most that fraction of each limit, and all DoFs agree on
  the segment times;
* capped so that reaching the speed from rest fits in the shorter
  neighbouring segment.

Segments run with ruckig's phase synchronization. Between two states at rest
every moving DoF gets the line's own limits (see ``MotionSolver.segment``),
so every rest-to-rest segment is an exact straight line.

Each segment is checked against the two things the planner relies on: its
exact position extrema (from ruckig) must lie inside the robot's bounds, and
its positions, sampled every ``check_dt_s`` and at each DoF's extrema, must
stay within ``path_tolerance`` of the straight line between its waypoints
(the planner validated configurations along that line in (λ, τ)). A segment
that fails (or for which ruckig finds no profile) has the speeds at both its
ends halved, up to ``max_halvings`` times, then set to zero. Rest-to-rest
segments are straight lines, so this always ends within tolerance. Then, per
waypoint, slower speeds (½, ¼, 0) are tried and kept if they make the two
neighbouring segments quicker and still pass (with fixed end velocities a
DoF can have durations it cannot meet, and time synchronization then
stretches the segment).

The bound: every segment stays within ``path_tolerance`` of its straight
line (deviation ≤ 1 at the check samples; between them at most about
|d²dev/dt²| check_dt_s² / 8 more), except the first when the trajectory
starts from a moving state: that segment's braking is fixed by the start,
so its deviation is reported, not bounded (its bounds are still enforced;
if it would leave them, the start brakes to rest first and the path goes on
from there).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from crhil.errors import LimitError, TrajectoryError
from crhil.model import RobotParameters
from crhil.trajectory.motion import Motion, MotionSolver
from crhil.trajectory.state import (
    DOF_NAMES,
    DOF_UNITS,
    RUCKIG_PRECISION,
    MotionLimits,
    MotionState,
    tau_bounds,
)
from crhil.trajectory.trajectory import (
    Segment,
    Trajectory,
    check_positions,
    end_state,
    extrema_violation,
    line_deviation,
)

# Consecutive waypoints closer than this fraction of every DoF's range are
# one waypoint: a shorter segment is below ruckig's precision.
MERGE_FRACTION = 1e-8

# Segments join exactly unless ruckig's end misses the next segment's
# start by more than this (fraction of the range or limit); see _chain.
JOIN_TOLERANCE = 1e-13

# Speeds (as fractions of the chosen one) also tried at each waypoint.
PASS_SPEED_TRIALS = (0.5, 0.25, 0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class TrajectoryOptions:
    """Tuning of ``plan_trajectory``.

    Attributes
    ----------
    path_tolerance
        (τ1 [N], τ2 [N], l [m]): how far the motion may stray from the straight
        line between consecutive waypoints, per DoF (the deviation is measured
        as a Euclidean distance with each DoF divided by its tolerance, so it
        is ≤ 1 means each component is within its tolerance).
    pass_velocity_fraction
        Fraction of each DoF's velocity limit at which straight-through
        waypoints are passed (0 stops at every waypoint).
    pretension_n
        Added to both tendons of each pair [N]; |τ1|, |τ2| must then stay
        within ``max_tension_n - pretension_n``.
    check_dt_s
        Spacing of the samples on which the path deviation is checked [s]
        (each DoF's extrema are checked too). Between samples the deviation
        can exceed the sampled maximum by about |d²dev/dt²| check_dt_s² / 8,
        under 1 % of the tolerance for the default robot and tolerance.
    max_halvings
        How many times a waypoint's speed is halved before it is set to zero.
    """

    path_tolerance: tuple[float, float, float] = (0.5, 0.5, 0.5e-3)
    pass_velocity_fraction: float = 0.6
    pretension_n: float = 0.0
    check_dt_s: float = 0.005
    max_halvings: int = 4

    def __post_init__(self) -> None:
        tol = self.path_tolerance
        if len(tol) != 3 or not all(math.isfinite(t) and t > 0.0 for t in tol):
            raise TrajectoryError(f"path_tolerance must be 3 positive numbers, got {tol!r}")
        if not (0.0 <= self.pass_velocity_fraction <= 1.0):
            raise TrajectoryError(
                f"pass_velocity_fraction must lie in [0, 1], got {self.pass_velocity_fraction!r}"
            )
        if not (math.isfinite(self.check_dt_s) and self.check_dt_s > 0.0):
            raise TrajectoryError(f"check_dt_s must be positive, got {self.check_dt_s!r}")
        if self.max_halvings < 0:
            raise TrajectoryError(f"max_halvings must be >= 0, got {self.max_halvings!r}")


def validate_waypoints(waypoints: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Waypoints as a (K, 3) float array, or a ``LimitError`` naming the first bad one."""
    w = np.asarray(waypoints, dtype=float)
    if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 1:
        raise TrajectoryError(f"waypoints must be a (K, 3) array with K >= 1, got shape {w.shape}")
    for k, row in enumerate(w):
        problem = _bounds_violation(row, lower, upper)
        if problem is not None:
            raise LimitError(f"waypoint {k}: {problem}")
    return w


def _bounds_violation(tau: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> str | None:
    for i in range(3):
        # Written so that NaN fails the test.
        if not (lower[i] - 1e-12 <= tau[i] <= upper[i] + 1e-12):
            return (
                f"{DOF_NAMES[i]} = {tau[i]:g} {DOF_UNITS[i]} is outside "
                f"[{lower[i]:g}, {upper[i]:g}] {DOF_UNITS[i]}"
            )
    return None


def plan_trajectory(
    waypoints: np.ndarray,
    robot: RobotParameters,
    *,
    start: MotionState | None = None,
    limits: MotionLimits | None = None,
    options: TrajectoryOptions | None = None,
) -> Trajectory:
    """A jerk-limited trajectory through the τ waypoints of a plan.

    Parameters
    ----------
    waypoints : (K, 3) [N, N, m]
        The path's τ values in order, each within the robot's bounds.
        Consecutive waypoints within 1e-8 of every DoF's range are merged;
        a waypoint on a bound is targeted 1e-9 of the range inside it, so
        that ruckig's precision cannot carry the motion out.
    robot
        Bounds on τ (and, unless ``limits`` is given, the kinematic limits).
    start
        State to start from (a replan starts from the current setpoint's
        state); default: at rest at ``waypoints[0]``. When the start is moving,
        a first waypoint within ``path_tolerance`` of it counts as reached.
    limits
        Velocity, acceleration and jerk limits; default ``MotionLimits.from_robot(robot)``.
    options
        See ``TrajectoryOptions``.

    Returns
    -------
    Trajectory
        Ends at rest at ``waypoints[-1]``; ``kind == "path"``.

    Raises
    ------
    LimitError
        A waypoint or the start state is outside the robot's limits.
    TrajectoryError
        ruckig failed, or no motion from a moving start stays in bounds.
    """
    opts = options or TrajectoryOptions()
    lim = limits or MotionLimits.from_robot(robot)
    lower, upper = tau_bounds(robot, opts.pretension_n)
    w = validate_waypoints(waypoints, lower, upper)
    tol = np.array(opts.path_tolerance, dtype=float)

    if start is None:
        start = MotionState.at_rest(w[0])
    problem = _bounds_violation(start.position, lower, upper) or lim.violation(start)
    if problem is not None:
        raise LimitError(f"start state: {problem}")

    solver = MotionSolver(lim, upper - lower)
    try:
        segments = _chain(w, start, solver, lower, upper, tol, opts)
    except _StartLeavesBounds as exc:
        # Heading on from the moving start would overshoot a bound: brake to
        # rest first (each DoF's time-optimal stop goes least far), then go on
        # from there.
        stop = solver.brake(start)
        problem = extrema_violation(stop, lower, upper)
        if problem is not None:
            raise TrajectoryError(
                f"the start state cannot be brought to rest within the robot's bounds: {problem}"
            ) from None
        rest = end_state(stop, lim)
        dev, dev_tau = line_deviation(
            check_positions(stop, opts.check_dt_s), start.position, rest.position, tol
        )
        dev_tau.setflags(write=False)
        first = Segment(
            start_time_s=0.0,
            duration_s=stop.duration,
            start=start,
            target=rest,
            deviation=dev,
            deviation_tau=dev_tau,
            motion=stop,
        )
        later = _chain(
            w[exc.first_waypoint :], rest, solver, lower, upper, tol, opts, first_index=exc.first_waypoint
        )
        segments = [first] + [
            dataclasses.replace(seg, start_time_s=seg.start_time_s + stop.duration) for seg in later
        ]
    return Trajectory(
        segments=tuple(segments),
        start_state=start,
        limits=lim,
        lower=lower,
        upper=upper,
        pretension_n=opts.pretension_n,
        path_tolerance=tol,
        kind="path",
    )


class _StartLeavesBounds(Exception):
    """The first segment from a moving start leaves the bounds even ending at rest."""

    def __init__(self, first_waypoint: int) -> None:
        super().__init__(first_waypoint)
        self.first_waypoint = first_waypoint


def _chain(
    w: np.ndarray,
    start: MotionState,
    solver: MotionSolver,
    lower: np.ndarray,
    upper: np.ndarray,
    tol: np.ndarray,
    opts: TrajectoryOptions,
    *,
    first_index: int = 0,
) -> list[Segment]:
    """The segments from ``start`` through the validated waypoints ``w``, times from 0.

    ``w[0]`` is waypoint ``first_index`` of the caller's path (for messages).
    """
    lim = solver.limits
    moving = not start.is_at_rest
    merge = MERGE_FRACTION * (upper - lower)
    inset = RUCKIG_PRECISION * (upper - lower)
    w = np.clip(w, lower + inset, upper - inset)
    points = [start.position]
    sources = [-1]  # waypoint index of each point (-1: the start state)
    for k, row in enumerate(w):
        gap = float(np.linalg.norm((row - points[-1]) / tol))
        first, last = len(points) == 1, k == len(w) - 1
        if first and moving:
            # A moving start must still be brought to rest at the final waypoint.
            if gap <= 1.0 and not last:
                continue
        elif np.all(np.abs(row - points[-1]) <= merge):
            # Keep the later of the two (so the path ends on its last
            # waypoint), unless the earlier is the start state.
            if len(points) > 1:
                points[-1], sources[-1] = row, first_index + k
            continue
        points.append(row)
        sources.append(first_index + k)
    q = np.array(points)
    n_seg = len(q) - 1
    if n_seg == 0:
        return []

    direction, sigma = _pass_velocities(q, lim, opts.pass_velocity_fraction)
    halvings = np.zeros(len(q), dtype=int)
    solved: list[tuple[Motion, float, np.ndarray] | None] = [None] * n_seg

    zero = np.zeros(3)

    def raw_state(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if k == 0:
            return start.position, start.velocity, start.acceleration
        return q[k], sigma[k] * direction[k] * lim.max_velocity, zero

    def state(k: int) -> MotionState:
        p, v, a = raw_state(k)
        return MotionState(position=p, velocity=v, acceleration=a)

    def describe(i: int) -> str:
        a = "the start state" if sources[i] < 0 else f"waypoint {sources[i]}"
        return f"the segment from {a} to waypoint {sources[i + 1]}"

    def at_rest(k: int) -> bool:
        return start.is_at_rest if k == 0 else sigma[k] == 0.0

    def motion_of(i: int) -> Motion | None:
        """The segment's motion, or None if ruckig finds none for these end speeds."""
        try:
            return solver.segment(raw_state(i), raw_state(i + 1), describe(i))
        except TrajectoryError:
            # Moving ends of a very short segment can defeat ruckig's root
            # finding; slowing them down is the remedy. From rest to rest it
            # must succeed.
            if at_rest(i) and at_rest(i + 1):
                raise
            return None

    def check(i: int, motion: Motion | None) -> tuple[tuple[Motion, float, np.ndarray] | None, str | None]:
        """The solved segment and why it is unacceptable (None if it is fine)."""
        if motion is None:
            return None, "has no ruckig profile for these end speeds"
        dev, dev_tau = line_deviation(check_positions(motion, opts.check_dt_s), q[i], q[i + 1], tol)
        problem = extrema_violation(motion, lower, upper)
        if problem is None and dev > 1.0 and not (i == 0 and moving):
            problem = f"strays {dev:.3g} path tolerances from its straight line"
        return (motion, dev, dev_tau), problem

    # Slow down the ends of every segment that fails, until none does.
    pending = set(range(n_seg))
    # Each round halves at least one speed, and a speed halved more than
    # max_halvings times is zero, so this many rounds always suffice.
    for _ in range((opts.max_halvings + 1) * len(q) + 2):
        slow_down: set[int] = set()
        for i in sorted(pending):
            solved[i], problem = check(i, motion_of(i))
            if problem is None:
                continue
            fixable = [k for k in (i, i + 1) if 0 < k < n_seg and sigma[k] > 0.0]
            if not fixable:
                if i == 0 and moving:
                    raise _StartLeavesBounds(sources[1] - first_index)
                raise TrajectoryError(f"{describe(i)} {problem} even when it ends at rest")
            slow_down.update(fixable)
        if not slow_down:
            break
        pending = set()
        for k in slow_down:
            halvings[k] += 1
            sigma[k] = 0.0 if halvings[k] > opts.max_halvings else 0.5 * sigma[k]
            pending.update((k - 1, k))
    else:  # pragma: no cover - every speed reaches zero within the loop
        raise TrajectoryError("trajectory speeds did not settle")

    # Passing a waypoint fast is not always quicker: with fixed end velocities
    # a DoF can have durations it cannot meet, and the time synchronization
    # then stretches the segment. Per waypoint, keep the quickest of a few
    # slower speeds (down to a stop) that still passes the checks.
    for k in range(1, n_seg):
        if sigma[k] == 0.0:
            continue
        best_sigma = sigma[k]
        best_time = solved[k - 1][0].duration + solved[k][0].duration  # type: ignore[index]
        trials = []
        for factor in PASS_SPEED_TRIALS:
            sigma[k] = best_sigma * factor
            before, after = motion_of(k - 1), motion_of(k)
            if before is not None and after is not None:
                trials.append((before.duration + after.duration, sigma[k], (before, after)))
        chosen = best_sigma
        for total, trial_sigma, pair in sorted(trials, key=lambda t: t[0]):
            if total >= best_time:
                break
            sigma[k] = trial_sigma
            checked = [check(k - 1, pair[0]), check(k, pair[1])]
            if all(problem is None for _, problem in checked):
                solved[k - 1], solved[k] = checked[0][0], checked[1][0]
                chosen = trial_sigma
                break
        sigma[k] = chosen

    # ruckig meets a target only to its own precision: in its scaled units
    # (crhil.trajectory.motion) typically ~1e-16 of the range, at worst its
    # convergence tolerance, ~1e-10. A segment whose start misses where the
    # previous one really ends by more than JOIN_TOLERANCE is re-solved from
    # there and checked afresh (a tiny change of start can switch ruckig
    # from a straight phase-synchronized profile to a curved one). Only if
    # that fails the checks is the original kept, with the mismatch.
    span = upper - lower
    segments = []
    t0 = 0.0
    seg_start = start
    for i, entry in enumerate(solved):
        assert entry is not None  # every segment is solved in the first round
        motion, dev, dev_tau = entry
        motion_start = state(i)
        gap = max(
            float(np.max(np.abs(seg_start.position - motion_start.position) / span)),
            float(np.max(np.abs(seg_start.velocity - motion_start.velocity) / lim.max_velocity)),
            float(np.max(np.abs(seg_start.acceleration - motion_start.acceleration) / lim.max_acceleration)),
        )
        if gap > JOIN_TOLERANCE:
            actual = (seg_start.position, seg_start.velocity, seg_start.acceleration)
            fresh, problem = check(i, solver.segment(actual, raw_state(i + 1), describe(i)))
            if fresh is not None and problem is None:
                (motion, dev, dev_tau), motion_start = fresh, seg_start
        dev_tau.setflags(write=False)
        segments.append(
            Segment(
                start_time_s=t0,
                duration_s=motion.duration,
                start=motion_start,
                target=state(i + 1),
                deviation=dev,
                deviation_tau=dev_tau,
                motion=motion,
            )
        )
        t0 += motion.duration
        _, want_v, want_a = raw_state(i + 1)
        seg_start = end_state(motion, lim, want_v, want_a)
    return segments


def _pass_velocities(q: np.ndarray, lim: MotionLimits, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Direction (in velocity-limit units) and speed scale at each point.

    The velocity at point k is ``sigma[k] * direction[k] * max_velocity``.
    Point 0 (the start) and the last point get zero here; the start's
    velocity is the start state's own.
    """
    n = len(q)
    direction = np.zeros((n, 3))
    sigma = np.zeros(n)
    if n < 3 or fraction == 0.0:
        return direction, sigma
    # Segment displacements in "seconds at full speed" per DoF: the DoFs become comparable.
    d = np.diff(q, axis=0) / lim.max_velocity
    # Time of each segment cruising at `fraction` of the limit of its slowest DoF.
    cruise_s = np.max(np.abs(d), axis=1) / fraction
    # Time to reach full speed from rest under the acceleration and jerk limits.
    ramp_s = float(np.max(lim.max_velocity / lim.max_acceleration + lim.max_acceleration / lim.max_jerk))
    for k in range(1, n - 1):
        if float(d[k - 1] @ d[k]) <= 0.0:
            continue  # the path turns by 90 degrees or more: pass at rest
        # Per DoF, as in monotone (Fritsch-Carlson) interpolation: zero where
        # that DoF reverses, else the smaller of its rates on the two
        # neighbouring segments. No DoF then needs to overshoot a waypoint,
        # and every rate is at most `fraction` of the limit by construction.
        before, after = d[k - 1] / cruise_s[k - 1], d[k] / cruise_s[k]
        same = np.sign(before) == np.sign(after)
        v = np.where(same, np.sign(before) * np.minimum(np.abs(before), np.abs(after)), 0.0)
        speed = float(np.max(np.abs(v)))
        if speed == 0.0:
            continue
        # Reaching speed s from rest covers about s^2 * ramp_s / 2 (in the units
        # of d); keep that within the shorter neighbouring segment.
        room = math.sqrt(min(np.linalg.norm(d[k - 1]), np.linalg.norm(d[k])) / ramp_s)
        direction[k] = v / speed
        sigma[k] = min(speed, room)
    return direction, sigma
