"""The host side of the drive protocol over any python-can bus.

``HostDriver`` commands the four tendon drives and the elongation stage,
drains their feedback without blocking, tracks each node's liveness and
faults, and refuses any setpoint outside the robot's limits before a single
frame leaves. It never sleeps except in the explicit ``wait_for_state``
(and the commands built on it), and then only on the injected clock, so a
control loop on a ``SimulatedClock`` stays deterministic.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import can
import numpy as np

from crhil.clock import Clock
from crhil.errors import (
    ConfigError,
    DriverError,
    DriverFaultError,
    DriverTimeoutError,
    ForeignFrameError,
    LimitError,
)
from crhil.model import RobotParameters
from firmware_interface.protocol import (
    ALL_NODES_MASK,
    ELONGATION_NODE,
    NODE_NAMES,
    TENDON_COUNT,
    TIP_POSITION_MESSAGE,
    Codec,
    Command,
    DriveState,
    FaultCode,
    FrameLayout,
    HostState,
    TrackerStatus,
    fault_reason,
)

log = logging.getLogger(__name__)

TX = "tx"
RX = "rx"
FrameHook = Callable[[int, str, can.Message], None]
"""``hook(time_ns, direction, frame)``: direction is ``"tx"`` or ``"rx"``."""
AnomalyHook = Callable[..., None]
"""``hook(time_ns, kind, message, **extra)``: what the driver saw that does not add up (the run log's ``event``)."""

# Silence longer than this is a dead node. It must outlast the tens-of-ms
# stalls a Python process sees (DESIGN.md) and several lost frames.
DEFAULT_NODE_TIMEOUT_S = 0.1
# A command frame may be lost; state-changing commands are repeated this
# often until the drives report the state.
COMMAND_RETRY_S = 0.05
DEFAULT_WAIT_TIMEOUT_S = 1.0
DEFAULT_POLL_PERIOD_S = 0.002
ESTOP_REPEATS = 3
# Frames drained by one poll() at most, so a flooded bus cannot starve the loop.
MAX_FRAMES_PER_POLL = 10_000
_HOST_MESSAGES = {"HostCommand", "TensionSetpoint", "ElongationSetpoint", "HostHeartbeat"}
# The id blocks the drives' messages live in (feedback 0x180 + node, status
# 0x700 + node): an id there that the DBC lacks comes from a node it does not have.
_NODE_ID_BLOCKS = ((0x180, 0x200), (0x700, 0x780))
# Counter gaps logged as events per node (and for the tip tracker), and foreign frames, at most
# (every one is counted).
MAX_ANOMALY_EVENTS = 20
TRACKER_NAME = "tracker"
"""The tip tracker's name in anomaly events (it is not a drive: not in ``NODE_NAMES``)."""


@dataclass(frozen=True, slots=True)
class NodeStatus:
    """What the host knows about one drive.

    Attributes
    ----------
    name
        ``tendon0`` .. ``tendon3`` or ``elongation``.
    state
        Last reported state (None until heard).
    fault_code
        Last reported fault code (``FaultCode.NONE`` while healthy).
    boot_count
        Last reported boot counter (None until a DriverStatus arrives).
    last_seen_ns
        Host clock time of the last frame from this node (None: never heard).
    frames_received
        Frames decoded from this node.
    frames_missed
        Feedback frames missing from the node's rolling counter.
    last_feedback_ns
        Host clock time of the last feedback frame (tension or position) from
        this node (None: none yet); a status frame alone does not count.
    """

    name: str
    state: DriveState | None
    fault_code: int
    boot_count: int | None
    last_seen_ns: int | None
    frames_received: int
    frames_missed: int
    last_feedback_ns: int | None = None


@dataclass(frozen=True, slots=True)
class Feedback:
    """A snapshot of every drive's latest feedback; values are NaN until heard.

    Attributes
    ----------
    time_ns
        Host clock time of the snapshot.
    tensions_n
        (4,) [N] measured tendon tensions (load cells, drive-side calibration only).
    tendon_payouts_m
        (4,) [m] tendon paid out by each spool since its encoder zero.
    tendon_excursions_m
        (4,) [m] encoder estimate of the model's tendon excursion: payout
        minus the backbone length change since the encoders were zeroed
        (includes any tendon slack taken up since then).
    elongation_m
        Stage position = backbone length [m].
    nodes
        (5,) per-node status, order of ``NODE_NAMES``.
    tip_position_m
        (3,) [m] the tip tracker's newest reading, in the robot's base frame
        (registration error included); NaN until a ``TipPosition`` frame is
        heard and while the newest one says ``NOT_VISIBLE``.
    tip_time_ns
        Host clock time at which the newest ``TipPosition`` frame was received
        (-1: none yet), whatever its status.
    tip_frames
        ``TipPosition`` frames received so far (0 on a rig without a
        tracker); a change means a fresh reading.
    """

    time_ns: int
    tensions_n: np.ndarray
    tendon_payouts_m: np.ndarray
    tendon_excursions_m: np.ndarray
    elongation_m: float
    nodes: tuple[NodeStatus, ...]
    tip_position_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    tip_time_ns: int = -1
    tip_frames: int = 0

    def node(self, name: str) -> NodeStatus:
        return self.nodes[NODE_NAMES.index(name)]

    @property
    def all_heard(self) -> bool:
        return all(n.last_seen_ns is not None for n in self.nodes)


@dataclass(frozen=True, slots=True)
class DriverCounters:
    """Frame counts of the host driver.

    ``frames_received`` counts every frame drained from the bus, including
    the unknown and malformed ones (which are otherwise ignored).
    """

    frames_sent: int
    frames_received: int
    unknown_frames: int
    malformed_frames: int
    foreign_frames: int


_DRIVE_STATES: dict[int, DriveState] = {int(s): s for s in DriveState}
"""Raw State signal -> ``DriveState`` (an unknown value is None)."""


class _Node:
    __slots__ = ("state", "fault", "reported_fault", "boot_count", "last_seen_ns", "last_feedback_ns", "frames",
                 "missed", "counter")

    def __init__(self) -> None:
        self.state: DriveState | None = None
        self.fault = int(FaultCode.NONE)
        self.reported_fault = int(FaultCode.NONE)
        self.boot_count: int | None = None
        self.last_seen_ns: int | None = None
        self.last_feedback_ns: int | None = None
        self.frames = 0
        self.missed = 0
        self.counter: int | None = None


class HostDriver:
    """Client of the rig's drives.

    Parameters
    ----------
    bus
        Any python-can bus; the caller owns it (``close`` leaves it open).
    robot
        Limits every setpoint is checked against.
    clock
        Timestamps, timeouts and the waits of ``wait_for_state``.
    node_timeout_s
        A node silent for longer than this fails ``check_liveness``.
    frame_hook
        Called with ``(time_ns, "tx" | "rx", frame)`` for every frame sent and received.
    anomaly_hook
        Called with ``(time_ns, kind, message, **extra)`` for each foreign
        frame (``foreign_frame``) and feedback counter gap (``counter_gap``,
        the tip tracker's too, as node ``tracker``).

    A tip tracker (``TipPosition`` frames) is optional: its readings go to
    ``Feedback.tip_*`` when heard, and ``check_liveness`` never asks for it.

    A received frame with an id only the host sends (``HostCommand``, the
    setpoints, the heartbeat), or with an id in the drives' blocks that the
    DBC lacks (a node it does not have), is a stranger: ``poll`` raises
    ``ForeignFrameError`` for it (after any drive fault of the same batch,
    which is raised first; the stranger follows on the next ``poll``).
    SocketCAN's own-message rule: no node accepts its own id from another sender.
    """

    def __init__(self, bus: can.BusABC, robot: RobotParameters, clock: Clock, *,
                 node_timeout_s: float = DEFAULT_NODE_TIMEOUT_S, frame_hook: FrameHook | None = None,
                 codec: Codec | None = None, anomaly_hook: AnomalyHook | None = None) -> None:
        if not (math.isfinite(node_timeout_s) and node_timeout_s > 0):
            raise ConfigError(f"node_timeout_s must be positive, got {node_timeout_s}")
        self.bus = bus
        self.robot = robot
        self.clock = clock
        self.codec = codec or Codec()
        # The cycle's frames packed and unpacked through the DBC-derived layouts.
        self._tension_layout = self.codec.layout("TensionSetpoint")
        self._length_layout = self.codec.layout("ElongationSetpoint")
        self._heartbeat_layout = self.codec.layout("HostHeartbeat")
        self._receivers = self._receive_table()
        self.node_timeout_ns = round(node_timeout_s * 1e9)
        self.frame_hook = frame_hook
        self.anomaly_hook = anomaly_hook
        self._strangers: list[str] = []
        self._stranger_events = 0
        self._gap_events = [0] * len(NODE_NAMES)
        self._nodes = [_Node() for _ in NODE_NAMES]
        self._tensions = np.full(TENDON_COUNT, np.nan)
        self._payouts = np.full(TENDON_COUNT, np.nan)
        self._elongation = math.nan
        self._zero_length_m: float | None = None
        self._tip = np.full(3, np.nan)
        self._tip_time_ns = -1
        self._tip_frames = 0
        self._tip_counter: int | None = None
        self._tip_missed = 0
        self._tip_gap_events = 0
        self._started_ns = clock.now_ns()
        self._setpoint_counter = 0
        self._heartbeat_counter = 0
        self._estop_sent = False
        self._enabled_sent = False
        self._counts = dict(frames_sent=0, frames_received=0, unknown_frames=0, malformed_frames=0,
                            foreign_frames=0)
        self.faults: list[DriverFaultError] = []
        """Every fault reported so far, in order (``poll`` raises each once)."""

    # -- lifecycle -----------------------------------------------------------

    def close(self) -> None:
        """Disable the drives if this driver enabled them (best effort); the bus stays open."""
        if self._enabled_sent:
            try:
                self._command(Command.DISABLE, ALL_NODES_MASK)
            except DriverError as exc:
                log.warning("could not disable the drives on close: %s", exc)
            self._enabled_sent = False

    def __enter__(self) -> HostDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- commands ------------------------------------------------------------

    def enable(self, nodes: Iterable[str] | None = None, *,
               timeout_s: float | None = DEFAULT_WAIT_TIMEOUT_S) -> None:
        """Enable drives (default all) and, unless ``timeout_s`` is None, wait until they report ENABLED.

        Raises
        ------
        DriverFaultError
            A target drive is latched in FAULT or ESTOP (``clear_faults`` first).
        DriverTimeoutError
            They did not all report ENABLED within ``timeout_s``.
        """
        mask = self._mask(nodes)
        for i in self._indices(mask):
            n = self._nodes[i]
            if n.state in (DriveState.FAULT, DriveState.ESTOP):
                raise DriverFaultError(NODE_NAMES[i], n.fault,
                                       f"cannot enable: {fault_reason(n.fault)}; clear the fault first")
        self._estop_sent = False
        self._enabled_sent = True
        self._command(Command.ENABLE, mask)
        if timeout_s is not None:
            self.wait_for_state(DriveState.ENABLED, mask, timeout_s=timeout_s, resend=Command.ENABLE)

    def disable(self, nodes: Iterable[str] | None = None, *, timeout_s: float | None = None) -> None:
        """Disable drives (tensions ramp to zero, the stage stops); optionally wait for DISABLED."""
        mask = self._mask(nodes)
        self._command(Command.DISABLE, mask)
        if mask == ALL_NODES_MASK:
            self._enabled_sent = False
        if timeout_s is not None:
            self.wait_for_state(DriveState.DISABLED, mask, timeout_s=timeout_s, resend=Command.DISABLE)

    def confirm_disabled(self, timeout_s: float) -> list[str]:
        """Send DISABLE, resend it until no drive reports ENABLED, and return what is left.

        A drive is confirmed once it reports DISABLED, FAULT or ESTOP (each
        holds zero tension and a stopped stage). Faults reported meanwhile
        are recorded in ``faults`` and do not interrupt the wait. Heartbeats
        IDLE while waiting, on the injected clock.

        Returns
        -------
        list[str]
            ``"NODE is STATE"`` for every drive not confirmed within
            ``timeout_s`` (empty: all disabled).
        """
        start = self.clock.now_ns()
        deadline = start + round(timeout_s * 1e9)
        period_ns = max(round(DEFAULT_POLL_PERIOD_S * 1e9), 1)
        retry_ns = round(COMMAND_RETRY_S * 1e9)
        safe = (DriveState.DISABLED, DriveState.FAULT, DriveState.ESTOP)
        self._command(Command.DISABLE, ALL_NODES_MASK)
        self._enabled_sent = False
        last_command = start
        while True:
            try:
                self.poll()
            except (DriverFaultError, ForeignFrameError):
                pass  # a faulted drive holds its safe state: that is what is asked here
            left = [i for i in range(len(NODE_NAMES)) if self._nodes[i].state not in safe]
            now = self.clock.now_ns()
            if not left or now >= deadline:
                return [f"{NODE_NAMES[i]} is {self._state_name(i)}" for i in left]
            if now - last_command >= retry_ns:
                self._command(Command.DISABLE, ALL_NODES_MASK)
                last_command = now
            self.heartbeat(HostState.IDLE)
            self.clock.sleep_until(min(now + period_ns, deadline))

    def estop(self) -> None:
        """Emergency stop of every drive, repeated in case a frame is lost. Never waits."""
        self._estop_sent = True
        self._enabled_sent = False
        for _ in range(ESTOP_REPEATS):
            self._command(Command.ESTOP, ALL_NODES_MASK)

    def clear_faults(self, nodes: Iterable[str] | None = None, *,
                     timeout_s: float | None = DEFAULT_WAIT_TIMEOUT_S) -> None:
        """Clear latched faults (the drives return to DISABLED) and optionally wait for it."""
        mask = self._mask(nodes)
        self._command(Command.CLEAR_FAULT, mask)
        if timeout_s is not None:
            self.wait_for_state(DriveState.DISABLED, mask, timeout_s=timeout_s, resend=Command.CLEAR_FAULT)
        for i in self._indices(mask):
            self._nodes[i].reported_fault = int(FaultCode.NONE)

    def zero_encoders(self) -> None:
        """Make every tendon payout read zero now; excursions are then relative to this length.

        Call it with the robot straight and the tendons just taut (the
        homing pose). Raises ``DriverError`` if no stage position has been heard.
        """
        if math.isnan(self._elongation):
            raise DriverError("cannot zero the encoders before the elongation stage has reported its position")
        self._command(Command.ZERO_ENCODER, (1 << TENDON_COUNT) - 1)
        self._zero_length_m = self._elongation
        self._payouts[:] = 0.0

    def send_setpoints(self, tensions_n: np.ndarray, elongation_m: float) -> None:
        """Send the four tendon tensions (4,) [N] and the backbone length [m].

        Raises
        ------
        LimitError
            A value is not finite or lies outside the robot's limits
            (tension in [0, max_tension_n], length in [min_length_m,
            max_length_m]) or the DBC's range. Nothing is sent then.
        """
        tensions = np.asarray(tensions_n, dtype=float)
        if tensions.shape != (TENDON_COUNT,):
            raise LimitError(f"tension setpoints must have shape (4,), got {tensions.shape}")
        robot = self.robot
        values = tensions.tolist()  # plain floats: checked and packed without numpy scalars
        for i, value in enumerate(values):
            if not (math.isfinite(value) and 0.0 <= value <= robot.max_tension_n):
                raise LimitError(f"tendon {i} tension setpoint {value:g} N is outside [0, {robot.max_tension_n:g}] N")
        length = float(elongation_m)
        if not (math.isfinite(length) and robot.min_length_m <= length <= robot.max_length_m):
            raise LimitError(
                f"elongation setpoint {length:g} m is outside [{robot.min_length_m:g}, {robot.max_length_m:g}] m")
        counter = self._setpoint_counter
        t0, t1, t2, t3 = values
        # Both frames are packed (and range-checked against the DBC) before either is sent.
        tension_data = self._tension_layout.pack(t0, t1, t2, t3, counter)
        length_data = self._length_layout.pack(length, counter)
        self._setpoint_counter = (counter + 1) % 256
        self._send(can.Message(arbitration_id=self._tension_layout.frame_id, is_extended_id=False,
                               data=tension_data))
        self._send(can.Message(arbitration_id=self._length_layout.frame_id, is_extended_id=False,
                               data=length_data))

    def heartbeat(self, state: HostState = HostState.RUNNING) -> None:
        """Tell the drives the host is alive (feeds their watchdogs)."""
        data = self._heartbeat_layout.pack(self._heartbeat_counter, int(state))
        self._heartbeat_counter = (self._heartbeat_counter + 1) % 256
        self._send(can.Message(arbitration_id=self._heartbeat_layout.frame_id, is_extended_id=False, data=data))

    # -- receiving -----------------------------------------------------------

    def poll(self) -> int:
        """Drain every received frame without blocking and update the per-node state.

        Returns the number of frames drained.

        Raises
        ------
        DriverFaultError
            A drive reported a new fault, or rebooted (code ``RESET``); raised
            once per occurrence, after all pending frames were processed.
        """
        pending: list[DriverFaultError] = []
        n = 0
        while n < MAX_FRAMES_PER_POLL:
            try:
                frame = self.bus.recv(timeout=0.0)
            except can.CanError as exc:
                raise DriverError(f"CAN receive failed: {exc}") from None
            if frame is None:
                break
            n += 1
            self._counts["frames_received"] += 1
            now = self.clock.now_ns()
            if self.frame_hook is not None:
                self.frame_hook(now, RX, frame)
            self._handle(frame, now, pending)
        if not pending and self._strangers:
            strangers, self._strangers = self._strangers, []
            more = f" (and {len(strangers) - 1} more)" if len(strangers) > 1 else ""
            raise ForeignFrameError(f"foreign frame on the bus: {strangers[0]}{more}")
        if pending:
            self.faults.extend(pending)
            first = pending[0]
            if len(pending) > 1:
                others = "; ".join(str(p) for p in pending[1:])
                raise DriverFaultError(first.node, first.code, f"{first.reason}; also {others}")
            raise first
        return n

    def _receive_table(self) -> dict[int, tuple[str, int, FrameLayout]]:
        """Frame id -> (kind, node index, layout) for every message the host may receive."""
        # The order ``FrameLayout.unpack`` returns (the DBC's); ``_handle`` unpacks in it.
        expected = {"tendon": ("Tension", "Payout", "State", "Counter"),
                    "elongation": ("Position", "State", "Counter"),
                    "status": ("State", "FaultCode", "BootCount", "UptimeMs"),
                    "tracker": ("X", "Y", "Z", "Status", "Counter")}
        table: dict[int, tuple[str, int, FrameLayout]] = {}
        for message in self.codec.database.messages:
            name = message.name
            layout = self.codec.layout(name)
            if name in _HOST_MESSAGES:
                table[layout.frame_id] = ("host", -1, layout)
            elif name.startswith("TendonFeedback"):
                table[layout.frame_id] = ("tendon", int(name[-1]), layout)
            elif name == "ElongationFeedback":
                table[layout.frame_id] = ("elongation", ELONGATION_NODE, layout)
            elif name.startswith("DriverStatus"):
                table[layout.frame_id] = ("status", int(name[-1]), layout)
            elif name == TIP_POSITION_MESSAGE:
                table[layout.frame_id] = ("tracker", -1, layout)
            else:
                table[layout.frame_id] = ("other", -1, layout)
            kind = table[layout.frame_id][0]
            if kind in expected and layout.signal_names != expected[kind]:
                raise DriverError(f"{name}: the DBC's signals {layout.signal_names} are not the {expected[kind]} "
                                  "the host driver reads")
        return table

    def _handle(self, frame: can.Message, now: int, pending: list[DriverFaultError]) -> None:
        entry = self._receivers.get(frame.arbitration_id)
        if entry is None or frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame:
            self._counts["unknown_frames"] += 1
            fid = frame.arbitration_id
            if entry is None and not frame.is_extended_id and any(lo <= fid < hi for lo, hi in _NODE_ID_BLOCKS):
                node_id = fid - (0x180 if fid < 0x200 else 0x700)
                self._stranger(now, f"id 0x{fid:03X} from node {node_id}, which the DBC does not have",
                               arbitration_id=fid, node_id=node_id, data=frame.data.hex())
            return
        kind, i, layout = entry
        if len(frame.data) != layout.length:
            self._counts["malformed_frames"] += 1
            if kind == "host":
                self._stranger(now, f"id 0x{frame.arbitration_id:03X} ({layout.name}, {len(frame.data)} bytes), "
                               "which only this host sends", arbitration_id=frame.arbitration_id,
                               data=frame.data.hex())
            return
        if kind == "host":
            self._counts["foreign_frames"] += 1  # another host, or someone forging its frames
            self._foreign_host_frame(frame, layout, now)
            return
        values = layout.unpack(frame.data)  # in the DBC's signal order
        if kind == "tendon":
            tension, payout, state, counter = values
            self._tensions[i] = tension
            self._payouts[i] = payout
            self._seen(i, now, int(state), int(counter))
        elif kind == "elongation":
            position, state, counter = values
            self._elongation = float(position)
            if self._zero_length_m is None:
                # Power-up convention: drives zero their encoders at boot, with the stage where it is now.
                self._zero_length_m = self._elongation
            self._seen(ELONGATION_NODE, now, int(state), int(counter))
        elif kind == "tracker":
            x, y, z, status, counter = values
            self._tip_frames += 1
            self._tip_time_ns = now
            if int(status) == TrackerStatus.OK:
                self._tip[:] = (x, y, z)
            else:  # NOT_VISIBLE (or a status this host does not know): no position
                self._tip[:] = math.nan
            self._tracker_counter(now, int(counter))
        elif kind == "status":
            state, fault, boot, _uptime_ms = values
            node = self._nodes[i]
            self._seen(i, now, int(state), None)
            boot = int(boot)
            if node.boot_count is not None and boot != node.boot_count:
                pending.append(DriverFaultError(
                    NODE_NAMES[i], int(FaultCode.RESET),
                    f"{fault_reason(FaultCode.RESET)} (boot count {node.boot_count} -> {boot})"))
            node.boot_count = boot
            fault = int(fault)
            node.fault = fault
            if fault == FaultCode.NONE:
                node.reported_fault = fault
            elif fault != node.reported_fault:
                node.reported_fault = fault
                if not (fault == FaultCode.ESTOP and self._estop_sent):
                    pending.append(DriverFaultError(NODE_NAMES[i], fault, fault_reason(fault)))

    def _stranger(self, now: int, what: str, **extra: object) -> None:
        self._strangers.append(what)
        self._stranger_events += 1
        if self.anomaly_hook is not None and self._stranger_events <= MAX_ANOMALY_EVENTS:
            self.anomaly_hook(now, "foreign_frame", f"foreign frame: {what}", **extra)

    def _foreign_host_frame(self, frame: can.Message, layout: FrameLayout, now: int) -> None:
        """A frame with one of this host's own ids: say whose counter it carries."""
        signals = dict(zip(layout.signal_names, layout.unpack(frame.data), strict=True))
        ours = {"TensionSetpoint": self._setpoint_counter, "ElongationSetpoint": self._setpoint_counter,
                "HostHeartbeat": self._heartbeat_counter}.get(layout.name)
        counter = signals.get("Counter")
        if counter is None or ours is None:
            note = ""
        else:
            last = (ours - 1) % 256
            note = (f", counter {int(counter)} (this host's last: {last}: "
                    f"{'the same, a replay of this host' if int(counter) == last else 'not this host'})")
        self._stranger(now, f"id 0x{frame.arbitration_id:03X} ({layout.name}), which only this host sends{note}",
                       arbitration_id=frame.arbitration_id, data=frame.data.hex(),
                       signals={k: float(v) for k, v in signals.items()})

    def _seen(self, i: int, now: int, state: int, counter: int | None) -> None:
        node = self._nodes[i]
        node.last_seen_ns = now
        node.frames += 1
        # A dict lookup, not ``DriveState(state)``: the enum's constructor costs microseconds per frame.
        node.state = _DRIVE_STATES.get(state)
        if counter is not None:  # a feedback frame (status frames carry no counter)
            node.last_feedback_ns = now
            if node.counter is not None:
                gap = (counter - node.counter - 1) % 16
                if gap:
                    node.missed += gap
                    if self.anomaly_hook is not None and self._gap_events[i] < MAX_ANOMALY_EVENTS:
                        self._gap_events[i] += 1
                        self.anomaly_hook(now, "counter_gap", f"{NODE_NAMES[i]} feedback counter {counter} after "
                                          f"{node.counter}: {gap} frame(s) missing", node=NODE_NAMES[i], gap=gap)
            node.counter = counter

    def _tracker_counter(self, now: int, counter: int) -> None:
        if self._tip_counter is not None:
            gap = (counter - self._tip_counter - 1) % 16
            if gap:
                self._tip_missed += gap
                if self.anomaly_hook is not None and self._tip_gap_events < MAX_ANOMALY_EVENTS:
                    self._tip_gap_events += 1
                    self.anomaly_hook(now, "counter_gap", f"{TRACKER_NAME} TipPosition counter {counter} after "
                                      f"{self._tip_counter}: {gap} frame(s) missing", node=TRACKER_NAME, gap=gap)
        self._tip_counter = counter

    @property
    def tip_frames_missed(self) -> int:
        """``TipPosition`` frames missing from the tracker's rolling counter so far."""
        return self._tip_missed

    def check_liveness(self, nodes: Iterable[str] | None = None) -> None:
        """Raise ``DriverTimeoutError`` naming every drive silent for longer than the timeout.

        The tip tracker is optional and never checked here: a consumer of its
        readings judges their age by ``Feedback.tip_time_ns``.
        """
        now = self.clock.now_ns()
        silent = []
        for i in self._indices(self._mask(nodes)):
            last = self._nodes[i].last_seen_ns
            quiet_ns = now - (self._started_ns if last is None else last)
            if quiet_ns > self.node_timeout_ns:
                what = "never heard" if last is None else "silent"
                silent.append(f"{NODE_NAMES[i]} {what} for {quiet_ns / 1e6:.0f} ms")
        if silent:
            raise DriverTimeoutError(
                f"driver {', '.join(silent)} (timeout {self.node_timeout_ns / 1e6:.0f} ms)")

    def readings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The latest readings alone, for the control cycle (``feedback`` without the node statuses).

        Returns
        -------
        tensions_n : (4,) [N]
        tendon_payouts_m : (4,) [m]
        tendon_excursions_m : (4,) [m]
            As in ``Feedback`` (NaN until heard); fresh arrays the caller may keep.
        elongation_m : float
        """
        tensions = self._tensions.copy()
        payouts = self._payouts.copy()
        if self._zero_length_m is None or math.isnan(self._elongation):
            excursions = np.full(TENDON_COUNT, np.nan)
        else:
            excursions = payouts - (self._elongation - self._zero_length_m)
        return tensions, payouts, excursions, self._elongation

    def tip_reading(self) -> tuple[np.ndarray, int, int]:
        """The tip tracker's newest reading alone, for the control cycle (``feedback`` has the same).

        Returns
        -------
        tip_position_m : (3,) [m]
            NaN until heard and while the newest frame says NOT_VISIBLE; a fresh array.
        tip_time_ns : int
            Host clock time that frame was received (-1: none yet).
        tip_frames : int
            ``TipPosition`` frames received so far.
        """
        return self._tip.copy(), self._tip_time_ns, self._tip_frames

    def feedback(self) -> Feedback:
        """The latest feedback of every node, as a frozen snapshot."""
        tensions, payouts, excursions, _ = self.readings()
        tip, tip_time_ns, tip_frames = self.tip_reading()
        for a in (tensions, payouts, excursions, tip):
            a.flags.writeable = False
        return Feedback(
            time_ns=self.clock.now_ns(),
            tensions_n=tensions,
            tendon_payouts_m=payouts,
            tendon_excursions_m=excursions,
            elongation_m=self._elongation,
            nodes=tuple(
                NodeStatus(NODE_NAMES[i], n.state, n.fault, n.boot_count, n.last_seen_ns, n.frames, n.missed,
                           n.last_feedback_ns)
                for i, n in enumerate(self._nodes)
            ),
            tip_position_m=tip,
            tip_time_ns=tip_time_ns,
            tip_frames=tip_frames,
        )

    @property
    def counters(self) -> DriverCounters:
        return DriverCounters(**self._counts)

    def wait_for_state(self, state: DriveState, mask: int = ALL_NODES_MASK, *,
                       timeout_s: float = DEFAULT_WAIT_TIMEOUT_S, period_s: float = DEFAULT_POLL_PERIOD_S,
                       resend: Command | None = None) -> None:
        """Heartbeat and poll on the clock until the masked nodes report ``state``.

        ``resend`` repeats that command every ``COMMAND_RETRY_S`` in case a
        frame was lost. Raises ``DriverTimeoutError`` after ``timeout_s``
        and ``DriverFaultError`` if a node faults meanwhile.
        """
        start = self.clock.now_ns()
        deadline = start + round(timeout_s * 1e9)
        period_ns = max(round(period_s * 1e9), 1)
        retry_ns = round(COMMAND_RETRY_S * 1e9)
        last_command = start
        targets = self._indices(mask)
        while True:
            self.poll()
            if all(self._nodes[i].state == state for i in targets):
                return
            now = self.clock.now_ns()
            if now >= deadline:
                lagging = [f"{NODE_NAMES[i]} is {self._state_name(i)}" for i in targets
                           if self._nodes[i].state != state]
                raise DriverTimeoutError(
                    f"drives did not reach {state.name} within {timeout_s:g} s: {', '.join(lagging)}")
            if resend is not None and now - last_command >= retry_ns:
                self._command(resend, mask)
                last_command = now
            self.heartbeat(HostState.IDLE)
            self.clock.sleep_until(min(now + period_ns, deadline))

    # -- helpers -------------------------------------------------------------

    def _state_name(self, i: int) -> str:
        state = self._nodes[i].state
        return "never heard" if state is None else state.name

    def _command(self, command: Command, mask: int) -> None:
        self._send(self.codec.encode("HostCommand", {"Command": int(command), "NodeMask": mask}))

    def _send(self, frame: can.Message) -> None:
        try:
            self.bus.send(frame)
        except can.CanError as exc:
            raise DriverError(f"CAN send failed: {exc}") from None
        self._counts["frames_sent"] += 1
        if self.frame_hook is not None:
            self.frame_hook(self.clock.now_ns(), TX, frame)

    @staticmethod
    def _mask(nodes: Iterable[str] | None) -> int:
        if nodes is None:
            return ALL_NODES_MASK
        mask = 0
        for name in nodes:
            if name not in NODE_NAMES:
                raise ConfigError(f"unknown node {name!r} (nodes: {', '.join(NODE_NAMES)})")
            mask |= 1 << NODE_NAMES.index(name)
        return mask

    @staticmethod
    def _indices(mask: int) -> list[int]:
        return [i for i in range(len(NODE_NAMES)) if mask >> i & 1]
