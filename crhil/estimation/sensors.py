"""What the rig measures each cycle, and the measurement models that need no rod.

Nine physical channels in three groups:

========== ======================= ===================================
group      channels                model
========== ======================= ===================================
tension    ``load_cell_0..3``      T(tau) = (max(t1,0), max(t2,0), max(-t1,0), max(-t2,0))
excursion  ``encoder_0..3``        tendon path length - l (``StaticsModel.measure``)
length     ``length``              l = tau[2]
========== ======================= ===================================

plus the pseudo-measurement group ``constraint`` (F(lambda, tau) = 0, six
rows). Channel i of a group is the tendon at 90 i degrees.

An optional tip tracker (an EM tracker or a camera, registered to the
robot's base; :class:`TipTracker`) adds the tip's position when a reading
arrived since the last cycle. It enters the world's estimate
(:mod:`crhil.estimation.world`), where the tip is a function of tau and
the world's parameters.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from crhil.errors import ConfigError, CrhilError
from crhil.model.parameters import tendon_tensions

GROUPS = ("tension", "excursion", "length", "constraint")
SENSOR_GROUPS = GROUPS[:3]
CHANNELS = (
    "load_cell_0", "load_cell_1", "load_cell_2", "load_cell_3",
    "encoder_0", "encoder_1", "encoder_2", "encoder_3",
    "length",
)
# Rows of each group in the stacked 15-vector (tension, excursion, length, constraint).
GROUP_ROWS = {"tension": slice(0, 4), "excursion": slice(4, 8), "length": slice(8, 9), "constraint": slice(9, 15)}
N_SENSOR_ROWS = 9
N_ROWS = 15


class EstimationError(CrhilError):
    """Input the estimator cannot use: a mis-shaped reading or command."""


@dataclass(frozen=True, slots=True)
class SensorReading:
    """One cycle's feedback from the rig.

    A channel that did not report this cycle is NaN; the estimator leaves it
    out of the update (and out of its group's NIS).

    Attributes
    ----------
    tension_n
        (4,) [N] load-cell tensions of the tendons at 0, 90, 180, 270 degrees.
    excursion_m
        (4,) [m] tendon excursions from the motor encoders (path length - l,
        negative = shortened), same order.
    length_m
        Backbone length l from the elongation encoder [m].
    tip_position_m
        (3,) [m] the tip tracker's reading in the base frame, when one
        arrived since the last cycle (None: no tracker, or no new reading).
    tip_age_s
        How long before this reading the tracker's arrived [s].
    """

    tension_n: np.ndarray
    excursion_m: np.ndarray
    length_m: float
    tip_position_m: np.ndarray | None = None
    tip_age_s: float = 0.0

    def __post_init__(self) -> None:
        tension = np.asarray(self.tension_n, dtype=float)
        excursion = np.asarray(self.excursion_m, dtype=float)
        # filterpy would broadcast a mis-shaped z into x without a word: refuse here.
        if tension.shape != (4,):
            raise EstimationError(f"tension_n must have shape (4,), got {tension.shape}")
        if excursion.shape != (4,):
            raise EstimationError(f"excursion_m must have shape (4,), got {excursion.shape}")
        length = float(self.length_m)
        for values in (tension, excursion, np.array([length])):
            if np.any(np.isinf(values)):
                raise EstimationError("a sensor reading is infinite (use NaN for a missing channel)")
        object.__setattr__(self, "tension_n", tension)
        object.__setattr__(self, "excursion_m", excursion)
        object.__setattr__(self, "length_m", length)
        if self.tip_position_m is not None:
            tip = np.asarray(self.tip_position_m, dtype=float)
            if tip.shape != (3,) or not np.all(np.isfinite(tip)):
                raise EstimationError(f"tip_position_m must be 3 finite numbers, got {tip.tolist()}")
            object.__setattr__(self, "tip_position_m", tip)

    def stacked(self) -> np.ndarray:
        """The nine channels in ``CHANNELS`` order, (9,) [N, m]."""
        return np.concatenate([self.tension_n, self.excursion_m, [self.length_m]])

    @classmethod
    def from_stacked(cls, z: np.ndarray) -> SensorReading:
        """Inverse of :meth:`stacked`."""
        z = np.asarray(z, dtype=float)
        if z.shape != (N_SENSOR_ROWS,):
            raise EstimationError(f"a stacked reading must have shape (9,), got {z.shape}")
        return cls(z[0:4].copy(), z[4:8].copy(), float(z[8]))


def tension_model(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted load-cell tensions and their Jacobian in (tau1, tau2).

    Parameters
    ----------
    tau
        (3,) [N, N, m].

    Returns
    -------
    tensions
        (4,) [N].
    jacobian
        (4, 2) d tensions / d(tau1, tau2). At exactly zero the kink's two
        one-sided slopes are averaged (1/2 each), so neither tendon of the
        pair is blind to the sign.
    """
    t1, t2 = float(tau[0]), float(tau[1])
    tensions = tendon_tensions(tau)
    jac = np.zeros((4, 2))
    for axis, t in ((0, t1), (1, t2)):
        pos = 1.0 if t > 0.0 else 0.5 if t == 0.0 else 0.0
        jac[axis, axis] = pos
        jac[axis + 2, axis] = -(1.0 - pos)
    return tensions, jac


# What a robot file's ``[tip_tracker]`` may state, and the range of each.
TIP_TRACKER_RANGES = {
    "noise_std_m": (1.0e-6, 5.0e-3),
    "registration_std_m": (0.0, 1.0e-2),
    "rate_hz": (1.0, 1000.0),
}


@dataclass(frozen=True, slots=True, kw_only=True)
class TipTracker:
    """The host's knowledge of a tip tracker on the rig (a robot file's ``[tip_tracker]`` table).

    Every value is the device's and its registration's, from its datasheet
    and the registration's residual: there are no defaults.

    Attributes
    ----------
    noise_std_m
        One sigma of a reading's white noise, per axis [m] (an NDI Aurora's
        5-DOF sensor: about 0.1-0.5 mm in its volume; a calibrated stereo
        camera: 0.05-0.2 mm).
    registration_std_m
        One sigma of the constant error of the tracker's registration to the
        robot's base, per axis [m]. The world filter estimates this offset
        with the world (three more parameters) when it is above zero.
    rate_hz
        The tracker's reading rate: a tracker that sent nothing for ten of
        its periods is reported silent (the run goes on without it).
    """

    noise_std_m: float
    registration_std_m: float
    rate_hz: float

    def __post_init__(self) -> None:
        for name, (lo, hi) in TIP_TRACKER_RANGES.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
                    or not lo <= value <= hi:
                raise EstimationError(f"tip_tracker.{name} must be a number in [{lo:g}, {hi:g}], got {value!r}")

    @property
    def silent_after_s(self) -> float:
        return 10.0 / self.rate_hz

    def as_dict(self) -> dict[str, float]:
        return {"noise_std_m": self.noise_std_m, "registration_std_m": self.registration_std_m,
                "rate_hz": self.rate_hz}


def tip_tracker_from_table(table: Any, source: str) -> TipTracker:
    """``TipTracker`` from a robot file's ``[tip_tracker]`` table; one line naming file and key."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: tip_tracker must be a table")
    for key in table:
        if key not in TIP_TRACKER_RANGES:
            raise ConfigError(f"{source}: tip_tracker.{key} is not a known key "
                              f"(known: {', '.join(TIP_TRACKER_RANGES)})")
    missing = [key for key in TIP_TRACKER_RANGES if key not in table]
    if missing:
        raise ConfigError(f"{source}: tip_tracker.{missing[0]} is missing (the tracker's own figure; no default)")
    try:
        return TipTracker(**{key: table[key] for key in TIP_TRACKER_RANGES})
    except EstimationError as exc:
        raise ConfigError(f"{source}: {exc}") from None
