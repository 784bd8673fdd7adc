"""Worst-case bus load of the protocol's control cycle (pure arithmetic).

Classic CAN stuffs one bit after five equal bits between SOF and the CRC;
the worst case (Davis et al., "Controller Area Network (CAN) schedulability
analysis", 2007) adds floor((g + 8 n - 1) / 4) stuff bits to a frame of n
data bytes, g = 34 for 11-bit ids (54 for 29-bit ids). With the 3-bit
interframe space an 8-byte standard frame takes 135 bits.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_interface.protocol import (
    DEFAULT_CONTROL_RATE_HZ,
    DRIVE_CYCLE_MESSAGES,
    HOST_CYCLE_MESSAGES,
    STATUS_MESSAGES,
    STATUS_PERIOD_S,
    TIP_POSITION_MESSAGE,
    Codec,
)


def frame_bits_worst_case(data_bytes: int, *, extended_id: bool = False) -> int:
    """Bits a classic CAN data frame occupies on the wire, worst-case stuffing and IFS included."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"classic CAN carries 0-8 data bytes, got {data_bytes}")
    stuffable = (54 if extended_id else 34) + 8 * data_bytes
    unstuffed = (67 if extended_id else 47) + 8 * data_bytes  # SOF .. EOF + 3-bit IFS
    return unstuffed + (stuffable - 1) // 4


@dataclass(frozen=True, slots=True)
class BusBudget:
    """Bus load of one configuration.

    Attributes
    ----------
    control_rate_hz
        Control cycles per second.
    bitrate
        Nominal bit rate [bit/s].
    frames_per_cycle
        Frames sent every control cycle (host commands and drive feedback).
    bits_per_cycle_worst_case
        Their wire bits, worst-case stuffing.
    status_bits_per_s_worst_case
        The drives' DriverStatus heartbeats [bit/s].
    bus_load_worst_case
        Fraction of the bus's bit time used, worst case.
    bus_load_nominal
        The same without stuff bits (a lower bound).
    frames
        (name, data bytes, worst-case bits) of each per-cycle frame.
    tracker_rate_hz
        ``TipPosition`` frames per second of an optional tip tracker (0: none).
    tracker_bits_per_s_worst_case
        Their wire bits per second, worst-case stuffing [bit/s].
    """

    control_rate_hz: float
    bitrate: int
    frames_per_cycle: int
    bits_per_cycle_worst_case: int
    status_bits_per_s_worst_case: float
    bus_load_worst_case: float
    bus_load_nominal: float
    frames: tuple[tuple[str, int, int], ...]
    tracker_rate_hz: float = 0.0
    tracker_bits_per_s_worst_case: float = 0.0

    @property
    def max_control_rate_hz_at_half_load(self) -> float:
        """The control rate at which the worst-case load would reach 50 % (the tracker's share kept)."""
        background = self.status_bits_per_s_worst_case + self.tracker_bits_per_s_worst_case
        return (0.5 * self.bitrate - background) / self.bits_per_cycle_worst_case


def bus_budget(control_rate_hz: float = DEFAULT_CONTROL_RATE_HZ, bitrate: int = 1_000_000,
               codec: Codec | None = None, *, tracker_rate_hz: float = 0.0) -> BusBudget:
    """Worst-case load of the protocol at ``control_rate_hz`` on a ``bitrate`` bus.

    ``tracker_rate_hz`` adds an optional tip tracker's ``TipPosition`` frames
    (they are not tied to the control cycle).
    """
    if not control_rate_hz > 0 or not bitrate > 0:
        raise ValueError("control rate and bitrate must be positive")
    if not tracker_rate_hz >= 0:
        raise ValueError("the tracker rate must not be negative")
    codec = codec or Codec()
    frames = []
    nominal_bits = 0
    for name in (*HOST_CYCLE_MESSAGES, *DRIVE_CYCLE_MESSAGES):
        length = codec.message(name).length
        frames.append((name, length, frame_bits_worst_case(length)))
        nominal_bits += 47 + 8 * length
    cycle_bits = sum(f[2] for f in frames)
    status_bits = sum(frame_bits_worst_case(codec.message(n).length) for n in STATUS_MESSAGES) / STATUS_PERIOD_S
    status_nominal = sum(47 + 8 * codec.message(n).length for n in STATUS_MESSAGES) / STATUS_PERIOD_S
    tracker_length = codec.message(TIP_POSITION_MESSAGE).length
    tracker_bits = frame_bits_worst_case(tracker_length) * tracker_rate_hz
    tracker_nominal = (47 + 8 * tracker_length) * tracker_rate_hz
    return BusBudget(
        control_rate_hz=float(control_rate_hz),
        bitrate=int(bitrate),
        frames_per_cycle=len(frames),
        bits_per_cycle_worst_case=cycle_bits,
        status_bits_per_s_worst_case=status_bits,
        bus_load_worst_case=(cycle_bits * control_rate_hz + status_bits + tracker_bits) / bitrate,
        bus_load_nominal=(nominal_bits * control_rate_hz + status_nominal + tracker_nominal) / bitrate,
        frames=tuple(frames),
        tracker_rate_hz=float(tracker_rate_hz),
        tracker_bits_per_s_worst_case=tracker_bits,
    )
