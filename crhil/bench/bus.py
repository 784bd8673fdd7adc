"""``crhil bench bus``: worst-case CAN bus load of the control cycle.

Pure arithmetic on the DBC's frame lengths (no bus is opened): the frames
the host and the drives send every control cycle at ``--rate``, plus the
drives' status heartbeats, with worst-case bit stuffing, at ``--bitrate``;
``--tracker-rate`` adds an optional tip tracker's ``TipPosition`` frames.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from crhil.errors import ConfigError


@dataclass(frozen=True, slots=True)
class BusReport:
    budget: Any  # firmware_interface.BusBudget

    def as_json(self) -> dict[str, Any]:
        b = self.budget
        return {
            "control_rate_hz": b.control_rate_hz,
            "bitrate": b.bitrate,
            "frames_per_cycle": b.frames_per_cycle,
            "frames_per_s": b.frames_per_cycle * b.control_rate_hz,
            "bits_per_cycle_worst_case": b.bits_per_cycle_worst_case,
            "status_bits_per_s_worst_case": b.status_bits_per_s_worst_case,
            "bus_load_worst_case": b.bus_load_worst_case,
            "bus_load_nominal": b.bus_load_nominal,
            "max_control_rate_hz_at_half_load": b.max_control_rate_hz_at_half_load,
            "frames": [{"name": n, "data_bytes": d, "bits_worst_case": w} for n, d, w in b.frames],
            "tracker_rate_hz": b.tracker_rate_hz,
            "tracker_bits_per_s_worst_case": b.tracker_bits_per_s_worst_case,
        }

    def as_text(self) -> str:
        b = self.budget
        lines = [f"control cycle at {b.control_rate_hz:g} Hz on a {b.bitrate / 1e6:g} Mbit/s bus:"]
        lines += [f"  {name:<20} {data} bytes  {bits:3d} bits worst case" for name, data, bits in b.frames]
        lines += [
            f"  {b.frames_per_cycle} frames, {b.bits_per_cycle_worst_case} bits per cycle; "
            f"status heartbeats {b.status_bits_per_s_worst_case / 1e3:.2f} kbit/s"
            + (f"; tip tracker (TipPosition at {b.tracker_rate_hz:g} Hz) "
               f"{b.tracker_bits_per_s_worst_case / 1e3:.2f} kbit/s" if b.tracker_rate_hz else ""),
            f"worst-case bus load {100 * b.bus_load_worst_case:.1f} % "
            f"(no stuffing {100 * b.bus_load_nominal:.1f} %); "
            f"50 % would be reached at {b.max_control_rate_hz_at_half_load:.0f} Hz",
        ]
        return "\n".join(lines)


def run_from_args(args: argparse.Namespace) -> BusReport:
    from firmware_interface import DEFAULT_CONTROL_RATE_HZ, bus_budget

    rate = getattr(args, "rate", None) or DEFAULT_CONTROL_RATE_HZ
    bitrate = getattr(args, "bitrate", None) or 1_000_000
    tracker_rate = getattr(args, "tracker_rate", None) or 0.0
    if not rate > 0:
        raise ConfigError(f"--rate must be positive, got {rate}")
    if not bitrate > 0:
        raise ConfigError(f"--bitrate must be positive, got {bitrate}")
    if not tracker_rate >= 0:
        raise ConfigError(f"--tracker-rate must not be negative, got {tracker_rate}")
    return BusReport(bus_budget(rate, bitrate, tracker_rate_hz=tracker_rate))
