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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crhil.errors import CrhilError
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
    """

    tension_n: np.ndarray
    excursion_m: np.ndarray
    length_m: float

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
