"""A time-parameterized τ trajectory: ruckig segments chained end to end.

Each segment is one ruckig calculation from a start state to one target
state; the next segment starts where the previous one really ends (ruckig
meets its target to ~1e-16 of the range, see ``crhil.trajectory.chain``),
so position, velocity and acceleration are continuous across segments.
``Trajectory`` gives random access by time (``at_time``) and the setpoint
stream at a control rate (``sample``, ``setpoints``).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from crhil.errors import TrajectoryError
from crhil.trajectory.motion import Motion
from crhil.trajectory.setpoints import Setpoint, SetpointArrays, tendon_setpoints
from crhil.trajectory.state import ROUNDING_MARGIN, RUCKIG_PRECISION, MotionLimits, MotionState


@dataclass(frozen=True, slots=True, kw_only=True)
class Segment:
    """One ruckig motion from ``start`` to ``target``.

    Attributes
    ----------
    start_time_s, duration_s
        Where the segment sits on the trajectory's time axis [s].
    start, target
        The state the motion starts from and the target it was asked for
        (reached at the segment's end to ruckig's precision).
    deviation
        Largest distance of the checked samples from the straight line
        ``start.position`` → ``target.position``, in units of the path
        tolerance (≤ 1 means within tolerance in every DoF).
    deviation_tau : (3,) [N, N, m]
        Per-DoF largest component of that deviation.
    motion
        The ruckig trajectory, read in SI.
    """

    start_time_s: float
    duration_s: float
    start: MotionState
    target: MotionState
    deviation: float
    deviation_tau: np.ndarray
    motion: Motion


@dataclass(frozen=True, slots=True, kw_only=True)
class Trajectory:
    """A jerk-limited τ trajectory and its setpoint mapping.

    Times outside [0, ``duration_s``] hold the start or final state.

    Attributes
    ----------
    segments
        The chained ruckig motions, in time order (empty for a pure hold).
    start_state
        State at t = 0.
    limits
        The velocity, acceleration and jerk limits every segment obeys.
    lower, upper : (3,) [N, N, m]
        Box every sampled τ lies in (verified from ruckig's exact position
        extrema when the trajectory was made).
    pretension_n
        Added to both tendons of each pair in the tension setpoints [N].
    path_tolerance : (3,) [N, N, m]
        Unit of ``Segment.deviation``.
    kind
        ``"path"`` (from ``plan_trajectory``) or ``"ramp_down"``.
    """

    segments: tuple[Segment, ...]
    start_state: MotionState
    limits: MotionLimits
    lower: np.ndarray
    upper: np.ndarray
    pretension_n: float
    path_tolerance: np.ndarray
    kind: str
    _starts: tuple[float, ...] = ()
    _lo: tuple[float, ...] = ()
    _hi: tuple[float, ...] = ()
    _final: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.segments:
            last = self.segments[-1].motion
            final = last.at_time(last.duration)[0]
            object.__setattr__(
                self,
                "_final",
                tuple(min(max(x, lo), hi) for x, lo, hi in zip(final, self.lower, self.upper, strict=True)),
            )
        object.__setattr__(self, "_starts", tuple(s.start_time_s for s in self.segments))
        object.__setattr__(self, "_lo", tuple(float(x) for x in self.lower))
        object.__setattr__(self, "_hi", tuple(float(x) for x in self.upper))

    @property
    def duration_s(self) -> float:
        """Total duration [s]."""
        if not self.segments:
            return 0.0
        last = self.segments[-1]
        return last.start_time_s + last.duration_s

    @property
    def final_state(self) -> MotionState:
        """The state held after the end: where ruckig ends, at rest."""
        if not self.segments:
            return self.start_state
        return MotionState.at_rest(np.array(self._final))

    @property
    def path(self) -> np.ndarray:
        """The polyline the trajectory follows: start and every target, (M+1, 3) [N, N, m]."""
        points = [self.start_state.position] + [s.target.position for s in self.segments]
        return np.array(points)

    @property
    def segment_times_s(self) -> np.ndarray:
        """Start time of each segment and the end time, (M+1,) [s]."""
        return np.array([*self._starts, self.duration_s])

    @property
    def max_deviation(self) -> float:
        """Largest segment deviation, in units of ``path_tolerance``."""
        return max((s.deviation for s in self.segments), default=0.0)

    @property
    def max_deviation_tau(self) -> np.ndarray:
        """Per-DoF largest deviation from the path, (3,) [N, N, m]."""
        if not self.segments:
            return np.zeros(3)
        return np.max([s.deviation_tau for s in self.segments], axis=0)

    @property
    def stops(self) -> int:
        """How many intermediate targets are passed at rest."""
        return sum(1 for s in self.segments[:-1] if s.target.is_at_rest)

    def _evaluate(self, t_s: float) -> tuple[list[float], list[float], list[float]]:
        """Position, velocity, acceleration at ``t_s`` as plain lists (the hot path)."""
        if not math.isfinite(t_s):
            raise TrajectoryError(f"trajectory time must be finite, got {t_s!r}")
        if not self.segments or t_s <= 0.0:
            s = self.start_state
            return s.position.tolist(), s.velocity.tolist(), s.acceleration.tolist()
        if t_s >= self.duration_s:
            # Where ruckig ends (so the position is continuous), at rest: the
            # target velocity and acceleration are zero, ruckig's are ~1e-15.
            return list(self._final), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        k = bisect.bisect_right(self._starts, t_s) - 1
        seg = self.segments[k]
        local = min(t_s - seg.start_time_s, seg.duration_s)
        p, v, a = seg.motion.at_time(local)
        # ruckig's positions lie within its exact extrema, which were checked
        # against [lower, upper] when the trajectory was made; only its
        # precision (≤ RUCKIG_PRECISION of the range) can remain, removed here.
        lo, hi = self._lo, self._hi
        p = [min(max(p[0], lo[0]), hi[0]), min(max(p[1], lo[1]), hi[1]), min(max(p[2], lo[2]), hi[2])]
        return p, v, a

    def at_time(self, t_s: float) -> Setpoint:
        """The setpoint at ``t_s`` [s] since the trajectory's start (held outside [0, duration])."""
        p, v, a = self._evaluate(t_s)
        # One read-only buffer with views into it: a quarter of the cost of four arrays.
        buf = np.concatenate([p, v, a, tendon_setpoints(p, self.pretension_n)])
        buf.flags.writeable = False
        return Setpoint(t_s, buf[0:3], buf[3:6], buf[6:9], buf[9:13], p[2])

    def state_at(self, t_s: float) -> MotionState:
        """Position, velocity and acceleration at ``t_s`` [s] (to start a new trajectory from)."""
        p, v, a = self._evaluate(t_s)
        return MotionState(position=np.array(p), velocity=np.array(v), acceleration=np.array(a))

    def sample_count(self, dt_s: float) -> int:
        """Number of setpoints ``sample(dt_s)`` yields: t = 0, dt, ..., ≥ duration."""
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise TrajectoryError(f"control period dt_s must be a positive number, got {dt_s!r}")
        # The smallest k with k * dt_s >= duration, computed as the sample
        # times are (so a whole number of periods gains no extra sample).
        k = int(math.ceil(self.duration_s / dt_s))
        if k > 0 and (k - 1) * dt_s >= self.duration_s:
            k -= 1
        return k + 1

    def setpoints(self, dt_s: float) -> Iterator[Setpoint]:
        """Setpoints at t = k dt_s, k = 0 .. until the final state is reached."""
        n = self.sample_count(dt_s)
        for k in range(n):
            yield self.at_time(k * dt_s)

    def sample(self, dt_s: float) -> SetpointArrays:
        """All setpoints at the control period ``dt_s`` [s], as read-only arrays."""
        n = self.sample_count(dt_s)
        time_s = np.arange(n) * dt_s
        tau = np.empty((n, 3))
        vel = np.empty((n, 3))
        acc = np.empty((n, 3))
        for k in range(n):
            tau[k], vel[k], acc[k] = self._evaluate(float(time_s[k]))
        tensions = tendon_setpoints(tau, self.pretension_n)
        arrays = (time_s, tau, vel, acc, tensions, tau[:, 2].copy())
        for arr in arrays:
            arr.setflags(write=False)
        return SetpointArrays(*arrays)


def end_state(
    motion: Motion,
    limits: MotionLimits,
    velocity: np.ndarray | None = None,
    acceleration: np.ndarray | None = None,
) -> MotionState:
    """Where a ruckig trajectory really ends: its target only to ruckig's precision.

    The position is ruckig's own (within ~1e-16 of the range from the target).
    Velocity and acceleration within ``ROUNDING_MARGIN`` of their limits from
    the intended ``velocity`` and ``acceleration`` (3,) (default: zero) are
    taken as exactly those: ruckig leaves them
    off by ~1e-15, and an exact zero is what makes the next segment from
    rest a straight line (phase synchronization needs exact collinearity).
    """
    p, v, a = motion.at_time(motion.duration)
    want_v = np.zeros(3) if velocity is None else velocity
    want_a = np.zeros(3) if acceleration is None else acceleration
    got_v, got_a = np.array(v), np.array(a)
    close_v = np.abs(got_v - want_v) <= ROUNDING_MARGIN * limits.max_velocity
    close_a = np.abs(got_a - want_a) <= ROUNDING_MARGIN * limits.max_acceleration
    return MotionState(
        position=np.array(p),
        velocity=np.where(close_v, want_v, got_v),
        acceleration=np.where(close_a, want_a, got_a),
    )


def extrema_violation(motion: Motion, lower: np.ndarray, upper: np.ndarray) -> str | None:
    """Why ruckig's exact position extrema leave [lower, upper], or None."""
    margin = RUCKIG_PRECISION * (upper - lower)
    for i, ext in enumerate(motion.position_extrema):
        if ext.min < lower[i] - margin[i]:
            return f"DoF {i} reaches {ext.min:g} below its bound {lower[i]:g}"
        if ext.max > upper[i] + margin[i]:
            return f"DoF {i} reaches {ext.max:g} above its bound {upper[i]:g}"
    return None


def line_deviation(
    positions: np.ndarray, a: np.ndarray, b: np.ndarray, tolerance: np.ndarray
) -> tuple[float, np.ndarray]:
    """Distance of ``positions`` from the segment a→b, in units of ``tolerance``.

    Parameters
    ----------
    positions : (N, 3) [N, N, m]
    a, b : (3,) [N, N, m]
        Segment ends.
    tolerance : (3,) [N, N, m]
        Per-DoF scale: distances are measured after dividing each DoF by it.

    Returns
    -------
    deviation
        Largest scaled Euclidean distance to the closest point of the segment.
    deviation_tau : (3,) [N, N, m]
        Largest absolute per-DoF component of the offset, unscaled.
    """
    p = (np.asarray(positions) - a) / tolerance
    d = (b - a) / tolerance
    dd = float(d @ d)
    s = np.clip(p @ d / dd, 0.0, 1.0) if dd > 0.0 else np.zeros(len(p))
    offset = p - s[:, None] * d
    return float(np.max(np.linalg.norm(offset, axis=1), initial=0.0)), np.max(
        np.abs(offset) * tolerance, axis=0, initial=0.0
    )


# Bounds the cost of checking a long, slow segment (whose deviation also
# changes slowly).
MAX_CHECK_SAMPLES = 1000


def check_positions(motion: Motion, check_dt_s: float) -> np.ndarray:
    """Positions at uniform times about ``check_dt_s`` apart and at every DoF's extrema, (N, 3).

    At least 8 and at most ``MAX_CHECK_SAMPLES`` uniform samples. A motion
    of zero duration (ruckig's answer to a displacement of ~1e-16, such as a
    ramp-down from tau2 = -1e-16) asks for a zero spacing: it gets the 8.
    """
    duration = motion.duration
    steps = int(math.ceil(duration / check_dt_s)) if check_dt_s > 0.0 else 0
    n = min(max(8, steps), MAX_CHECK_SAMPLES) + 1
    times = list(np.linspace(0.0, duration, n))
    for ext in motion.position_extrema:
        times.extend((ext.t_min, ext.t_max))
    return motion.positions_at(times)
