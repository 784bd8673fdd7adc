"""Kinematic limits and states of the three actuation DoFs τ = (τ1, τ2, l).

Units per DoF follow τ: [N, N, m] for positions, [N/s, N/s, m/s] for
velocities, [N/s², N/s², m/s²] for accelerations, [N/s³, N/s³, m/s³] for jerks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crhil.errors import ConfigError, LimitError
from crhil.model import RobotParameters

DOF_NAMES = ("tau1", "tau2", "length")
DOF_UNITS = ("N", "N", "m")

# Values computed by ruckig may exceed a limit by rounding; anything beyond
# this relative margin is a real violation.
ROUNDING_MARGIN = 1e-9

# How far (as a fraction of a DoF's range) ruckig's end may miss its target
# or its extrema overshoot a bound on which the motion starts or ends.
# In the scaled units of crhil.trajectory.motion ruckig is ~1e-16 off; its
# own convergence tolerance (~1e-8 of a unit = 1e-10 of the range) is the
# worst case. Targets on a bound are moved this far inside so ruckig's end
# stays inside too.
RUCKIG_PRECISION = 1e-9


def _frozen_vector(value: object, name: str) -> np.ndarray:
    v = np.array(value, dtype=float)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise LimitError(f"{name} must be 3 finite numbers, got {np.asarray(value).tolist()!r}")
    v.setflags(write=False)
    return v


@dataclass(frozen=True, slots=True, kw_only=True)
class MotionLimits:
    """Per-DoF velocity, acceleration and jerk limits.

    Attributes
    ----------
    max_velocity : (3,) [N/s, N/s, m/s]
    max_acceleration : (3,) [N/s², N/s², m/s²]
    max_jerk : (3,) [N/s³, N/s³, m/s³]
    """

    max_velocity: np.ndarray
    max_acceleration: np.ndarray
    max_jerk: np.ndarray

    def __post_init__(self) -> None:
        for name in ("max_velocity", "max_acceleration", "max_jerk"):
            v = np.array(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or not np.all(v > 0.0):
                raise ConfigError(f"motion limit {name} must be 3 positive numbers, got {v.tolist()!r}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)

    @classmethod
    def from_robot(cls, robot: RobotParameters) -> MotionLimits:
        """The limits of the tension drives (τ1, τ2) and the elongation stage (l)."""
        t, ln = robot.max_tension_rate_n_per_s, robot.max_length_rate_m_per_s
        return cls(
            max_velocity=np.array([t, t, ln]),
            max_acceleration=np.array(
                [
                    robot.max_tension_accel_n_per_s2,
                    robot.max_tension_accel_n_per_s2,
                    robot.max_length_accel_m_per_s2,
                ]
            ),
            max_jerk=np.array(
                [
                    robot.max_tension_jerk_n_per_s3,
                    robot.max_tension_jerk_n_per_s3,
                    robot.max_length_jerk_m_per_s3,
                ]
            ),
        )

    def violation(self, state: MotionState) -> str | None:
        """Why ``state``'s velocity or acceleration exceeds these limits, or None."""
        for label, values, limit, unit in (
            ("velocity", state.velocity, self.max_velocity, "/s"),
            ("acceleration", state.acceleration, self.max_acceleration, "/s^2"),
        ):
            for i in range(3):
                if abs(values[i]) > limit[i] * (1.0 + ROUNDING_MARGIN):
                    return (
                        f"{DOF_NAMES[i]} {label} {values[i]:g} {DOF_UNITS[i]}{unit} exceeds "
                        f"its limit {limit[i]:g} {DOF_UNITS[i]}{unit}"
                    )
        return None


@dataclass(frozen=True, slots=True, kw_only=True)
class MotionState:
    """Position, velocity and acceleration of the three DoFs at one instant.

    Attributes
    ----------
    position : (3,) [N, N, m]
        τ = (τ1, τ2, l).
    velocity : (3,) [N/s, N/s, m/s]
    acceleration : (3,) [N/s², N/s², m/s²]
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray

    def __post_init__(self) -> None:
        for name in ("position", "velocity", "acceleration"):
            object.__setattr__(self, name, _frozen_vector(getattr(self, name), f"motion state {name}"))

    @classmethod
    def at_rest(cls, position: np.ndarray) -> MotionState:
        """The state holding ``position`` (3,) [N, N, m] still."""
        return cls(position=position, velocity=np.zeros(3), acceleration=np.zeros(3))

    @property
    def is_at_rest(self) -> bool:
        return not (np.any(self.velocity) or np.any(self.acceleration))


def tau_bounds(robot: RobotParameters, pretension_n: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on τ that keep every tendon setpoint in [0, max_tension_n].

    A pretension p is added to both tendons of a pair (see
    ``crhil.trajectory.setpoints``), so the active tendon carries |τ| + p and
    |τ1|, |τ2| must stay within max_tension_n - p.

    Returns
    -------
    lower, upper : (3,) [N, N, m]
    """
    if not (math.isfinite(pretension_n) and 0.0 <= pretension_n < robot.max_tension_n):
        raise ConfigError(
            f"pretension_n must lie in [0, max_tension_n = {robot.max_tension_n:g}) N, got {pretension_n!r}"
        )
    t = robot.max_tension_n - pretension_n
    while pretension_n + t > robot.max_tension_n:  # the difference rounded up: p + t must not
        t = math.nextafter(t, 0.0)
    return np.array([-t, -t, robot.min_length_m]), np.array([t, t, robot.max_length_m])
