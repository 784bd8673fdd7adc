"""Frame dispatch: host frames decoded and routed to the drives, drive frames encoded for the host.

Every value a drive reports is saturated to its signal's range in the DBC
(as a drive's firmware saturates a reading to what its frame can carry),
so no range is written here.
"""

from __future__ import annotations

from typing import Protocol

import can

from firmware_interface.emulator.node import Node
from firmware_interface.protocol import ELONGATION_NODE, NODE_NAMES, TENDON_COUNT, Codec, FrameStatus

ALL_NODES = range(len(NODE_NAMES))
TENDON_NODES = range(TENDON_COUNT)


class Drives(Protocol):
    """What host frames do to the drives."""

    def heard(self, nodes: range | list[int], t_ns: int) -> None: ...
    def command(self, i: int, code: int) -> None: ...
    def tension_setpoint(self, i: int, value_n: float) -> None: ...
    def length_setpoint(self, value_m: float) -> None: ...


def _saturate(value: float, limits: tuple[float, float]) -> float:
    return min(max(value, limits[0]), limits[1])


class Dispatch:
    """Routes received frames to ``drives`` and builds the frames the drives send."""

    def __init__(self, codec: Codec, drives: Drives) -> None:
        self.codec = codec
        self.drives = drives
        self.unknown_frames = 0
        self.malformed_frames = 0
        self.setpoint_gaps = 0
        self._last_setpoint_counter: int | None = None
        self._tension_range = [codec.signal_range(f"TendonFeedback{i}", "Tension") for i in TENDON_NODES]
        self._payout_range = [codec.signal_range(f"TendonFeedback{i}", "Payout") for i in TENDON_NODES]
        self._position_range = codec.signal_range("ElongationFeedback", "Position")

    def handle(self, frame: can.Message, t_ns: int) -> None:
        """Act on one received frame; unknown and malformed ones are counted and ignored."""
        decoded = self.codec.decode(frame)
        if decoded.status is FrameStatus.UNKNOWN_ID:
            self.unknown_frames += 1
            return
        if decoded.status is FrameStatus.MALFORMED:
            self.malformed_frames += 1
            return
        s = decoded.signals
        name = decoded.name
        drives = self.drives
        if name == "HostHeartbeat":
            drives.heard(ALL_NODES, t_ns)
        elif name == "HostCommand":
            mask = int(s["NodeMask"])
            targets = [i for i in ALL_NODES if mask >> i & 1]
            drives.heard(targets, t_ns)
            for i in targets:
                drives.command(i, int(s["Command"]))
        elif name == "TensionSetpoint":
            counter = int(s["Counter"])
            if self._last_setpoint_counter is not None:
                self.setpoint_gaps += (counter - self._last_setpoint_counter - 1) % 256
            self._last_setpoint_counter = counter
            drives.heard(TENDON_NODES, t_ns)
            for i in TENDON_NODES:
                drives.tension_setpoint(i, float(s[f"Tension{i}"]))
        elif name == "ElongationSetpoint":
            drives.heard([ELONGATION_NODE], t_ns)
            drives.length_setpoint(float(s["Length"]))
        # Other frames (drive feedback from a second emulator, ...) are not for us.

    def tendon_feedback(self, i: int, node: Node, reading_n: float, payout_m: float) -> can.Message:
        """``TendonFeedback<i>``; advances the node's feedback counter."""
        frame = self.codec.encode(f"TendonFeedback{i}", {
            "Tension": _saturate(reading_n, self._tension_range[i]),
            "Payout": _saturate(payout_m, self._payout_range[i]),
            "State": int(node.state), "Counter": node.counter})
        node.counter = (node.counter + 1) % 16
        return frame

    def elongation_feedback(self, node: Node, position_m: float) -> can.Message:
        """``ElongationFeedback``; advances the node's feedback counter."""
        frame = self.codec.encode("ElongationFeedback", {
            "Position": _saturate(position_m, self._position_range), "State": int(node.state),
            "Counter": node.counter})
        node.counter = (node.counter + 1) % 16
        return frame

    def status(self, i: int, node: Node, now_ns: int) -> can.Message:
        """``DriverStatus<i>``, the drive's heartbeat."""
        uptime_ms = max(now_ns - node.boot_ns, 0) // 1_000_000
        return self.codec.encode(f"DriverStatus{i}", {
            "State": int(node.state), "FaultCode": int(node.fault), "BootCount": node.boot_count,
            "UptimeMs": uptime_ms % 2**32})
