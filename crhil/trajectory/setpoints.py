"""What the control loop sends: four tendon tensions and the elongation.

τ1 and τ2 are net tensions of opposing tendon pairs (0°/180° and 90°/270°):
tendon tensions T = (max(τ1,0), max(τ2,0), max(-τ1,0), max(-τ2,0)) [N]
(``crhil.model.parameters.tendon_tensions``).
A pretension p > 0 keeps slack tendons taut; it is added to *both* tendons of
a pair so that the net τ1 = T0 - T180 and τ2 = T90 - T270, which set the
bending, stay exactly those of the plan. (It adds 4p of axial compression the
plan did not model, which is why it defaults to 0 and should stay small.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crhil.model.parameters import tendon_tensions


def tendon_setpoints(tau: np.ndarray, pretension_n: float = 0.0) -> np.ndarray:
    """Tendon tensions for actuation ``tau``.

    Parameters
    ----------
    tau : (..., 3) [N, N, m]
        Actuation values; only τ1, τ2 are used.
    pretension_n
        Tension added to both tendons of each pair [N].

    Returns
    -------
    (..., 4) [N]
        Tensions of the tendons at 0°, 90°, 180°, 270°.
    """
    return tendon_tensions(tau) + pretension_n


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One control-cycle setpoint and the trajectory state behind it.

    Attributes
    ----------
    time_s
        Time since the trajectory's start [s].
    tau : (3,) [N, N, m]
        Actuation τ = (τ1, τ2, l).
    velocity : (3,) [N/s, N/s, m/s]
        dτ/dt.
    acceleration : (3,) [N/s², N/s², m/s²]
        d²τ/dt².
    tensions_n : (4,) [N]
        Tendon tension setpoints at 0°, 90°, 180°, 270°.
    elongation_m
        Backbone length setpoint l [m] (equals ``tau[2]``).
    """

    time_s: float
    tau: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    tensions_n: np.ndarray
    elongation_m: float


@dataclass(frozen=True, slots=True)
class SetpointArrays:
    """A sampled setpoint stream, one row per control cycle (read-only arrays).

    Attributes
    ----------
    time_s : (N,) [s]
    tau : (N, 3) [N, N, m]
    velocity : (N, 3) [N/s, N/s, m/s]
    acceleration : (N, 3) [N/s², N/s², m/s²]
    tensions_n : (N, 4) [N]
    elongation_m : (N,) [m]
    """

    time_s: np.ndarray
    tau: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    tensions_n: np.ndarray
    elongation_m: np.ndarray

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def __getitem__(self, k: int) -> Setpoint:
        return Setpoint(
            float(self.time_s[k]),
            self.tau[k],
            self.velocity[k],
            self.acceleration[k],
            self.tensions_n[k],
            float(self.elongation_m[k]),
        )

    def __iter__(self):  # type: ignore[no-untyped-def]
        for k in range(len(self)):
            yield self[k]
