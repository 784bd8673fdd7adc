"""ruckig behind crhil's units: every call goes through ``MotionSolver``.

ruckig's root finding works to an absolute precision (about 1e-8 in its
own units). In SI that is nothing for a tension in newtons but a lot for a
length in metres: a target l was missed by up to 1e-8 m, which at a 2 ms
control period is a jerk of more than the elongation stage's whole limit.
So ruckig works in scaled units in which every DoF's range is
``SCALED_RANGE`` wide; its errors then shrink to ~1e-16 of the range. A
``Motion`` reads a ruckig trajectory back in SI.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import ruckig

from crhil.errors import TrajectoryError
from crhil.trajectory.state import MotionLimits, MotionState

SCALED_RANGE = 100.0

_OK_RESULTS = (ruckig.Result.Working, ruckig.Result.Finished)

State3 = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(position, velocity, acceleration), each (3,), SI."""


class Extremum(NamedTuple):
    """Exact position extrema of one DoF over a motion (SI, s)."""

    min: float
    max: float
    t_min: float
    t_max: float


class Motion:
    """One ruckig trajectory, read in SI units.

    Attributes
    ----------
    duration
        [s].
    """

    __slots__ = ("_trajectory", "_scale", "duration")

    def __init__(self, trajectory: ruckig.Trajectory, scale: tuple[float, float, float]) -> None:
        self._trajectory = trajectory
        self._scale = scale
        self.duration: float = trajectory.duration

    def at_time(self, t_s: float) -> tuple[list[float], list[float], list[float]]:
        """Position, velocity, acceleration at ``t_s`` [s], each 3 floats in SI."""
        p, v, a = self._trajectory.at_time(t_s)
        s0, s1, s2 = self._scale
        return (
            [p[0] * s0, p[1] * s1, p[2] * s2],
            [v[0] * s0, v[1] * s1, v[2] * s2],
            [a[0] * s0, a[1] * s1, a[2] * s2],
        )

    def positions_at(self, times_s: list[float]) -> np.ndarray:
        """Positions at each of ``times_s`` [s], (N, 3) SI (the checks' bulk read)."""
        at_time = self._trajectory.at_time
        return np.array([at_time(t)[0] for t in times_s]).reshape(-1, 3) * self._scale

    @property
    def position_extrema(self) -> list[Extremum]:
        """ruckig's exact position extrema per DoF, in SI."""
        return [
            Extremum(e.min * s, e.max * s, e.t_min, e.t_max)
            for e, s in zip(self._trajectory.position_extrema, self._scale, strict=True)
        ]

    def max_abs_jerk(self) -> np.ndarray:
        """Largest |jerk| of any phase of ruckig's profiles, per DoF, (3,) SI."""
        worst = np.zeros(3)
        for section in self._trajectory.profiles:
            for dof, profile in enumerate(section):
                jerks = [*profile.j, *profile.brake.j, *profile.accel.j]
                worst[dof] = max(worst[dof], max(abs(j) for j in jerks) * self._scale[dof])
        return worst


class MotionSolver:
    """ruckig's offline calculation in scaled units, for one robot's limits.

    Parameters
    ----------
    limits
        Velocity, acceleration and jerk limits (SI).
    span : (3,) [N, N, m]
        Each DoF's range; ruckig sees it as ``SCALED_RANGE`` units wide.
    """

    def __init__(self, limits: MotionLimits, span: np.ndarray) -> None:
        self.limits = limits
        self._si_per_unit = np.asarray(span, dtype=float) / SCALED_RANGE
        self._scale = tuple(float(x) for x in self._si_per_unit)
        self._otg = ruckig.Ruckig(3)

    def _input(self, start: State3, target: State3, limits: tuple[np.ndarray, ...]) -> ruckig.InputParameter:
        u = self._si_per_unit
        inp = ruckig.InputParameter(3)
        inp.current_position = (start[0] / u).tolist()
        inp.current_velocity = (start[1] / u).tolist()
        inp.current_acceleration = (start[2] / u).tolist()
        inp.target_position = (target[0] / u).tolist()
        inp.target_velocity = (target[1] / u).tolist()
        inp.target_acceleration = (target[2] / u).tolist()
        inp.max_velocity = (limits[0] / u).tolist()
        inp.max_acceleration = (limits[1] / u).tolist()
        inp.max_jerk = (limits[2] / u).tolist()
        return inp

    def segment(self, start: State3, target: State3, what: str) -> Motion:
        """The phase-synchronized motion from ``start`` to ``target``.

        Between two states at rest the motion is an exact straight line:
        ruckig's phase synchronization alone gives up on a line (and falls
        back to a curve) when the DoFs' limits are in different ratios to
        their displacements. Limiting every moving DoF to the same fraction
        of its displacement (the line's own limits, never above the DoF's)
        makes all DoFs scaled copies of one profile.
        """
        lim = self.limits
        limits: tuple[np.ndarray, ...] = (lim.max_velocity, lim.max_acceleration, lim.max_jerk)
        at_rest = not (np.any(start[1]) or np.any(start[2]) or np.any(target[1]) or np.any(target[2]))
        if at_rest:
            span = np.abs(target[0] - start[0])
            # DoFs that (all but) stay put keep their own limits; they do not move.
            moving = span > 1e-12 * self._si_per_unit * SCALED_RANGE
            if np.any(moving):
                limits = tuple(
                    np.where(
                        moving, np.minimum(float(np.min(limit[moving] / span[moving])) * span, limit), limit
                    )
                    for limit in limits
                )
        inp = self._input(start, target, limits)
        inp.synchronization = ruckig.Synchronization.Phase
        return self._calculate(inp, what)

    def brake(self, state: MotionState) -> Motion:
        """Each DoF's time-optimal stop from ``state`` (velocity control, unsynchronized).

        Braking as hard as the limits allow is also the stop that travels
        least far, so a state taken from any trajectory that stays in
        bounds stops in bounds here too.
        """
        lim = self.limits
        zero = np.zeros(3)
        inp = self._input(
            (state.position, state.velocity, state.acceleration),
            (state.position, zero, zero),
            (lim.max_velocity, lim.max_acceleration, lim.max_jerk),
        )
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.synchronization = ruckig.Synchronization.No
        return self._calculate(inp, "braking to rest")

    def _calculate(self, inp: ruckig.InputParameter, what: str) -> Motion:
        return Motion(calculate(self._otg, inp, what), self._scale)  # type: ignore[arg-type]


# Ruckig 0.19 refuses ("error in step 1") some motions whose displacement
# sits exactly on the boundary between two of its profile shapes: from rest,
# a DoF moving 2 a_max^3 / j_max^2 (the paper's robot: exactly 2 N of tension,
# so every ramp-down from tau1 = +-2 N). Shrinking the jerk limit by a hair
# moves that boundary off the displacement; the motion stays within the
# limits and is slower by the same hair. Each factor is tried in turn.
JERK_RETRY_FACTORS = (1.0 - 1e-9, 1.0 - 1e-6, 1.0 - 1e-3)


def calculate(otg: ruckig.Ruckig, inp: ruckig.InputParameter, what: str) -> ruckig.Trajectory:
    """Run ruckig's offline calculation; any failure is a ``TrajectoryError`` naming ``what``.

    A refusal is retried with the jerk limit shrunk by each of
    ``JERK_RETRY_FACTORS`` (ruckig's profile-boundary cases, above); only
    when every one fails is the first refusal raised.
    """
    try:
        return _calculate_once(otg, inp, what)
    except TrajectoryError as first:
        jerk = list(inp.max_jerk)
        for factor in JERK_RETRY_FACTORS:
            inp.max_jerk = [j * factor for j in jerk]
            try:
                return _calculate_once(otg, inp, what)
            except TrajectoryError:
                continue
            finally:
                inp.max_jerk = jerk
        raise first from None


def _calculate_once(otg: ruckig.Ruckig, inp: ruckig.InputParameter, what: str) -> ruckig.Trajectory:
    trajectory = ruckig.Trajectory(otg.degrees_of_freedom)
    try:
        result = otg.calculate(inp, trajectory)
    except ruckig.RuckigError as exc:
        reason = " ".join(str(exc).replace("[ruckig]", "").split())
        raise TrajectoryError(f"ruckig rejected {what}: {reason}") from None
    if result not in _OK_RESULTS:
        raise TrajectoryError(f"ruckig failed on {what}: {result.name}")
    return trajectory
