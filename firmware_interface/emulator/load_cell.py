"""A tendon drive's load cell: offset, gain and noise on the force it carries.

The force is the tendon's tension, or the weight of a reference mass hung
from the cell during calibration. A stuck cell keeps its last reading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_interface.rig import STANDARD_GRAVITY_M_PER_S2


@dataclass(slots=True)
class LoadCell:
    """One load cell and what hangs from it."""

    gain: float
    offset_n: float
    noise_n: float
    reading_n: float = 0.0
    stuck: bool = False
    reference_mass_kg: float | None = None

    def read(self, tension_n: float, rng: np.random.Generator) -> None:
        """Sample the cell (draws from ``rng`` only when it has noise and is not stuck)."""
        if self.stuck:
            return
        force = tension_n if self.reference_mass_kg is None else self.reference_mass_kg * STANDARD_GRAVITY_M_PER_S2
        noise = rng.normal(0.0, self.noise_n) if self.noise_n > 0 else 0.0
        self.reading_n = self.gain * force + self.offset_n + noise
