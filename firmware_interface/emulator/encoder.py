"""A tendon drive's spool encoder: counts of the spool's angle, and the payout the firmware reports.

The spool pays out the rod-side tendon path (backbone length plus the
tendon's excursion) plus whatever slack is not yet wound in. The firmware
converts counts with its configured, nominal spool radius, not the true one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(slots=True)
class SpoolEncoder:
    """One spool and its encoder.

    Attributes
    ----------
    radius_m, nominal_radius_m
        True spool radius, and the one the firmware converts with [m].
    counts_per_rev
        Encoder resolution.
    slack_m
        Tendon slack at zero tension [m]; wound in linearly up to ``taut_tension_n``.
    zero_counts
        The count the encoder was last zeroed at.
    """

    radius_m: float
    nominal_radius_m: float
    counts_per_rev: int
    slack_m: float
    taut_tension_n: float
    zero_counts: int = 0

    def path_m(self, length_m: float, excursion_m: float, tension_n: float) -> float:
        """What the spool has paid out in all [m]: the taut path plus the remaining slack."""
        slack = self.slack_m * max(0.0, 1.0 - tension_n / self.taut_tension_n)
        return float(length_m + excursion_m + slack)

    def counts(self, path_m: float) -> int:
        turns = path_m / (2.0 * math.pi * self.radius_m)
        return math.floor(turns * self.counts_per_rev)

    def home(self, length_m: float) -> None:
        """Zero at the straight, slack pose at ``length_m`` (an absolute encoder's homing)."""
        path = length_m + self.slack_m
        self.zero_counts = math.floor(path / (2.0 * math.pi * self.radius_m) * self.counts_per_rev)

    def zero(self, path_m: float) -> None:
        """Zero here (``ZERO_ENCODER``, or an incremental encoder at power-up)."""
        self.zero_counts = self.counts(path_m)

    def true_payout_m(self, path_m: float) -> float:
        """Tendon really paid out since the encoder zero [m]."""
        return path_m - self.zero_counts * 2.0 * math.pi * self.radius_m / self.counts_per_rev

    def reported_payout_m(self, path_m: float) -> float:
        """The payout the firmware computes from its counts [m] (the frame saturates it to the DBC's range)."""
        counts = self.counts(path_m) - self.zero_counts
        return counts * 2.0 * math.pi * self.nominal_radius_m / self.counts_per_rev
