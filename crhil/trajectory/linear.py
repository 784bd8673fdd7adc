"""The ramp that needs no solver: straight to zero tension at the rate limit, length held.

The safe end's fallback when ruckig gives no ramp-down (or the ramp
aborts). It limits only the rate, not acceleration or jerk: a tension
that was rising at the limit starts falling at the limit in one cycle.
Every value it yields lies within the robot's bounds, whatever the state
it starts from (that state is clipped to them first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crhil.model import RobotParameters
from crhil.trajectory.setpoints import Setpoint, tendon_setpoints
from crhil.trajectory.state import MotionState


@dataclass(frozen=True, slots=True)
class LinearRamp:
    """τ1, τ2 straight to zero at ``rate_n_per_s``, the length held.

    Attributes
    ----------
    start : (3,) [N, N, m]
        Where it starts (within the robot's bounds).
    rate_n_per_s
        The tension rate, the robot's limit [N/s].
    """

    start: np.ndarray
    rate_n_per_s: float

    @property
    def duration_s(self) -> float:
        """Time to reach zero tension [s]."""
        return float(np.max(np.abs(self.start[:2]))) / self.rate_n_per_s

    def at_time(self, t_s: float) -> Setpoint:
        """The setpoint ``t_s`` [s] into the ramp (zero tension after its end)."""
        pair = self.start[:2]
        step = self.rate_n_per_s * max(float(t_s), 0.0)
        moved = np.sign(pair) * np.maximum(np.abs(pair) - step, 0.0)
        tau = np.array([moved[0], moved[1], self.start[2]])
        velocity = np.array([*(-np.sign(moved) * self.rate_n_per_s), 0.0])
        return Setpoint(time_s=float(t_s), tau=tau, velocity=velocity, acceleration=np.zeros(3),
                        tensions_n=tendon_setpoints(tau), elongation_m=float(tau[2]))


def linear_ramp(state: MotionState, robot: RobotParameters) -> LinearRamp:
    """A ``LinearRamp`` from ``state`` (its position clipped to the robot's bounds).

    A non-finite τ component is taken as zero tension (or, for the length,
    as the middle of the travel): the ramp must start from something sendable.
    """
    lower, upper = robot.tau_lower, robot.tau_upper
    position = np.asarray(state.position, dtype=float).copy()
    fill = np.array([0.0, 0.0, 0.5 * (lower[2] + upper[2])])
    position = np.where(np.isfinite(position), position, fill)
    return LinearRamp(start=np.clip(position, lower, upper), rate_n_per_s=float(robot.max_tension_rate_n_per_s))
