"""An emulator of the five motor drivers' firmware: a second node on the bus.

It speaks ``crhil_drives.dbc`` through the same ``Codec`` as the host, so
the host cannot tell it from the rig. Inside: per tendon drive a tension
loop (rate-limited reference, first-order lag), a load cell with offset,
gain and noise, and a spool encoder; an elongation stage with a
rate-limited position loop; per node a state machine, a watchdog and limit
checks; and the true robot's physics (``Plant``). Faults can be injected for
tests: frame drops, transport delay, a stuck load cell, a silent node, a
driver reset, and a hanging reference mass for load-cell calibration. The
rig's ``FaultSchedule`` (a RIG.toml's ``[faults]`` table) sets the loss and
delay from power-up and fires the timed faults on the emulator's clock.

Time comes from the injected clock. On a ``SimulatedClock`` ``start()``
registers the firmware tick with ``clock.every`` and nothing runs between
the host's ``sleep_until`` calls: one thread, deterministic. On any other
clock ``start()`` runs the tick in a background thread in real time.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import threading
from dataclasses import dataclass, field

import can
import numpy as np

from crhil.clock import Clock
from crhil.errors import ConfigError
from firmware_interface.plant import Plant, PlantEvent
from firmware_interface.protocol import (
    ELONGATION_NODE,
    NODE_NAMES,
    STATUS_PERIOD_S,
    TENDON_COUNT,
    Codec,
    Command,
    DriveState,
    FaultCode,
    FrameStatus,
)
from firmware_interface.rig import STANDARD_GRAVITY_M_PER_S2, RigParameters

log = logging.getLogger(__name__)

# A rebooting drive is mute for this long, like a real bootloader.
BOOT_TIME_S = 0.05
# Setpoints are compared with the drive's limits after the DBC's rounding.
SETPOINT_TOLERANCE_N = 0.006
SETPOINT_TOLERANCE_M = 1.5e-6
# Safe-state ramp on e-stop: the brake releases the tendon within ~a tick.
ESTOP_RATE_FACTOR = 20.0
# Beyond this lag the real-time thread stops catching up and resynchronises.
MAX_LAG_S = 0.05
_PAYOUT_LIMIT_M = 8.388
_TENSION_REPORT_LIMIT_N = 300.0


@dataclass(frozen=True, slots=True)
class EmulatorCounters:
    """Frame counts of the emulator (all nodes together).

    ``frames_received`` counts every frame read off the bus, before any
    injected drop; ``frames_sent`` every frame put on it. With a lossless bus
    they equal the host's transmitted and received counts.
    """

    frames_received: int
    frames_sent: int
    dropped_received: int
    dropped_sent: int
    unknown_frames: int
    malformed_frames: int
    setpoint_gaps: int


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """What the rig really does, for tests (never sent on the bus).

    Attributes
    ----------
    time_ns
        Emulator time of the snapshot.
    lam, tau
        (6,) [N m, N] and (3,) [N, N, m]: the plant's equilibrium.
    tip_position_m
        (3,) [m].
    tensions_n
        (4,) [N] true tendon tensions.
    tendon_excursions_m
        (4,) [m] model tendon excursions.
    length_m
        True stage position = backbone length [m].
    spool_payout_m
        (4,) [m] tendon really paid out since each drive's encoder zero.
    states
        (5,) drive states, node order.
    faults
        (5,) latched fault codes, node order.
    plant_converged
        False when the plant found no equilibrium at the last update.
    """

    time_ns: int
    lam: np.ndarray
    tau: np.ndarray
    tip_position_m: np.ndarray
    tensions_n: np.ndarray
    tendon_excursions_m: np.ndarray
    length_m: float
    spool_payout_m: np.ndarray
    states: tuple[DriveState, ...]
    faults: tuple[FaultCode, ...]
    plant_converged: bool


@dataclass(slots=True)
class _Node:
    """Firmware state common to every drive."""

    state: DriveState = DriveState.BOOT
    fault: FaultCode = FaultCode.NONE
    boot_count: int = 0
    boot_ns: int = 0
    booted_ns: int = 0
    last_host_ns: int = 0
    counter: int = 0
    silent: bool = False
    status_due: bool = True


@dataclass(slots=True)
class _Tendon:
    setpoint_n: float = 0.0
    reference_n: float = 0.0
    tension_n: float = 0.0
    zero_counts: int = 0
    stuck: bool = False
    reading_n: float = 0.0
    reference_mass_kg: float | None = None
    # Power-up brake: a drive that has never been enabled holds the tension
    # the robot was left with; once enabled, disabling releases the tendon.
    holding: bool = False


@dataclass(slots=True)
class _Stage:
    setpoint_m: float = 0.0
    reference_m: float = 0.0
    position_m: float = 0.0


@dataclass(slots=True)
class _Link:
    """Injected transport faults, applied to both directions."""

    drop_rate: float = 0.0
    delay_ns: int = 0
    rx_queue: list[tuple[int, int, can.Message]] = field(default_factory=list)
    tx_queue: list[tuple[int, int, can.Message]] = field(default_factory=list)


class Emulator:
    """The rig's five drives and the true robot, on ``bus``.

    Parameters
    ----------
    bus
        The emulator's own python-can bus (for ``virtual``, a second bus on
        the host's channel). The caller owns it.
    clock
        ``SimulatedClock`` for deterministic tests, a wall clock otherwise.
    rig
        True rig parameters.
    lambda_guess
        (6,) branch hint for the initial equilibrium (e.g. a problem's start).
    """

    def __init__(self, bus: can.BusABC, clock: Clock, rig: RigParameters | None = None, *,
                 lambda_guess: np.ndarray | None = None) -> None:
        self.bus = bus
        self.clock = clock
        self.rig = rig if rig is not None else RigParameters()
        self.codec = Codec()
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(self.rig.seed)
        self._link = _Link()
        self._seq = itertools.count()
        self._tick_ns = self.rig.tick_ns
        self._feedback_ns = round(1e9 / self.rig.feedback_rate_hz)
        self._plant_ns = round(1e9 / self.rig.plant_rate_hz)
        self._status_ns = round(STATUS_PERIOD_S * 1e9)
        self._watchdog_ns = round(self.rig.watchdog_timeout_s * 1e9)
        self._counts = dict(frames_received=0, frames_sent=0, dropped_received=0, dropped_sent=0,
                            unknown_frames=0, malformed_frames=0, setpoint_gaps=0)
        self._last_setpoint_counter: int | None = None
        now = clock.now_ns()
        self._now_ns = now
        self._next_feedback_ns = now
        self._next_status_ns = now
        self._next_plant_ns = now
        self._nodes = [_Node(boot_ns=now, booted_ns=now + round(BOOT_TIME_S * 1e9)) for _ in NODE_NAMES]
        self._tendons = [_Tendon() for _ in range(TENDON_COUNT)]
        self._stage = _Stage(self.rig.initial_length_m, self.rig.initial_length_m, self.rig.initial_length_m)
        initial = np.asarray(self.rig.initial_tensions_n, dtype=float)
        for i, tendon in enumerate(self._tendons):
            tendon.setpoint_n = tendon.reference_n = tendon.tension_n = float(initial[i])
            tendon.holding = bool(initial[i] > 0.0)
        self.plant = Plant(self.rig.robot, self.rig.world, tensions_n=initial.copy(),
                           length_m=self.rig.initial_length_m, lambda_guess=lambda_guess,
                           n_steps=self.rig.n_steps)
        for i in range(TENDON_COUNT):
            # Absolute encoders read zero at the straight, slack pose at the
            # initial length (their homing), so host excursions are absolute
            # even when the rod starts bent; incremental ones zero at boot.
            self._tendons[i].zero_counts = self._homed_zero_counts(i)
        self._handle: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        faults = self.rig.faults
        self._link.drop_rate = faults.frame_loss
        self._link.delay_ns = round(faults.delay_s * 1e9)
        self._scheduled = [(now + round(at_s * 1e9), kind, node) for at_s, kind, node in faults.scheduled]
        self.injected: list[tuple[int, str, str]] = []
        """``(t_ns, kind, node)`` of every scheduled fault fired so far."""

    # -- lifecycle ---------------------------------------------------------

    def start(self) -> Emulator:
        """Start ticking: on the simulated clock's schedule, or in a real-time thread."""
        if self._handle is not None or self._thread is not None:
            return self
        every = getattr(self.clock, "every", None)
        if every is not None:
            self._handle = every(self._tick_ns, self.tick)
        else:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="crhil-emulator", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop ticking (the bus stays open: the caller owns it)."""
        if self._handle is not None:
            self.clock.cancel(self._handle)  # type: ignore[attr-defined]
            self._handle = None
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        next_ns = self.clock.now_ns()
        while not self._stop.is_set():
            # Resynchronise before the tick, not after it: a tick at a time
            # long past would read every frame that arrived meanwhile and
            # stamp it then, and the next tick, at the present, would find
            # the host silent since (a watchdog fault the host never caused,
            # after any stall of the emulator itself: a slow plant step, a
            # descheduled process).
            now = self.clock.now_ns()
            if now - next_ns > MAX_LAG_S * 1e9:
                log.warning("emulator fell %.1f ms behind real time; resynchronising", (now - next_ns) / 1e6)
                next_ns = now
            self.tick(next_ns)
            next_ns += self._tick_ns
            self.clock.sleep_until(next_ns)

    # -- injection and ground truth (thread-safe) ---------------------------

    def set_drop_rate(self, probability: float) -> None:
        """Drop each frame, in either direction, with this probability."""
        if not 0.0 <= probability <= 1.0:
            raise ConfigError(f"drop rate must be in [0, 1], got {probability}")
        with self._lock:
            self._link.drop_rate = probability

    def set_delay(self, delay_s: float) -> None:
        """Transport delay added to every frame in both directions."""
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ConfigError(f"delay must be a non-negative number of seconds, got {delay_s}")
        with self._lock:
            self._link.delay_ns = round(delay_s * 1e9)

    def stick_sensor(self, tendon: int, stuck: bool = True) -> None:
        """Freeze (or release) the load-cell reading of ``tendon``."""
        with self._lock:
            self._tendons[self._tendon_index(tendon)].stuck = stuck

    def silence(self, node: int | str, silent: bool = True) -> None:
        """Make a node stop (or resume) transmitting; it keeps running."""
        with self._lock:
            self._nodes[self._node_index(node)].silent = silent

    def reset(self, node: int | str) -> None:
        """Reboot a drive: it goes mute, forgets its state and encoder zero, and comes back DISABLED."""
        with self._lock:
            i = self._node_index(node)
            n = self._nodes[i]
            n.state, n.fault = DriveState.BOOT, FaultCode.NONE
            n.boot_count = (n.boot_count + 1) % 256
            n.boot_ns = self._now_ns
            n.booted_ns = self._now_ns + round(BOOT_TIME_S * 1e9)
            if i < TENDON_COUNT:
                t = self._tendons[i]
                t.setpoint_n = t.reference_n = 0.0
            else:
                self._stage.setpoint_m = self._stage.reference_m = self._stage.position_m

    def hang_reference_mass(self, tendon: int, mass_kg: float | None) -> None:
        """Hang a known mass on ``tendon``'s load cell (None removes it).

        Models the calibration step where an operator detaches the tendon
        and hangs a reference mass from the load cell: while it hangs the
        load cell measures ``mass_kg * g`` (through its offset, gain and
        noise) instead of the tendon's tension.
        """
        if mass_kg is not None and not (math.isfinite(mass_kg) and mass_kg >= 0):
            raise ConfigError(f"reference mass must be a non-negative number of kg, got {mass_kg}")
        with self._lock:
            self._tendons[self._tendon_index(tendon)].reference_mass_kg = mass_kg

    def place(self, lambda_guess: np.ndarray) -> None:
        """Put the robot on the equilibrium nearest ``lambda_guess`` (6,) at its present tensions and length.

        What an operator does by pushing the rod onto another branch before
        a run (the drives' brakes keep the tensions). Events are kept.
        """
        guess = np.asarray(lambda_guess, dtype=float)
        if guess.shape != (6,) or not np.all(np.isfinite(guess)):
            raise ConfigError(f"place: lambda_guess must be 6 finite numbers, got {lambda_guess!r}")
        with self._lock:
            events = self.plant.events
            self.plant = Plant(self.rig.robot, self.rig.world, tensions_n=np.array([t.tension_n for t in self._tendons]),
                               length_m=self._stage.position_m, lambda_guess=guess, n_steps=self.rig.n_steps)
            self.plant.events = events

    @property
    def counters(self) -> EmulatorCounters:
        with self._lock:
            return EmulatorCounters(**self._counts)

    @property
    def plant_events(self) -> tuple[PlantEvent, ...]:
        with self._lock:
            return tuple(self.plant.events)

    def truth(self) -> GroundTruth:
        """The true state of the rig now."""
        with self._lock:
            s = self.plant.state
            return GroundTruth(
                time_ns=self._now_ns,
                lam=s.lam.copy(),
                tau=s.tau.copy(),
                tip_position_m=s.tip_position_m.copy(),
                tensions_n=np.array([t.tension_n for t in self._tendons]),
                tendon_excursions_m=s.tendon_excursions_m.copy(),
                length_m=self._stage.position_m,
                spool_payout_m=np.array([self._true_payout(i) for i in range(TENDON_COUNT)]),
                states=tuple(n.state for n in self._nodes),
                faults=tuple(n.fault for n in self._nodes),
                plant_converged=s.converged,
            )

    @staticmethod
    def _node_index(node: int | str) -> int:
        if isinstance(node, str):
            if node not in NODE_NAMES:
                raise ConfigError(f"unknown node {node!r} (nodes: {', '.join(NODE_NAMES)})")
            return NODE_NAMES.index(node)
        if not 0 <= node < len(NODE_NAMES):
            raise ConfigError(f"node index must be in [0, {len(NODE_NAMES) - 1}], got {node}")
        return node

    @staticmethod
    def _tendon_index(tendon: int) -> int:
        if not 0 <= tendon < TENDON_COUNT:
            raise ConfigError(f"tendon index must be in [0, {TENDON_COUNT - 1}], got {tendon}")
        return tendon

    # -- the firmware tick --------------------------------------------------

    def tick(self, t_ns: int) -> None:
        """One firmware step at time ``t_ns``: receive, control, physics, transmit."""
        with self._lock:
            dt_s = max(t_ns - self._now_ns, 0) * 1e-9
            self._now_ns = t_ns
            while self._scheduled and self._scheduled[0][0] <= t_ns:
                self._fire(*self._scheduled.pop(0)[1:], t_ns)
            self._receive(t_ns)
            for i, node in enumerate(self._nodes):
                self._supervise(i, node, t_ns)
            for i in range(TENDON_COUNT):
                self._tension_loop(i, dt_s)
            self._stage_loop(dt_s)
            if t_ns >= self._next_plant_ns:
                self._next_plant_ns = max(self._next_plant_ns + self._plant_ns, t_ns + 1)
                self.plant.update(np.array([t.tension_n for t in self._tendons]), self._stage.position_m)
            for i in range(TENDON_COUNT):
                self._read_load_cell(i)
            if t_ns >= self._next_feedback_ns:
                self._next_feedback_ns = max(self._next_feedback_ns + self._feedback_ns, t_ns + 1)
                self._send_feedback()
            periodic = t_ns >= self._next_status_ns
            if periodic:
                self._next_status_ns = max(self._next_status_ns + self._status_ns, t_ns + 1)
            for i, node in enumerate(self._nodes):
                if (periodic or node.status_due) and node.state != DriveState.BOOT:
                    self._send_status(i)
                    node.status_due = False
            self._flush(t_ns)

    def _fire(self, kind: str, node: str, t_ns: int) -> None:
        log.info("injecting %s on %s", kind, node)
        self.injected.append((t_ns, kind, node))
        if kind == "reset":
            self.reset(node)
        elif kind == "silence":
            self.silence(node)
        else:
            self.stick_sensor(NODE_NAMES.index(node))

    def _receive(self, t_ns: int) -> None:
        link = self._link
        while True:
            try:
                frame = self.bus.recv(timeout=0.0)
            except can.CanError as exc:
                log.warning("emulator receive failed: %s", exc)
                break
            if frame is None:
                break
            self._counts["frames_received"] += 1
            if link.drop_rate and self._rng.random() < link.drop_rate:
                self._counts["dropped_received"] += 1
                continue
            heapq.heappush(link.rx_queue, (t_ns + link.delay_ns, next(self._seq), frame))
        while link.rx_queue and link.rx_queue[0][0] <= t_ns:
            self._handle_frame(heapq.heappop(link.rx_queue)[2], t_ns)

    def _handle_frame(self, frame: can.Message, t_ns: int) -> None:
        decoded = self.codec.decode(frame)
        if decoded.status is FrameStatus.UNKNOWN_ID:
            self._counts["unknown_frames"] += 1
            return
        if decoded.status is FrameStatus.MALFORMED:
            self._counts["malformed_frames"] += 1
            return
        s = decoded.signals
        name = decoded.name
        if name == "HostHeartbeat":
            self._heard(range(len(NODE_NAMES)), t_ns)
        elif name == "HostCommand":
            mask = int(s["NodeMask"])
            targets = [i for i in range(len(NODE_NAMES)) if mask >> i & 1]
            self._heard(targets, t_ns)
            for i in targets:
                self._command(i, int(s["Command"]))
        elif name == "TensionSetpoint":
            counter = int(s["Counter"])
            if self._last_setpoint_counter is not None:
                self._counts["setpoint_gaps"] += (counter - self._last_setpoint_counter - 1) % 256
            self._last_setpoint_counter = counter
            self._heard(range(TENDON_COUNT), t_ns)
            for i in range(TENDON_COUNT):
                self._tension_setpoint(i, float(s[f"Tension{i}"]))
        elif name == "ElongationSetpoint":
            self._heard([ELONGATION_NODE], t_ns)
            self._length_setpoint(float(s["Length"]))
        # Other frames (drive feedback from a second emulator, ...) are not for us.

    def _heard(self, nodes: range | list[int], t_ns: int) -> None:
        for i in nodes:
            self._nodes[i].last_host_ns = t_ns

    def _set_state(self, i: int, state: DriveState, fault: FaultCode | None = None) -> None:
        node = self._nodes[i]
        if fault is not None and fault != node.fault:
            node.fault = fault
            node.status_due = True
            if fault != FaultCode.NONE:
                log.info("drive %s fault %s", NODE_NAMES[i], fault.name)
        if state != node.state:
            node.state = state
            node.status_due = True

    def _command(self, i: int, code: int) -> None:
        node = self._nodes[i]
        if node.state == DriveState.BOOT:
            return
        if code == Command.ESTOP:
            self._set_state(i, DriveState.ESTOP, FaultCode.ESTOP)
        elif code == Command.ENABLE:
            if node.state == DriveState.DISABLED:
                # Start from the present tension/position, never from a stale setpoint.
                if i < TENDON_COUNT:
                    t = self._tendons[i]
                    # The setpoint is in load-cell units (see _tension_loop).
                    t.reference_n = t.tension_n
                    t.setpoint_n = self.rig.load_cell_gain[i] * t.tension_n + self.rig.load_cell_offset_n[i]
                    t.holding = False
                else:
                    self._stage.setpoint_m = self._stage.reference_m = self._stage.position_m
                node.last_host_ns = self._now_ns
                self._set_state(i, DriveState.ENABLED)
        elif code == Command.DISABLE:
            if node.state == DriveState.ENABLED:
                self._set_state(i, DriveState.DISABLED)
        elif code == Command.CLEAR_FAULT:
            if node.state in (DriveState.FAULT, DriveState.ESTOP):
                self._set_state(i, DriveState.DISABLED, FaultCode.NONE)
        elif code == Command.ZERO_ENCODER:
            if i < TENDON_COUNT:
                self._tendons[i].zero_counts = self._spool_counts(i)
        elif code != Command.NOP:
            self._set_state(i, DriveState.FAULT, FaultCode.BAD_FRAME)

    def _tension_setpoint(self, i: int, value_n: float) -> None:
        if self._nodes[i].state != DriveState.ENABLED:
            return
        if not 0.0 <= value_n <= self.rig.robot.max_tension_n + SETPOINT_TOLERANCE_N:
            self._set_state(i, DriveState.FAULT, FaultCode.SETPOINT_LIMIT)
            return
        self._tendons[i].setpoint_n = value_n

    def _length_setpoint(self, value_m: float) -> None:
        if self._nodes[ELONGATION_NODE].state != DriveState.ENABLED:
            return
        robot = self.rig.robot
        if not robot.min_length_m - SETPOINT_TOLERANCE_M <= value_m <= robot.max_length_m + SETPOINT_TOLERANCE_M:
            self._set_state(ELONGATION_NODE, DriveState.FAULT, FaultCode.SETPOINT_LIMIT)
            return
        self._stage.setpoint_m = value_m

    def _supervise(self, i: int, node: _Node, t_ns: int) -> None:
        if node.state == DriveState.BOOT:
            if t_ns >= node.booted_ns:
                if i < TENDON_COUNT and not self.rig.absolute_encoders:
                    # An incremental encoder powers up at zero wherever the spool is.
                    self._tendons[i].zero_counts = self._spool_counts(i)
                node.last_host_ns = t_ns
                self._set_state(i, DriveState.DISABLED)
            return
        if node.state == DriveState.ENABLED and t_ns - node.last_host_ns > self._watchdog_ns:
            self._set_state(i, DriveState.FAULT, FaultCode.WATCHDOG)
        if i < TENDON_COUNT and self._tendons[i].tension_n > self.rig.overload_tension_n:
            self._set_state(i, DriveState.FAULT, FaultCode.OVERLOAD)
        if i == ELONGATION_NODE:
            robot = self.rig.robot
            p = self._stage.position_m
            if not robot.min_length_m - 1e-4 <= p <= robot.max_length_m + 1e-4:
                self._set_state(i, DriveState.FAULT, FaultCode.TRAVEL_LIMIT)

    def _tension_loop(self, i: int, dt_s: float) -> None:
        # The drive closes its loop on its own load cell (filtered: noise-free
        # here), so it drives the reading, gain * true + offset, to the
        # setpoint: the true tension settles at (setpoint - offset) / gain.
        # Only calibrated setpoints give the tension the host wants. Disabled,
        # the motor lets go: the true tension ramps to zero.
        t = self._tendons[i]
        state = self._nodes[i].state
        if state == DriveState.ENABLED:
            target = (t.setpoint_n - self.rig.load_cell_offset_n[i]) / self.rig.load_cell_gain[i]
        elif t.holding and state in (DriveState.BOOT, DriveState.DISABLED):
            target = t.reference_n
        else:
            t.holding = False
            target = 0.0
        rate = self.rig.tension_rate_limit_n_per_s * (ESTOP_RATE_FACTOR if state == DriveState.ESTOP else 1.0)
        step = rate * dt_s
        t.reference_n += min(max(target - t.reference_n, -step), step)
        t.tension_n += (t.reference_n - t.tension_n) * (1.0 - math.exp(-dt_s / self.rig.tension_time_constant_s))
        t.tension_n = max(t.tension_n, 0.0)  # a tendon cannot push

    def _stage_loop(self, dt_s: float) -> None:
        s = self._stage
        if self._nodes[ELONGATION_NODE].state != DriveState.ENABLED:
            s.setpoint_m = s.reference_m  # safe state: stop where it is
        step = self.rig.stage_rate_limit_m_per_s * dt_s
        s.reference_m += min(max(s.setpoint_m - s.reference_m, -step), step)
        s.position_m += (s.reference_m - s.position_m) * (1.0 - math.exp(-dt_s / self.rig.stage_time_constant_s))

    def _read_load_cell(self, i: int) -> None:
        t = self._tendons[i]
        if t.stuck:
            return
        force = t.tension_n if t.reference_mass_kg is None else t.reference_mass_kg * STANDARD_GRAVITY_M_PER_S2
        noise = self._rng.normal(0.0, self.rig.load_cell_noise_n) if self.rig.load_cell_noise_n > 0 else 0.0
        t.reading_n = self.rig.load_cell_gain[i] * force + self.rig.load_cell_offset_n[i] + noise

    # -- the spool encoder --------------------------------------------------

    def _true_payout(self, i: int) -> float:
        """Tendon the spool has paid out since its encoder zero [m] (taut path plus slack)."""
        return self._spool_angle_length(i) - self._counts_length(self._tendons[i].zero_counts, i)

    def _spool_angle_length(self, i: int) -> float:
        # The rod-side tendon path is l + excursion; a slack tendon needs the
        # slack wound in before it carries load, so the spool pays out the
        # path plus the remaining slack.
        s = self.plant.state
        tension = self._tendons[i].tension_n
        slack = self.rig.tendon_slack_m[i] * max(0.0, 1.0 - tension / self.rig.slack_taut_tension_n)
        return float(self._stage.position_m + s.tendon_excursions_m[i] + slack)

    def _homed_zero_counts(self, i: int) -> int:
        path = self._stage.position_m + self.rig.tendon_slack_m[i]
        return math.floor(path / (2.0 * math.pi * self.rig.spool_radius_m[i]) * self.rig.encoder_counts_per_rev)

    def _counts_length(self, counts: int, i: int) -> float:
        return counts * 2.0 * math.pi * self.rig.spool_radius_m[i] / self.rig.encoder_counts_per_rev

    def _spool_counts(self, i: int) -> int:
        turns = self._spool_angle_length(i) / (2.0 * math.pi * self.rig.spool_radius_m[i])
        return math.floor(turns * self.rig.encoder_counts_per_rev)

    def _reported_payout(self, i: int) -> float:
        counts = self._spool_counts(i) - self._tendons[i].zero_counts
        # The firmware only knows its configured (nominal) spool radius.
        payout = counts * 2.0 * math.pi * self.rig.nominal_spool_radius_m / self.rig.encoder_counts_per_rev
        return min(max(payout, -_PAYOUT_LIMIT_M), _PAYOUT_LIMIT_M)

    # -- transmit -----------------------------------------------------------

    def _send_feedback(self) -> None:
        for i in range(TENDON_COUNT):
            node = self._nodes[i]
            if node.state == DriveState.BOOT or node.silent:
                continue
            reading = min(max(self._tendons[i].reading_n, -_TENSION_REPORT_LIMIT_N), _TENSION_REPORT_LIMIT_N)
            self._queue(self.codec.encode(f"TendonFeedback{i}", {
                "Tension": reading, "Payout": self._reported_payout(i),
                "State": int(node.state), "Counter": node.counter}))
            node.counter = (node.counter + 1) % 16
        node = self._nodes[ELONGATION_NODE]
        if node.state != DriveState.BOOT and not node.silent:
            position = min(max(self._stage.position_m, 0.0), 0.2)
            self._queue(self.codec.encode("ElongationFeedback", {
                "Position": position, "State": int(node.state), "Counter": node.counter}))
            node.counter = (node.counter + 1) % 16

    def _send_status(self, i: int) -> None:
        node = self._nodes[i]
        if node.silent:
            return
        uptime_ms = max(self._now_ns - node.boot_ns, 0) // 1_000_000
        self._queue(self.codec.encode(f"DriverStatus{i}", {
            "State": int(node.state), "FaultCode": int(node.fault), "BootCount": node.boot_count,
            "UptimeMs": uptime_ms % 2**32}))

    def _queue(self, frame: can.Message) -> None:
        link = self._link
        if link.drop_rate and self._rng.random() < link.drop_rate:
            self._counts["dropped_sent"] += 1
            return
        heapq.heappush(link.tx_queue, (self._now_ns + link.delay_ns, next(self._seq), frame))

    def _flush(self, t_ns: int) -> None:
        link = self._link
        while link.tx_queue and link.tx_queue[0][0] <= t_ns:
            frame = heapq.heappop(link.tx_queue)[2]
            try:
                self.bus.send(frame)
            except can.CanError as exc:
                log.warning("emulator send failed: %s", exc)
                continue
            self._counts["frames_sent"] += 1
