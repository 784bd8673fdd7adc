"""Frozen values describing the robot and the elastic world it touches.

SI units throughout. These are plain values: validation of user input
happens where the TOML is read (``crhil.config``); the checks here guard
against values no robot can have.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.errors import ConfigError

TENDON_ANGLES_RAD = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)

ROBOT_MATCH_REL_TOL = 1e-12
"""Two robots are the same when every parameter agrees to this relative tolerance.

Relative, because the parameters span fourteen orders of magnitude (a 1 mm
radius, a 50 GPa modulus), so no absolute tolerance fits them all; 1e-12 lets
through a value printed to 13 significant digits and read back, and no
difference a person would set on purpose. Plan, run and calibration files
store the fingerprint exactly, so a match is in practice an equality.
"""


def tendon_tensions(tau: np.ndarray) -> np.ndarray:
    """The tendon tensions that realise the net actuation ``tau``.

    tau1 and tau2 are the net tensions of the opposing pairs (0/180 and 90/270
    degrees): T = (max(tau1, 0), max(tau2, 0), max(-tau1, 0), max(-tau2, 0)).

    Parameters
    ----------
    tau : (..., 3) [N, N, m]
        Actuation; only tau1 and tau2 are read.

    Returns
    -------
    (..., 4) [N]
        Tensions of the tendons at 0, 90, 180 and 270 degrees.
    """
    pair = np.asarray(tau, dtype=float)[..., :2]
    tensions = np.concatenate([pair, -pair], axis=-1)
    # Zeroing only what is negative is max(x, 0.0) exactly, the sign of a zero included.
    tensions[tensions < 0.0] = 0.0
    return tensions


def net_actuation(tensions_n: np.ndarray, length_m: float) -> np.ndarray:
    """The net actuation of four tendon tensions: tau = (T0 - T180, T90 - T270, l).

    The model takes each antagonistic pair as one signed tension, so
    co-contraction's extra axial load (sum T / EA, micrometres) is not
    represented.

    Parameters
    ----------
    tensions_n : (4,) [N]
        Tensions of the tendons at 0, 90, 180 and 270 degrees.
    length_m
        Backbone length l [m].

    Returns
    -------
    (3,) [N, N, m]
    """
    t = np.asarray(tensions_n, dtype=float)
    return np.array([t[0] - t[2], t[1] - t[3], length_m])


def _same_parameter(stored: object, value: float) -> bool:
    return (isinstance(stored, (int, float)) and not isinstance(stored, bool)
            and math.isclose(float(stored), value, rel_tol=ROBOT_MATCH_REL_TOL, abs_tol=0.0))


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotParameters:
    """A single-segment, four-tendon continuum robot (defaults: the paper's).

    Attributes
    ----------
    backbone_radius_m, youngs_modulus_pa, shear_modulus_pa
        Backbone rod geometry and material.
    tendon_offset_m
        Distance of the four parallel tendons from the centreline.
    max_tension_n
        Bound on |tau1| and |tau2|.
    min_length_m, max_length_m
        Bounds on the backbone length l.
    max_tension_rate_n_per_s, max_tension_accel_n_per_s2, max_tension_jerk_n_per_s3
        Kinematic limits of the tension drives (used by the trajectory).
    max_length_rate_m_per_s, max_length_accel_m_per_s2, max_length_jerk_m_per_s3
        Kinematic limits of the elongation stage.
    """

    backbone_radius_m: float = 1.0e-3
    youngs_modulus_pa: float = 50.0e9
    shear_modulus_pa: float = 20.0e9
    tendon_offset_m: float = 15.0e-3
    max_tension_n: float = 70.0
    min_length_m: float = 0.025
    max_length_m: float = 0.100
    max_tension_rate_n_per_s: float = 20.0
    max_tension_accel_n_per_s2: float = 100.0
    max_tension_jerk_n_per_s3: float = 1000.0
    max_length_rate_m_per_s: float = 0.02
    max_length_accel_m_per_s2: float = 0.1
    max_length_jerk_m_per_s3: float = 1.0

    def __post_init__(self) -> None:
        positive = (
            "backbone_radius_m",
            "youngs_modulus_pa",
            "shear_modulus_pa",
            "tendon_offset_m",
            "max_tension_n",
            "min_length_m",
            "max_tension_rate_n_per_s",
            "max_tension_accel_n_per_s2",
            "max_tension_jerk_n_per_s3",
            "max_length_rate_m_per_s",
            "max_length_accel_m_per_s2",
            "max_length_jerk_m_per_s3",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"robot.{name} must be a positive number, got {value!r}")
        if not self.max_length_m > self.min_length_m:
            raise ConfigError("robot.max_length_m must exceed robot.min_length_m")

    @property
    def stiffness_diag(self) -> np.ndarray:
        """C = diag(EI, EI, GJ, GA, GA, EA), shape (6,), [N m^2, N m^2, N m^2, N, N, N]."""
        r = self.backbone_radius_m
        area = math.pi * r * r
        inertia = math.pi * r**4 / 4.0
        e, g = self.youngs_modulus_pa, self.shear_modulus_pa
        return np.array(
            [e * inertia, e * inertia, g * 2.0 * inertia, g * area, g * area, e * area]
        )

    @property
    def tau_lower(self) -> np.ndarray:
        """Lower actuation bound, shape (3,), [N, N, m]."""
        return np.array([-self.max_tension_n, -self.max_tension_n, self.min_length_m])

    @property
    def tau_upper(self) -> np.ndarray:
        """Upper actuation bound, shape (3,), [N, N, m]."""
        return np.array([self.max_tension_n, self.max_tension_n, self.max_length_m])

    def tau_violation(self, tau: np.ndarray, *, slack: float = 1e-12) -> str | None:
        """Describe why ``tau`` (3,) [N, N, m] is outside the limits, or None."""
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (3,) or not np.all(np.isfinite(tau)):
            return f"tau must be 3 finite numbers, got {tau.tolist()!r}"
        names = ("tau1", "tau2", "length")
        units = ("N", "N", "m")
        for i in range(3):
            lo, hi = self.tau_lower[i], self.tau_upper[i]
            if not (lo - slack <= tau[i] <= hi + slack):
                return f"{names[i]} = {tau[i]:g} {units[i]} is outside [{lo:g}, {hi:g}] {units[i]}"
        return None

    def tendon_tensions(self, tau: np.ndarray) -> np.ndarray:
        """Tensions of the tendons at 0, 90, 180, 270 degrees for ``tau``; see ``tendon_tensions``."""
        return tendon_tensions(tau)

    def net_actuation(self, tensions_n: np.ndarray, length_m: float, *,
                      within_limits: bool = False) -> np.ndarray:
        """tau (3,) [N, N, m] from four tendon tensions (4,) [N]; see ``net_actuation``.

        ``within_limits`` clips it into [``tau_lower``, ``tau_upper``]:
        measured tensions carry noise past a limit the plan respects.
        """
        tau = net_actuation(tensions_n, length_m)
        return np.clip(tau, self.tau_lower, self.tau_upper) if within_limits else tau

    def differing(self, other: RobotParameters | Mapping[str, Any]) -> tuple[str, ...]:
        """The parameters on which ``other`` is not this robot, in field order, then the names it has
        that are no parameter.

        ``other`` is a robot or a fingerprint as stored in a file (``fingerprint()``).
        A parameter differs when it is missing, not a number, or not within a relative
        ``ROBOT_MATCH_REL_TOL`` of this robot's.
        """
        theirs = other.fingerprint() if isinstance(other, RobotParameters) else other
        out = [name for name, value in self.fingerprint().items()
               if not _same_parameter(theirs.get(name), value)]
        out.extend(name for name in theirs if name not in self.__dataclass_fields__)
        return tuple(out)

    def matches(self, other: RobotParameters | Mapping[str, Any]) -> bool:
        """Whether ``other`` (a robot or a stored fingerprint) is this robot (see ``differing``)."""
        return not self.differing(other)

    def fingerprint(self) -> dict[str, float]:
        """The parameters as a plain dict (written into plan and run files)."""
        return {name: float(getattr(self, name)) for name in self.__dataclass_fields__}


@dataclass(frozen=True, slots=True, kw_only=True)
class Obstacle:
    """An elastic object: a solid core of ``radius_m`` around a point or a
    segment, inside a potential field reaching ``field_radius_m``.

    A sphere is the degenerate capsule whose ``start_m`` equals ``end_m``.

    Attributes
    ----------
    shape
        ``"sphere"`` or ``"capsule"``.
    start_m, end_m
        Segment end points, each (3,) [m] in the base frame.
    radius_m
        Solid radius a: the backbone closer than this is a collision.
    field_radius_m
        Field radius b > a.
    stiffness_n_per_m2
        k: force per unit rod length per metre of penetration into the field.
    """

    shape: str
    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    radius_m: float
    field_radius_m: float
    stiffness_n_per_m2: float

    def __post_init__(self) -> None:
        if self.shape not in ("sphere", "capsule"):
            raise ConfigError(f"obstacle shape must be 'sphere' or 'capsule', got {self.shape!r}")
        if not (self.radius_m > 0.0 and math.isfinite(self.radius_m)):
            raise ConfigError(f"obstacle radius_m must be positive, got {self.radius_m!r}")
        if not (self.field_radius_m > self.radius_m and math.isfinite(self.field_radius_m)):
            raise ConfigError(
                f"obstacle field_radius_m ({self.field_radius_m!r}) must exceed radius_m "
                f"({self.radius_m!r})"
            )
        if not (self.stiffness_n_per_m2 >= 0.0 and math.isfinite(self.stiffness_n_per_m2)):
            raise ConfigError("obstacle stiffness_n_per_m2 must be a non-negative number")
        if self.shape == "capsule" and math.dist(self.start_m, self.end_m) <= 1e-9:
            raise ConfigError("capsule obstacle has zero length (start_m equals end_m)")

    @classmethod
    def sphere(
        cls,
        *,
        center_m: tuple[float, float, float],
        radius_m: float,
        field_radius_m: float,
        stiffness_n_per_m2: float,
    ) -> Obstacle:
        c = tuple(float(v) for v in center_m)
        return cls(
            shape="sphere",
            start_m=c,  # type: ignore[arg-type]
            end_m=c,  # type: ignore[arg-type]
            radius_m=radius_m,
            field_radius_m=field_radius_m,
            stiffness_n_per_m2=stiffness_n_per_m2,
        )

    def packed(self) -> list[float]:
        """The 9 numbers the compiled model reads for this obstacle."""
        return [
            *self.start_m,
            *self.end_m,
            self.radius_m,
            self.field_radius_m,
            self.stiffness_n_per_m2,
        ]

    def as_dict(self) -> dict[str, object]:
        d: dict[str, object] = {"shape": self.shape}
        if self.shape == "sphere":
            d["center_m"] = list(self.start_m)
        else:
            d["start_m"] = list(self.start_m)
            d["end_m"] = list(self.end_m)
        d["radius_m"] = self.radius_m
        d["field_radius_m"] = self.field_radius_m
        d["stiffness_n_per_m2"] = self.stiffness_n_per_m2
        return d


OBSTACLE_WIDTH = 9


@dataclass(frozen=True, slots=True, kw_only=True)
class World:
    """The robot's surroundings: elastic obstacles and an optional tip wrench.

    Attributes
    ----------
    obstacles
        The elastic objects.
    tip_wrench_world
        (6,) [N m, N] moment and force applied at the tip, world frame.
    """

    obstacles: tuple[Obstacle, ...] = ()
    tip_wrench_world: tuple[float, float, float, float, float, float] = field(
        default=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    )
