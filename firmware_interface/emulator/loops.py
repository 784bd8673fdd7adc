"""The drives' control loops: a tendon's tension loop and the elongation stage's position loop.

Each is a rate-limited reference followed by a first-order lag. The loops
know nothing of frames or node states beyond what they are told: the drive
says whether it is enabled, and refuses a setpoint the loop does not accept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_interface.protocol import DriveState

# Setpoints are compared with the drive's limits after the DBC's rounding.
SETPOINT_TOLERANCE_N = 0.006
SETPOINT_TOLERANCE_M = 1.5e-6
# Safe-state ramp on e-stop: the brake releases the tendon within ~a tick.
ESTOP_RATE_FACTOR = 20.0
# The stage faults this far outside its travel (the setpoint check keeps it inside).
TRAVEL_MARGIN_M = 1e-4


def _rate_limited(value: float, target: float, step: float) -> float:
    return value + min(max(target - value, -step), step)


@dataclass(slots=True)
class TensionLoop:
    """One tendon drive's tension loop, closed on its own load cell.

    ``setpoint_n`` is in load-cell units: the drive drives its reading,
    gain * true + offset, to the setpoint, so the true tension settles at
    (setpoint - offset) / gain. Only calibrated setpoints give the tension
    the host wants.
    """

    setpoint_n: float = 0.0
    reference_n: float = 0.0
    tension_n: float = 0.0
    # Power-up brake: a drive that has never been enabled holds the tension
    # the robot was left with; once enabled, disabling releases the tendon.
    holding: bool = False

    @classmethod
    def holding_at(cls, tension_n: float) -> TensionLoop:
        """A drive powered up with its brake holding ``tension_n`` (released when zero)."""
        return cls(setpoint_n=tension_n, reference_n=tension_n, tension_n=tension_n, holding=tension_n > 0.0)

    def enable(self, gain: float, offset_n: float) -> None:
        """Start from the present tension, never from a stale setpoint."""
        self.reference_n = self.tension_n
        self.setpoint_n = gain * self.tension_n + offset_n
        self.holding = False

    def reboot(self) -> None:
        self.setpoint_n = self.reference_n = 0.0

    @staticmethod
    def accepts(value_n: float, max_tension_n: float) -> bool:
        """Whether a setpoint lies inside the drive's limits."""
        return 0.0 <= value_n <= max_tension_n + SETPOINT_TOLERANCE_N

    def step(self, state: DriveState, dt_s: float, *, gain: float, offset_n: float, rate_limit_n_per_s: float,
             time_constant_s: float) -> None:
        """Advance ``dt_s``; disabled, the motor lets go and the true tension ramps to zero."""
        if state == DriveState.ENABLED:
            target = (self.setpoint_n - offset_n) / gain
        elif self.holding and state in (DriveState.BOOT, DriveState.DISABLED):
            target = self.reference_n
        else:
            self.holding = False
            target = 0.0
        rate = rate_limit_n_per_s * (ESTOP_RATE_FACTOR if state == DriveState.ESTOP else 1.0)
        self.reference_n = _rate_limited(self.reference_n, target, rate * dt_s)
        self.tension_n += (self.reference_n - self.tension_n) * (1.0 - math.exp(-dt_s / time_constant_s))
        self.tension_n = max(self.tension_n, 0.0)  # a tendon cannot push


@dataclass(slots=True)
class StageLoop:
    """The elongation stage's position loop."""

    setpoint_m: float = 0.0
    reference_m: float = 0.0
    position_m: float = 0.0

    @classmethod
    def at(cls, position_m: float) -> StageLoop:
        return cls(position_m, position_m, position_m)

    def hold(self) -> None:
        """Stop where it is (on enable, and on a reboot)."""
        self.setpoint_m = self.reference_m = self.position_m

    @staticmethod
    def accepts(value_m: float, min_length_m: float, max_length_m: float) -> bool:
        return min_length_m - SETPOINT_TOLERANCE_M <= value_m <= max_length_m + SETPOINT_TOLERANCE_M

    def out_of_travel(self, min_length_m: float, max_length_m: float) -> bool:
        return not min_length_m - TRAVEL_MARGIN_M <= self.position_m <= max_length_m + TRAVEL_MARGIN_M

    def step(self, enabled: bool, dt_s: float, *, rate_limit_m_per_s: float, time_constant_s: float) -> None:
        if not enabled:
            self.setpoint_m = self.reference_m  # safe state: stop where it is
        self.reference_m = _rate_limited(self.reference_m, self.setpoint_m, rate_limit_m_per_s * dt_s)
        self.position_m += (self.reference_m - self.position_m) * (1.0 - math.exp(-dt_s / time_constant_s))
