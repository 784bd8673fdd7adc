"""The CAN protocol: the DBC file, its enums, and one codec used by both ends.

``crhil_drives.dbc`` is the single source of truth for ids, layouts, units,
scaling and ranges; this module only names what the DBC defines (the enums
below are checked against its value tables by the unit tests) and turns
frames into signal dictionaries. Every unit conversion happens in the DBC
scaling; no other module multiplies raw counts.
"""

from __future__ import annotations

import enum
import math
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
# The optional tip tracker's bridge: not a drive (no node id, no commands,
# no watchdog), one frame per tracker reading.
TIP_POSITION_MESSAGE = "TipPosition"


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


class TrackerStatus(enum.IntEnum):
    """TipPosition.Status."""

    OK = 0
    NOT_VISIBLE = 1  # the sensor is outside the tracker's volume or view: the position is meaningless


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


@dataclass(frozen=True, slots=True)
class _Field:
    """One signal's place in a frame and its scaling, as the DBC defines them."""

    name: str
    start: int  # little-endian start bit
    mask: int  # (1 << length) - 1
    sign_bit: int  # 1 << (length - 1) for a signed signal, else 0
    scale: float
    offset: float
    identity: bool  # scale 1, offset 0: raw integers pass through (cantools' IdentityConversion)
    low: float  # minimum and maximum with cantools' tolerance (|scale| * 1e-6)
    high: float
    raw_low: int
    raw_high: int
    choices: frozenset[int]  # raw values of the value table, exempt from the range check (as in cantools)


class FrameLayout:
    """One message's signals, packed and unpacked with shifts and masks taken from the DBC.

    What cantools does per call - look up every signal, convert, check,
    pack with bitstruct - this does with a tuple of precomputed fields: the
    layout is derived from the cantools ``Message`` once, so the DBC stays
    the only source of ids, bit positions, scaling and ranges. It covers
    plain little-endian integer signals (every message of the protocol);
    ``FrameLayout.supports`` says whether a message is one.
    """

    __slots__ = ("name", "frame_id", "length", "signal_names", "_fields", "_names")

    def __init__(self, message: Message) -> None:
        if not self.supports(message):
            raise ValueError(f"{message.name}: only little-endian integer signals without multiplexing")
        fields = []
        for sig in message.signals:
            conv = sig.conversion
            scale, offset = conv.scale, conv.offset
            tol = abs(scale) * 1e-6
            bits = sig.length
            raw_low, raw_high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if sig.is_signed else (0, (1 << bits) - 1)
            fields.append(_Field(
                name=sig.name, start=sig.start, mask=(1 << bits) - 1,
                sign_bit=(1 << (bits - 1)) if sig.is_signed else 0, scale=scale, offset=offset,
                identity=scale == 1 and offset == 0,
                low=-math.inf if sig.minimum is None else sig.minimum - tol,
                high=math.inf if sig.maximum is None else sig.maximum + tol,
                raw_low=raw_low, raw_high=raw_high, choices=frozenset(conv.choices or ())))
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.length: int = message.length
        self._fields = tuple(fields)
        self.signal_names: tuple[str, ...] = tuple(f.name for f in fields)
        """The signals in the order ``pack`` takes and ``unpack`` returns them (the DBC's)."""
        self._names = frozenset(self.signal_names)

    @staticmethod
    def supports(message: Message) -> bool:
        """Whether every signal of ``message`` is a little-endian integer one, with no multiplexing."""
        return message.is_container is False and not message.is_multiplexed() and all(
            s.byte_order == "little_endian" and not s.is_float and not s.is_multiplexer
            and s.multiplexer_ids is None for s in message.signals)

    def pack(self, *values: float) -> bytes:
        """The payload for ``values`` in physical units, in ``signal_names`` order.

        Raises
        ------
        LimitError
            A value is outside its DBC range, not finite, not a number, or
            the count is wrong. Nothing is packed then.
        """
        fields = self._fields
        if len(values) != len(fields):
            raise LimitError(f"{self.name}: expected {len(fields)} signals {self.signal_names}, got {len(values)}")
        acc = 0
        for f, value in zip(fields, values, strict=True):
            try:
                raw = round(value) if f.identity else round((value - f.offset) / f.scale)
                inside = f.low <= value <= f.high
            except (TypeError, ValueError, OverflowError) as exc:  # round() refuses NaN, inf, non-numbers
                raise LimitError(f"{self.name}: signal {f.name} = {value!r} is not a number in range ({exc})") from None
            if not inside and raw not in f.choices:
                raise LimitError(f"{self.name}: signal {f.name} = {value} is outside "
                                 f"[{f.low + abs(f.scale) * 1e-6:g}, {f.high - abs(f.scale) * 1e-6:g}]")
            if not f.raw_low <= raw <= f.raw_high:
                raise LimitError(f"{self.name}: signal {f.name} = {value} does not fit its {f.mask.bit_length()} bits")
            acc |= (raw & f.mask) << f.start
        return acc.to_bytes(self.length, "little")

    def pack_signals(self, signals: dict[str, Any]) -> bytes:
        """``pack`` from a name -> value mapping that names exactly this message's signals."""
        if signals.keys() != self._names:
            missing = sorted(self._names - signals.keys())
            extra = sorted(signals.keys() - self._names)
            raise LimitError(f"{self.name}: signals must be exactly {list(self.signal_names)}"
                             + (f"; missing {missing}" if missing else "") + (f"; unknown {extra}" if extra else ""))
        return self.pack(*[signals[n] for n in self.signal_names])

    def unpack(self, data: bytes | bytearray) -> tuple[float, ...]:
        """Physical values in ``signal_names`` order (the caller checks the length)."""
        v = int.from_bytes(data, "little")
        out = []
        for f in self._fields:
            raw = (v >> f.start) & f.mask
            if raw & f.sign_bit:
                raw -= f.mask + 1
            out.append(raw if f.identity else raw * f.scale + f.offset)
        return tuple(out)


class Codec:
    """Encode and decode the protocol's frames, with layouts derived from the DBC.

    Encoding is always strict, as cantools' ``strict=True``: a value outside
    the DBC's range raises ``LimitError`` and no frame is produced. Decoding
    never raises: unknown ids and wrong lengths come back as a status to be
    counted. Messages of the protocol go through ``FrameLayout`` (checked
    against cantools, signal by signal, by the unit tests); any other kind
    of message a database holds goes through cantools itself.
    """

    def __init__(self, database: Database | None = None) -> None:
        self.database = database if database is not None else load_database()
        self._by_id: dict[int, Message] = {m.frame_id: m for m in self.database.messages}
        self._by_name: dict[str, Message] = {m.name: m for m in self.database.messages}
        self._layouts: dict[str, FrameLayout] = {
            m.name: FrameLayout(m) for m in self.database.messages if FrameLayout.supports(m)}
        self._layouts_by_id: dict[int, FrameLayout] = {lay.frame_id: lay for lay in self._layouts.values()}

    def message(self, name: str) -> Message:
        return self._by_name[name]

    def signal_range(self, message: str, signal: str) -> tuple[float, float]:
        """The DBC's ``[minimum, maximum]`` of ``signal`` in ``message``, in its physical unit."""
        sig = self._by_name[message].get_signal_by_name(signal)
        low = -math.inf if sig.minimum is None else float(sig.minimum)
        high = math.inf if sig.maximum is None else float(sig.maximum)
        return low, high

    def layout(self, name: str) -> FrameLayout:
        """The fast layout of message ``name`` (KeyError if it has none)."""
        return self._layouts[name]

    def layout_by_id(self, frame_id: int) -> FrameLayout | None:
        """The fast layout of the message with this id, or None."""
        return self._layouts_by_id.get(frame_id)

    def encode(self, name: str, signals: dict[str, Any]) -> can.Message:
        """A ``can.Message`` for ``name`` with ``signals`` in physical units.

        Raises
        ------
        LimitError
            A signal is outside its DBC range, missing or not a number.
        """
        layout = self._layouts.get(name)
        if layout is not None:
            data = layout.pack_signals(signals)
            return can.Message(arbitration_id=layout.frame_id, is_extended_id=False, data=data)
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
        layout = self._layouts.get(message.name)
        if layout is not None:
            return DecodedFrame(FrameStatus.OK, message.name,
                                dict(zip(layout.signal_names, layout.unpack(frame.data), strict=True)))
        try:
            values = message.decode(bytes(frame.data), decode_choices=False)
        except (cantools.database.DecodeError, ValueError):
            return DecodedFrame(FrameStatus.MALFORMED, message.name, {})
        return DecodedFrame(FrameStatus.OK, message.name, dict(values))  # type: ignore[arg-type]
