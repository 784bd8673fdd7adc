"""The CAN protocol: the DBC file, its enums, and one codec used by both ends.

``crhil_drives.dbc`` is the single source of truth for ids, layouts, units,
scaling and ranges; this module only names what the DBC defines (the enums
below are checked against its value tables by the unit tests) and turns
frames into signal dictionaries. Every unit conversion happens in the DBC
scaling; no other module multiplies raw counts.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any, cast

import can
import cantools
from cantools.database.can import Database, Message

from crhil.errors import LimitError

DBC_NAME = "crhil_drives.dbc"

# Node ids double as the bit index in HostCommand.NodeMask and as the low
# bits of DriverStatus ids (0x700 + node).
NODE_NAMES = ("tendon0", "tendon1", "tendon2", "tendon3", "elongation")
TENDON_COUNT = 4
ELONGATION_NODE = 4
ALL_NODES_MASK = (1 << len(NODE_NAMES)) - 1

# The default control rate: 8 frames per cycle at 500 Hz load a 1 Mbit/s bus
# to about 43 % worst case (``crhil bench bus``), leaving room for retries
# and a second tool on the bus.
DEFAULT_CONTROL_RATE_HZ = 500.0
# DriverStatus doubles as each drive's heartbeat.
STATUS_PERIOD_S = 0.1

# Frames sent once per control cycle, in the order the host sends / the
# drives answer. The DBC's GenMsgCycleTime states the same at 500 Hz.
HOST_CYCLE_MESSAGES = ("TensionSetpoint", "ElongationSetpoint", "HostHeartbeat")
DRIVE_CYCLE_MESSAGES = (
    "TendonFeedback0",
    "TendonFeedback1",
    "TendonFeedback2",
    "TendonFeedback3",
    "ElongationFeedback",
)
STATUS_MESSAGES = tuple(f"DriverStatus{i}" for i in range(len(NODE_NAMES)))


class Command(enum.IntEnum):
    """HostCommand.Command."""

    NOP = 0
    ENABLE = 1
    DISABLE = 2
    ESTOP = 3
    CLEAR_FAULT = 4
    ZERO_ENCODER = 5


class DriveState(enum.IntEnum):
    """The State signal of feedback and status frames."""

    BOOT = 0
    DISABLED = 1
    ENABLED = 2
    FAULT = 3
    ESTOP = 4


class FaultCode(enum.IntEnum):
    """DriverStatus.FaultCode. ``RESET`` is also what the host reports when a
    drive's BootCount changes under it."""

    NONE = 0
    WATCHDOG = 1
    ESTOP = 2
    SETPOINT_LIMIT = 3
    OVERLOAD = 4
    TRAVEL_LIMIT = 5
    BAD_FRAME = 6
    RESET = 7


class HostState(enum.IntEnum):
    """HostHeartbeat.HostState."""

    IDLE = 0
    RUNNING = 1
    STOPPING = 2


FAULT_REASONS = {
    FaultCode.WATCHDOG: "no host frame within the drive's watchdog timeout",
    FaultCode.ESTOP: "emergency stop",
    FaultCode.SETPOINT_LIMIT: "setpoint outside the drive's limits",
    FaultCode.OVERLOAD: "measured tension above the drive's overload limit",
    FaultCode.TRAVEL_LIMIT: "elongation stage outside its travel",
    FaultCode.BAD_FRAME: "malformed command frame",
    FaultCode.RESET: "drive rebooted and lost its state",
}


def fault_reason(code: int) -> str:
    """A short human reason for a fault code (unknown codes say so)."""
    try:
        return FAULT_REASONS.get(FaultCode(code), "")
    except ValueError:
        return f"unknown fault code {code}"


@lru_cache(maxsize=1)
def load_database() -> Database:
    """The protocol database, parsed once (strict: overlapping signals are errors)."""
    text = resources.files("firmware_interface").joinpath(DBC_NAME).read_text()
    return cast(Database, cantools.database.load_string(text, database_format="dbc", strict=True))


def dbc_path() -> str:
    """Filesystem path of the shipped DBC (for cantools' command line, SavvyCAN ...)."""
    return str(resources.files("firmware_interface").joinpath(DBC_NAME))


class FrameStatus(enum.Enum):
    """What decoding a received frame found."""

    OK = "ok"
    UNKNOWN_ID = "unknown_id"
    MALFORMED = "malformed"


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """A received frame in physical units.

    Attributes
    ----------
    status
        ``OK``, or why the frame was ignored.
    name
        Message name from the DBC ('' when the id is unknown).
    signals
        Signal name -> value in the DBC's units (empty unless ``OK``).
    """

    status: FrameStatus
    name: str
    signals: dict[str, float]


class Codec:
    """Encode and decode the protocol's frames with cantools.

    Encoding is always ``strict``: a value outside the DBC's range raises
    ``LimitError`` and no frame is produced. Decoding never raises: unknown
    ids and wrong lengths come back as a status to be counted.
    """

    def __init__(self, database: Database | None = None) -> None:
        self.database = database if database is not None else load_database()
        self._by_id: dict[int, Message] = {m.frame_id: m for m in self.database.messages}
        self._by_name: dict[str, Message] = {m.name: m for m in self.database.messages}

    def message(self, name: str) -> Message:
        return self._by_name[name]

    def encode(self, name: str, signals: dict[str, Any]) -> can.Message:
        """A ``can.Message`` for ``name`` with ``signals`` in physical units.

        Raises
        ------
        LimitError
            A signal is outside its DBC range, missing or not a number.
        """
        message = self._by_name[name]
        try:
            data = message.encode(signals, strict=True)
        except (cantools.database.EncodeError, KeyError, TypeError, ValueError, OverflowError) as exc:
            raise LimitError(f"{name}: cannot encode {signals}: {exc}") from None
        return can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=data)

    def decode(self, frame: can.Message) -> DecodedFrame:
        """Decode a received frame; unknown ids and wrong lengths are statuses, not errors."""
        message = self._by_id.get(frame.arbitration_id)
        if message is None or frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame:
            return DecodedFrame(FrameStatus.UNKNOWN_ID, "", {})
        if len(frame.data) != message.length:
            return DecodedFrame(FrameStatus.MALFORMED, message.name, {})
        try:
            values = message.decode(bytes(frame.data), decode_choices=False)
        except (cantools.database.DecodeError, ValueError):
            return DecodedFrame(FrameStatus.MALFORMED, message.name, {})
        return DecodedFrame(FrameStatus.OK, message.name, dict(values))  # type: ignore[arg-type]
