"""The five motor drivers' firmware and the true robot: a second node on the bus.

It speaks ``crhil_drives.dbc`` through the same ``Codec`` as the host, so
the host cannot tell it from the rig. Inside: per tendon drive a tension
loop (rate-limited reference, first-order lag), a load cell with offset,
gain and noise, and a spool encoder; an elongation stage with a
rate-limited position loop; per node a state machine, a watchdog and limit
checks; and the true robot's physics (``Plant``). Faults can be injected for
tests: frame drops, transport delay, a stuck load cell, a silent node, a
driver reset, and a hanging reference mass for load-cell calibration. The
rig's ``FaultSchedule`` (a RIG.toml's ``[faults]`` table) sets the loss and
delay from power-up and fires the timed faults on the emulator's clock. A
rig with a ``tip_tracker`` also sends its readings (``tracker``), through
the same link.

Time comes from the injected clock. On a ``SimulatedClock`` ``start()``
registers the firmware tick with ``clock.every`` and nothing runs between
the host's ``sleep_until`` calls: one thread, deterministic. On any other
clock ``start()`` runs the tick in a background thread in real time.

The parts live beside this module: ``node`` (state machine, watchdog),
``loops`` (tension and stage loops), ``load_cell``, ``encoder``, ``link``
(loss and delay), ``dispatch`` (frames in and out) and ``faults``
(injection). This module runs them, one tick at a time.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import cast

import can
import numpy as np

from crhil.clock import Clock, SimulatedClock
from firmware_interface.emulator.dispatch import Dispatch
from firmware_interface.emulator.encoder import SpoolEncoder
from firmware_interface.emulator.faults import (
    Injections,
    TimedFaults,
    check_lambda_guess,
    check_reference_mass,
    node_index,
    tendon_index,
)
from firmware_interface.emulator.link import Link
from firmware_interface.emulator.load_cell import LoadCell
from firmware_interface.emulator.loops import StageLoop, TensionLoop
from firmware_interface.emulator.node import Node
from firmware_interface.emulator.tracker import TipTracker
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
)
from firmware_interface.rig import RigParameters

log = logging.getLogger(__name__)

# Beyond this lag the real-time thread stops catching up and resynchronises.
MAX_LAG_S = 0.05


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
    plant_time_ns
        Emulator time of the plant's last update: lam, tau, the tip and the
        excursions are the equilibrium of that instant (the plant runs at
        ``plant_rate_hz``, below the drives' tick), the rest is of ``time_ns``.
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
    plant_time_ns: int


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
        self.rig = rig = rig if rig is not None else RigParameters()
        self.codec = Codec()
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(rig.seed)
        self._link = Link(bus, self._rng, drop_rate=rig.faults.frame_loss,
                          delay_ns=round(rig.faults.delay_s * 1e9))
        self._dispatch = Dispatch(self.codec, self)
        self._tick_ns = rig.tick_ns
        self._feedback_ns = round(1e9 / rig.feedback_rate_hz)
        self._plant_ns = round(1e9 / rig.plant_rate_hz)
        self._status_ns = round(STATUS_PERIOD_S * 1e9)
        self._watchdog_ns = round(rig.watchdog_timeout_s * 1e9)
        now = clock.now_ns()
        self._now_ns = now
        self._next_feedback_ns = now
        self._next_status_ns = now
        self._next_plant_ns = now
        self._plant_time_ns = now
        self._nodes = [Node.powered_up(name, now) for name in NODE_NAMES]
        initial = np.asarray(rig.initial_tensions_n, dtype=float)
        self._tendons = [TensionLoop.holding_at(float(initial[i])) for i in range(TENDON_COUNT)]
        self._cells = [LoadCell(gain=rig.load_cell_gain[i], offset_n=rig.load_cell_offset_n[i],
                                noise_n=rig.load_cell_noise_n) for i in range(TENDON_COUNT)]
        self._encoders = [SpoolEncoder(radius_m=rig.spool_radius_m[i], nominal_radius_m=rig.nominal_spool_radius_m,
                                       counts_per_rev=rig.encoder_counts_per_rev, slack_m=rig.tendon_slack_m[i],
                                       taut_tension_n=rig.slack_taut_tension_n) for i in range(TENDON_COUNT)]
        self._stage = StageLoop.at(rig.initial_length_m)
        self.plant = Plant(rig.robot, rig.world, tensions_n=initial.copy(),
                           length_m=rig.initial_length_m, lambda_guess=lambda_guess,
                           n_steps=rig.n_steps)
        for encoder in self._encoders:
            # Absolute encoders read zero at the straight, slack pose at the
            # initial length (their homing), so host excursions are absolute
            # even when the rod starts bent; incremental ones zero at boot.
            encoder.home(self._stage.position_m)
        self._timed = TimedFaults(rig.faults, now)
        self._tracker = None if rig.tip_tracker is None else TipTracker(rig.tip_tracker, self.codec, rig.seed, now)
        self._handle: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def injected(self) -> list[tuple[int, str, str]]:
        """``(t_ns, kind, node)`` of every scheduled fault fired so far."""
        return self._timed.injected

    # -- lifecycle ---------------------------------------------------------

    def start(self) -> Emulator:
        """Start ticking: on the simulated clock's schedule, or in a real-time thread."""
        if self._handle is not None or self._thread is not None:
            return self
        if self.clock.simulated:
            self._handle = cast(SimulatedClock, self.clock).every(self._tick_ns, self.tick)
        else:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="crhil-emulator", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop ticking (the bus stays open: the caller owns it)."""
        if self._handle is not None:
            cast(SimulatedClock, self.clock).cancel(self._handle)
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
        with self._lock:
            self._link.set_drop_rate(probability)

    def set_delay(self, delay_s: float) -> None:
        """Transport delay added to every frame in both directions."""
        with self._lock:
            self._link.set_delay(delay_s)

    def stick_sensor(self, tendon: int, stuck: bool = True) -> None:
        """Freeze (or release) the load-cell reading of ``tendon``."""
        with self._lock:
            self._cells[tendon_index(tendon)].stuck = stuck

    def silence(self, node: int | str, silent: bool = True) -> None:
        """Make a node stop (or resume) transmitting; it keeps running."""
        with self._lock:
            self._nodes[node_index(node)].silent = silent

    def reset(self, node: int | str) -> None:
        """Reboot a drive: it goes mute, forgets its state and encoder zero, and comes back DISABLED."""
        with self._lock:
            i = node_index(node)
            self._nodes[i].reboot(self._now_ns)
            if i < TENDON_COUNT:
                self._tendons[i].reboot()
            else:
                self._stage.hold()

    def hang_reference_mass(self, tendon: int, mass_kg: float | None) -> None:
        """Hang a known mass on ``tendon``'s load cell (None removes it).

        Models the calibration step where an operator detaches the tendon
        and hangs a reference mass from the load cell: while it hangs the
        load cell measures ``mass_kg * g`` (through its offset, gain and
        noise) instead of the tendon's tension.
        """
        check_reference_mass(mass_kg)
        with self._lock:
            self._cells[tendon_index(tendon)].reference_mass_kg = mass_kg

    def place(self, lambda_guess: np.ndarray) -> None:
        """Put the robot on the equilibrium nearest ``lambda_guess`` (6,) at its present tensions and length.

        What an operator does by pushing the rod onto another branch before
        a run (the drives' brakes keep the tensions). Events are kept.
        """
        guess = check_lambda_guess(lambda_guess)
        with self._lock:
            events = self.plant.events
            self.plant = Plant(self.rig.robot, self.rig.world, tensions_n=self._tensions(),
                               length_m=self._stage.position_m, lambda_guess=guess, n_steps=self.rig.n_steps)
            self.plant.events = events

    def injections(self) -> Injections:
        """What is injected now (set by the methods above or by the rig's timed faults)."""
        with self._lock:
            return Injections(drop_rate=self._link.drop_rate, delay_s=self._link.delay_ns / 1e9,
                              silent_nodes=tuple(NODE_NAMES[i] for i, n in enumerate(self._nodes) if n.silent),
                              stuck_sensors=tuple(i for i, c in enumerate(self._cells) if c.stuck),
                              reference_masses_kg=tuple(c.reference_mass_kg for c in self._cells))

    @property
    def counters(self) -> EmulatorCounters:
        with self._lock:
            link, dispatch = self._link, self._dispatch
            return EmulatorCounters(
                frames_received=link.frames_received, frames_sent=link.frames_sent,
                dropped_received=link.dropped_received, dropped_sent=link.dropped_sent,
                unknown_frames=dispatch.unknown_frames, malformed_frames=dispatch.malformed_frames,
                setpoint_gaps=dispatch.setpoint_gaps)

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
                tensions_n=self._tensions(),
                tendon_excursions_m=s.tendon_excursions_m.copy(),
                length_m=self._stage.position_m,
                spool_payout_m=np.array([self._encoders[i].true_payout_m(self._spool_path(i))
                                         for i in range(TENDON_COUNT)]),
                states=tuple(n.state for n in self._nodes),
                faults=tuple(n.fault for n in self._nodes),
                plant_converged=s.converged,
                plant_time_ns=self._plant_time_ns,
            )

    def _tensions(self) -> np.ndarray:
        return np.array([t.tension_n for t in self._tendons])

    def _spool_path(self, i: int) -> float:
        return self._encoders[i].path_m(self._stage.position_m, self.plant.state.tendon_excursions_m[i],
                                        self._tendons[i].tension_n)

    # -- the firmware tick --------------------------------------------------

    def tick(self, t_ns: int) -> None:
        """One firmware step at time ``t_ns``: receive, control, physics, transmit."""
        with self._lock:
            rig = self.rig
            dt_s = max(t_ns - self._now_ns, 0) * 1e-9
            self._now_ns = t_ns
            self._timed.fire_due(t_ns, self)
            for frame in self._link.receive(t_ns):
                self._dispatch.handle(frame, t_ns)
            for i in range(len(NODE_NAMES)):
                self._supervise(i, t_ns)
            for i, loop in enumerate(self._tendons):
                cell = self._cells[i]
                loop.step(self._nodes[i].state, dt_s, gain=cell.gain, offset_n=cell.offset_n,
                          rate_limit_n_per_s=rig.tension_rate_limit_n_per_s,
                          time_constant_s=rig.tension_time_constant_s)
            self._stage.step(self._nodes[ELONGATION_NODE].state == DriveState.ENABLED, dt_s,
                             rate_limit_m_per_s=rig.stage_rate_limit_m_per_s,
                             time_constant_s=rig.stage_time_constant_s)
            if t_ns >= self._next_plant_ns:
                self._next_plant_ns = max(self._next_plant_ns + self._plant_ns, t_ns + 1)
                self.plant.update(self._tensions(), self._stage.position_m)
                self._plant_time_ns = t_ns
            for i, cell in enumerate(self._cells):
                cell.read(self._tendons[i].tension_n, self._rng)
            if t_ns >= self._next_feedback_ns:
                self._next_feedback_ns = max(self._next_feedback_ns + self._feedback_ns, t_ns + 1)
                self._send_feedback()
            periodic = t_ns >= self._next_status_ns
            if periodic:
                self._next_status_ns = max(self._next_status_ns + self._status_ns, t_ns + 1)
            for i, node in enumerate(self._nodes):
                if (periodic or node.status_due) and node.state != DriveState.BOOT:
                    if not node.silent:
                        self._link.send(self._dispatch.status(i, node, self._now_ns), self._now_ns)
                    node.status_due = False
            tracker = self._tracker
            if tracker is not None and tracker.due(t_ns):
                # The plant's equilibrium of this tick, as ``truth().tip_position_m``.
                self._link.send(tracker.reading(self.plant.state.tip_position_m), t_ns, rng=tracker.loss_rng)
            self._link.flush(t_ns)

    def _supervise(self, i: int, t_ns: int) -> None:
        node = self._nodes[i]
        if node.state == DriveState.BOOT:
            if node.finish_boot(t_ns) and i < TENDON_COUNT and not self.rig.absolute_encoders:
                # An incremental encoder powers up at zero wherever the spool is.
                self._encoders[i].zero(self._spool_path(i))
            return
        node.watch(t_ns, self._watchdog_ns)
        if i < TENDON_COUNT and self._tendons[i].tension_n > self.rig.overload_tension_n:
            node.set_state(DriveState.FAULT, FaultCode.OVERLOAD)
        if i == ELONGATION_NODE and self._stage.out_of_travel(self.rig.robot.min_length_m,
                                                               self.rig.robot.max_length_m):
            node.set_state(DriveState.FAULT, FaultCode.TRAVEL_LIMIT)

    def _send_feedback(self) -> None:
        for i in range(TENDON_COUNT):
            node = self._nodes[i]
            if node.state == DriveState.BOOT or node.silent:
                continue
            payout_m = self._encoders[i].reported_payout_m(self._spool_path(i))
            self._link.send(self._dispatch.tendon_feedback(i, node, self._cells[i].reading_n, payout_m), self._now_ns)
        node = self._nodes[ELONGATION_NODE]
        if node.state != DriveState.BOOT and not node.silent:
            self._link.send(self._dispatch.elongation_feedback(node, self._stage.position_m), self._now_ns)

    # -- what host frames do (called by ``Dispatch``) -----------------------

    def heard(self, nodes: range | list[int], t_ns: int) -> None:
        for i in nodes:
            self._nodes[i].last_host_ns = t_ns

    def command(self, i: int, code: int) -> None:
        accepted = self._nodes[i].command(code, self._now_ns)
        if accepted == Command.ENABLE:
            if i < TENDON_COUNT:
                self._tendons[i].enable(self._cells[i].gain, self._cells[i].offset_n)
            else:
                self._stage.hold()
        elif accepted == Command.ZERO_ENCODER and i < TENDON_COUNT:
            self._encoders[i].zero(self._spool_path(i))

    def tension_setpoint(self, i: int, value_n: float) -> None:
        if self._nodes[i].state != DriveState.ENABLED:
            return
        if not TensionLoop.accepts(value_n, self.rig.robot.max_tension_n):
            self._nodes[i].set_state(DriveState.FAULT, FaultCode.SETPOINT_LIMIT)
            return
        self._tendons[i].setpoint_n = value_n

    def length_setpoint(self, value_m: float) -> None:
        node = self._nodes[ELONGATION_NODE]
        if node.state != DriveState.ENABLED:
            return
        if not StageLoop.accepts(value_m, self.rig.robot.min_length_m, self.rig.robot.max_length_m):
            node.set_state(DriveState.FAULT, FaultCode.SETPOINT_LIMIT)
            return
        self._stage.setpoint_m = value_m
