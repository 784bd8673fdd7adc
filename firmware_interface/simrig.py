"""The simulated rig, wired in one place, in two forms.

- **In-process** (``SimulatedRig``, ``InProcessRig``): the emulator on a
  private ``virtual`` bus next to the host. With a ``SimulatedClock`` one
  thread drives both ends: deterministic and faster than real time (tests,
  ``--fast``, calibration dry runs).
- **Its own process** (``EmulatorProcess`` spawns ``python -m crhil sim``;
  ``serve_emulator`` is what that process runs): the drives in real time on
  a bus other processes reach (``udp_multicast`` on this host, or
  ``socketcan`` on vcan0), as a real rig would be.

Both hand the host a ``SimControl``: fault injection, the reference mass,
ground truth and the emulator's counters. In-process it calls the emulator
directly (``LocalSimControl``); out of process it speaks JSON lines over a
loopback TCP socket to the emulator process (``RemoteSimControl`` and
``ControlServer``). Any local process can reach that port, so every request
carries a random token: ``EmulatorProcess`` hands it to its child through
the child's stdin pipe, with the rig (no file, no temporary folder), and
the server refuses a request without it, and any value outside RIG.toml's
ranges. ``rig_at_start`` sets a rig up at a plan's start, the
same way for both forms.
"""

from __future__ import annotations

import contextlib
import hmac
import io
import itertools
import json
import math
import os
import pickle
import random
import secrets
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from typing import Any, Protocol

import numpy as np

from crhil.clock import Clock, SimulatedClock, WallClock
from crhil.errors import ConfigError, CrhilError, DriverError
from crhil.model import RobotParameters, World
from crhil.model.statics import StaticsModel, backend_for
from firmware_interface.bus import open_bus
from firmware_interface.driver import DEFAULT_NODE_TIMEOUT_S, FrameHook, HostDriver
from firmware_interface.emulator import Emulator, EmulatorCounters, GroundTruth, Injections
from firmware_interface.plant import PlantEvent
from firmware_interface.protocol import DEFAULT_CONTROL_RATE_HZ, DriveState, FaultCode
from firmware_interface.rig import MAX_FAULT_DELAY_S, STANDARD_GRAVITY_M_PER_S2, RigParameters

_channels = itertools.count()
Setpoints = Callable[[int], tuple[np.ndarray, float]]
"""``setpoints(t_ns) -> (tensions_n (4,), length_m)``."""

READY_PREFIX = "crhil sim: ready"
"""Start of the one stderr line ``crhil sim`` prints once its drives answer."""
CONTROL_HOST = "127.0.0.1"
TRUTH_POLL_PERIOD_S = 0.02
"""How often the host-side ``RemoteSimControl`` refreshes its cached truth (the scene period's order)."""
READY_TIMEOUT_S = 120.0
"""Longest wait for the emulator process's ready line (a first run compiles the plant's model)."""
STOP_TIMEOUT_S = 5.0
"""Grace after SIGTERM before an emulator process is killed."""
INJECTIONS = ("set_drop_rate", "set_delay", "stick_sensor", "silence", "reset", "hang_reference_mass", "place")
"""The emulator's injection (and placing) methods a ``SimControl`` forwards."""


def new_control_token() -> str:
    """A random token for one emulator's control channel (256 bits)."""
    return secrets.token_hex(32)


def check_injection(op: str, args: list[Any], rig: RigParameters) -> None:
    """Refuse an injection whose values lie outside what a RIG.toml may ask (one line, ``ConfigError``).

    The same ranges as the file's: a probability in [0, 1], a delay in
    [0, ``MAX_FAULT_DELAY_S``] s; a reference mass whose weight stays below
    the rig's overload tension; an existing tendon or node.
    """
    def number(i: int, name: str) -> float:
        if len(args) <= i or isinstance(args[i], bool) or not isinstance(args[i], (int, float)) \
                or not math.isfinite(args[i]):
            raise ConfigError(f"{op}: {name} must be a finite number, got {args[i] if len(args) > i else None!r}")
        return float(args[i])

    if op == "set_drop_rate" and not 0.0 <= number(0, "probability") <= 1.0:
        raise ConfigError(f"set_drop_rate: probability must lie in [0, 1], got {args[0]!r}")
    if op == "set_delay" and not 0.0 <= number(0, "delay_s") <= MAX_FAULT_DELAY_S:
        raise ConfigError(f"set_delay: delay_s must lie in [0, {MAX_FAULT_DELAY_S:g}] s (RIG.toml's "
                          f"faults.delay_s range), got {args[0]!r}")
    if op == "hang_reference_mass" and len(args) > 1 and args[1] is not None:
        top = rig.overload_tension_n / STANDARD_GRAVITY_M_PER_S2
        if not 0.0 <= number(1, "mass_kg") <= top:
            raise ConfigError(f"hang_reference_mass: mass_kg must lie in [0, {top:.3g}] kg (its weight below the "
                              f"rig's {rig.overload_tension_n:g} N overload), got {args[1]!r}")


def rig_at_start(rig: RigParameters | None, *, robot: RobotParameters, world: World, start_tau: np.ndarray,
                 feedback_rate_hz: float) -> RigParameters:
    """The true rig left where a plan starts, as an operator would leave a real one.

    At the start's tensions and length (the drives' brakes hold it until
    enabled), in ``world``, sending feedback at ``feedback_rate_hz``. The
    branch is chosen by the plan's first λ, passed to the emulator as its
    ``lambda_guess``.

    Parameters
    ----------
    rig
        The true rig (None: nominal, with ``robot`` as the true robot).
    robot
        The plan's robot (used only when ``rig`` is None).
    world
        The true world.
    start_tau
        (3,) [N, N, m] the plan's first actuation.
    feedback_rate_hz
        The drives' feedback rate (the host's control rate).
    """
    base = rig if rig is not None else RigParameters(robot=robot)
    tau = np.asarray(start_tau, dtype=float)
    t0, t1, t2, t3 = (float(t) for t in base.robot.tendon_tensions(tau))
    return replace(base, world=world, initial_length_m=float(tau[2]), feedback_rate_hz=float(feedback_rate_hz),
                   initial_tensions_n=(t0, t1, t2, t3))


# -- the control interface ---------------------------------------------------------------------------------


class SimControl(Protocol):
    """What a host may do to, and learn from, the simulated rig besides talking CAN to it."""

    def set_drop_rate(self, probability: float) -> None: ...
    def set_delay(self, delay_s: float) -> None: ...
    def stick_sensor(self, tendon: int, stuck: bool = True) -> None: ...
    def silence(self, node: int | str, silent: bool = True) -> None: ...
    def reset(self, node: int | str) -> None: ...
    def hang_reference_mass(self, tendon: int, mass_kg: float | None) -> None: ...

    def place(self, lambda_guess: Any) -> None:
        """Put the robot on the branch nearest ``lambda_guess`` (6,) at its present tensions and length."""
        ...

    def truth(self) -> GroundTruth:
        """The true state now (may wait for the emulator's tick)."""
        ...

    def truth_nowait(self) -> tuple[GroundTruth, tuple[PlantEvent, ...]] | None:
        """A recent truth and the plant's events, or None; never waits (safe in the control cycle)."""
        ...

    def injections(self) -> Injections:
        """What is injected now: the link's loss and delay, silent nodes, stuck sensors, reference masses."""
        ...

    def counters(self) -> EmulatorCounters: ...
    def plant_events(self) -> tuple[PlantEvent, ...]: ...
    def injected(self) -> list[tuple[int, str, str]]: ...

    def stop(self) -> None:
        """Stop the drives ticking, so their counters are final."""
        ...


class LocalSimControl:
    """``SimControl`` by direct calls on an emulator in this process."""

    def __init__(self, emulator: Emulator) -> None:
        self.emulator = emulator

    def __getattr__(self, name: str) -> Any:
        if name in INJECTIONS:
            return getattr(self.emulator, name)
        raise AttributeError(name)

    def truth(self) -> GroundTruth:
        return self.emulator.truth()

    def truth_nowait(self) -> tuple[GroundTruth, tuple[PlantEvent, ...]] | None:
        # A snap can hold the tick's lock for hundreds of ms on a wall clock: skip, never wait.
        lock = self.emulator._lock
        if not lock.acquire(blocking=False):
            return None
        try:
            return self.emulator.truth(), self.emulator.plant_events
        finally:
            lock.release()

    def injections(self) -> Injections:
        return self.emulator.injections()

    def counters(self) -> EmulatorCounters:
        return self.emulator.counters

    def plant_events(self) -> tuple[PlantEvent, ...]:
        return self.emulator.plant_events

    def injected(self) -> list[tuple[int, str, str]]:
        return list(self.emulator.injected)

    def stop(self) -> None:
        self.emulator.close()


def _truth_to_json(t: GroundTruth) -> dict[str, Any]:
    return {"time_ns": t.time_ns, "lam": t.lam.tolist(), "tau": t.tau.tolist(),
            "tip_position_m": t.tip_position_m.tolist(), "tensions_n": t.tensions_n.tolist(),
            "tendon_excursions_m": t.tendon_excursions_m.tolist(), "length_m": t.length_m,
            "spool_payout_m": t.spool_payout_m.tolist(), "states": [int(s) for s in t.states],
            "faults": [int(f) for f in t.faults], "plant_converged": bool(t.plant_converged),
            "plant_time_ns": t.plant_time_ns}


def _truth_from_json(d: dict[str, Any]) -> GroundTruth:
    arrays = {k: np.asarray(d[k], dtype=float) for k in ("lam", "tau", "tip_position_m", "tensions_n",
                                                          "tendon_excursions_m", "spool_payout_m")}
    return GroundTruth(time_ns=int(d["time_ns"]), length_m=float(d["length_m"]),
                       states=tuple(DriveState(s) for s in d["states"]),
                       faults=tuple(FaultCode(f) for f in d["faults"]),
                       plant_converged=bool(d["plant_converged"]), plant_time_ns=int(d["plant_time_ns"]), **arrays)


def _event_to_json(e: PlantEvent) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(e).items()}


def _event_from_json(d: dict[str, Any]) -> PlantEvent:
    return PlantEvent(kind=d["kind"], tau_from=tuple(d["tau_from"]), tau_to=tuple(d["tau_to"]),
                      lambda_from=tuple(d["lambda_from"]), lambda_to=tuple(d["lambda_to"]), cause=d["cause"])


class ControlServer:
    """The emulator process's control channel: JSON lines on a loopback TCP port.

    A request is ``{"op": NAME, "args": [...], "token": TOKEN}``; the answer
    ``{"ok": true, "value": ...}`` or ``{"ok": false, "error": "one line"}``.
    Operations: the ``INJECTIONS``, ``truth``, ``snapshot`` (truth and plant
    events), ``injections``, ``counters``, ``injected``, ``stop`` and
    ``ping``. A request without the right ``token`` is answered
    ``unauthorized`` and its connection closed; an injection outside
    RIG.toml's ranges is refused (``check_injection``). ``refused`` counts
    both.
    """

    def __init__(self, emulator: Emulator, port: int = 0, *, token: str) -> None:
        if len(token) < 32:
            raise ConfigError("the control channel's token must have at least 32 characters")
        self.token = token
        self._token = token.encode()
        self.refused = 0
        self.emulator = emulator
        self._local = LocalSimControl(emulator)
        self._listener = socket.create_server((CONTROL_HOST, port))
        self.port = int(self._listener.getsockname()[1])
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="crhil-sim-control", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), name="crhil-sim-control-conn", daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        with conn, conn.makefile("rwb") as stream:
            for line in stream:
                try:
                    request = json.loads(line)
                    token = request.get("token") if isinstance(request, dict) else None
                    if not (isinstance(token, str) and hmac.compare_digest(token.encode(), self._token)):
                        self.refused += 1
                        stream.write(json.dumps({"ok": False, "error": "unauthorized"}).encode() + b"\n")
                        stream.flush()
                        return
                except ValueError:
                    self.refused += 1
                    return
                try:
                    value = self._dispatch(str(request["op"]), list(request.get("args", [])))
                    answer: dict[str, Any] = {"ok": True, "value": value}
                except CrhilError as exc:
                    answer = {"ok": False, "error": str(exc)}
                except (ValueError, KeyError, TypeError) as exc:
                    answer = {"ok": False, "error": f"bad control request: {exc}"}
                stream.write(json.dumps(answer).encode() + b"\n")
                stream.flush()

    def _dispatch(self, op: str, args: list[Any]) -> Any:
        local = self._local
        if op in INJECTIONS:
            try:
                check_injection(op, args, self.emulator.rig)
            except ConfigError:
                self.refused += 1
                raise
            getattr(local, op)(*args)  # JSON lists are fine where arrays are expected
            return None
        if op == "truth":
            return _truth_to_json(local.truth())
        if op == "snapshot":
            snap = local.truth_nowait()
            if snap is None:
                return None
            return {"truth": _truth_to_json(snap[0]), "events": [_event_to_json(e) for e in snap[1]]}
        if op == "injections":
            return asdict(local.injections())
        if op == "counters":
            return asdict(local.counters())
        if op == "plant_events":
            return [_event_to_json(e) for e in local.plant_events()]
        if op == "injected":
            return [list(i) for i in local.injected()]
        if op == "stop":
            local.stop()
            return None
        if op == "ping":
            return "pong"
        raise ConfigError(f"unknown control operation {op!r}")

    def close(self) -> None:
        self._closed.set()
        with contextlib.suppress(OSError):
            self._listener.close()


class RemoteSimControl:
    """``SimControl`` of an emulator in another process, over its ``ControlServer``.

    Every call is a round trip on one loopback connection (a lock keeps
    callers' lines apart). ``truth_nowait`` returns what a background
    thread fetched at most ``TRUTH_POLL_PERIOD_S`` ago: the control cycle
    never waits on the other process. ``thread_setup`` is called first
    thing on that thread (a real-time host sets its priority there).
    """

    def __init__(self, port: int, host: str = CONTROL_HOST, *, token: str, timeout_s: float = 10.0,
                 thread_setup: Callable[[], None] | None = None) -> None:
        self._token = token
        self._thread_setup = thread_setup
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        self._stream = self._sock.makefile("rwb")
        self._lock = threading.Lock()
        self._latest: tuple[GroundTruth, tuple[PlantEvent, ...]] | None = None
        self._poller: threading.Thread | None = None
        self._closed = threading.Event()

    def _call(self, op: str, *args: Any) -> Any:
        with self._lock:
            try:
                self._stream.write(json.dumps({"op": op, "args": list(args), "token": self._token}).encode()
                                   + b"\n")
                self._stream.flush()
                line = self._stream.readline()
            except OSError as exc:
                raise DriverError(f"emulator control channel: {exc}") from None
        if not line:
            raise DriverError("emulator control channel closed (the emulator process ended)")
        answer = json.loads(line)
        if not answer["ok"]:
            raise ConfigError(answer["error"])
        return answer["value"]

    def __getattr__(self, name: str) -> Any:
        if name in INJECTIONS:
            return lambda *args: self._call(name, *(np.asarray(a).tolist() if isinstance(a, np.ndarray) else a
                                                    for a in args))
        raise AttributeError(name)

    def truth(self) -> GroundTruth:
        return _truth_from_json(self._call("truth"))

    def truth_nowait(self) -> tuple[GroundTruth, tuple[PlantEvent, ...]] | None:
        if self._poller is None:
            self._poller = threading.Thread(target=self._poll, name="crhil-sim-truth", daemon=True)
            self._poller.start()
        return self._latest

    def _poll(self) -> None:
        if self._thread_setup is not None:
            self._thread_setup()
        while not self._closed.wait(TRUTH_POLL_PERIOD_S):
            try:
                snap = self._call("snapshot")
            except (CrhilError, ValueError):
                return
            if snap is not None:
                self._latest = (_truth_from_json(snap["truth"]), tuple(_event_from_json(e) for e in snap["events"]))

    def injections(self) -> Injections:
        d = self._call("injections")
        return Injections(drop_rate=float(d["drop_rate"]), delay_s=float(d["delay_s"]),
                          silent_nodes=tuple(d["silent_nodes"]), stuck_sensors=tuple(d["stuck_sensors"]),
                          reference_masses_kg=tuple(d["reference_masses_kg"]))

    def counters(self) -> EmulatorCounters:
        return EmulatorCounters(**self._call("counters"))

    def plant_events(self) -> tuple[PlantEvent, ...]:
        return tuple(_event_from_json(e) for e in self._call("plant_events"))

    def injected(self) -> list[tuple[int, str, str]]:
        return [(int(t), str(k), str(n)) for t, k, n in self._call("injected")]

    def stop(self) -> None:
        self._call("stop")

    def close(self) -> None:
        self._closed.set()
        if self._poller is not None:
            self._poller.join(timeout=1.0)
        with contextlib.suppress(OSError):
            self._stream.close()
            self._sock.close()


# -- in-process form ---------------------------------------------------------------------------------------


class InProcessRig:
    """The emulator on a fresh private ``virtual`` channel, and the host's end of it.

    Attributes
    ----------
    host_bus
        The host's bus (the caller builds its ``HostDriver`` on it).
    emulator, control
        The emulator and its ``LocalSimControl``.
    channel
        The virtual channel's name.

    ``start()`` starts the drives ticking: on the ``SimulatedClock``'s
    schedule, or in a real-time thread on any other clock.
    """

    def __init__(self, rig: RigParameters, clock: Clock, *, lambda_guess: np.ndarray | None = None,
                 prefix: str = "crhil-sim") -> None:
        self.clock = clock
        self.channel = f"{prefix}-{os.getpid()}-{next(_channels)}"
        self.host_bus = open_bus("virtual", self.channel)
        self.rig_bus = open_bus("virtual", self.channel)
        self.emulator = Emulator(self.rig_bus, clock, rig, lambda_guess=lambda_guess)
        self.control = LocalSimControl(self.emulator)

    def start(self) -> InProcessRig:
        self.emulator.start()
        return self

    def close(self) -> None:
        self.emulator.close()
        self.host_bus.shutdown()
        self.rig_bus.shutdown()

    def __enter__(self) -> InProcessRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SimulatedRig:
    """``InProcessRig`` on one ``SimulatedClock`` with a ``HostDriver``: a whole rig for tests.

    Parameters
    ----------
    rig
        The true rig (default: nominal).
    robot
        The host's robot (its limits); default the rig's true robot.
    node_timeout_s, frame_hook
        Passed to ``HostDriver``.
    lambda_guess
        (6,) branch hint for the emulator's initial equilibrium.
    """

    def __init__(self, rig: RigParameters | None = None, *, robot: RobotParameters | None = None,
                 node_timeout_s: float = DEFAULT_NODE_TIMEOUT_S, frame_hook: FrameHook | None = None,
                 lambda_guess: np.ndarray | None = None) -> None:
        self.rig = rig if rig is not None else RigParameters()
        self.clock = SimulatedClock()
        self._inner = InProcessRig(self.rig, self.clock, lambda_guess=lambda_guess).start()
        self.channel = self._inner.channel
        self.host_bus = self._inner.host_bus
        self.rig_bus = self._inner.rig_bus
        self.emulator = self._inner.emulator
        self.control = self._inner.control
        self.driver = HostDriver(self.host_bus, robot or self.rig.robot, self.clock,
                                 node_timeout_s=node_timeout_s, frame_hook=frame_hook)

    def run(self, duration_s: float, setpoints: Setpoints | None = None, *,
            rate_hz: float = DEFAULT_CONTROL_RATE_HZ, heartbeat: bool = True, check: bool = True) -> int:
        """A minimal fixed-rate host loop for ``duration_s``; returns cycles run.

        Each cycle: poll (raises on faults), check liveness (if ``check``),
        send ``setpoints(t_ns)`` if given, heartbeat (if ``heartbeat``), sleep.
        """
        period_ns = round(1e9 / rate_hz)
        end = self.clock.now_ns() + round(duration_s * 1e9)
        cycles = 0
        next_ns = self.clock.now_ns()
        while next_ns < end:
            self.driver.poll()
            if check:
                self.driver.check_liveness()
            if setpoints is not None:
                tensions, length = setpoints(next_ns)
                self.driver.send_setpoints(tensions, length)
            if heartbeat:
                self.driver.heartbeat()
            next_ns += period_ns
            self.clock.sleep_until(next_ns)
            cycles += 1
        return cycles

    def idle(self, duration_s: float) -> None:
        """Let simulated time pass with the host doing nothing at all."""
        self.clock.advance(round(duration_s * 1e9))

    def close(self) -> None:
        self.driver.close()
        self._inner.close()

    def __enter__(self) -> SimulatedRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- own-process form --------------------------------------------------------------------------------------


def private_multicast_channel() -> str:
    """A ``GROUP:PORT`` for udp_multicast that parallel runs on this host do not share.

    The group is drawn from the administratively scoped 239.255.0.0/16 and
    the port is one the kernel just handed out as free.
    """
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    group = f"239.255.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("", 0))
        port = int(probe.getsockname()[1])
    return f"{group}:{port}"


def serve_emulator(bus: Any, rig: RigParameters, *, lambda_guess: np.ndarray | None, stop: threading.Event,
                   control_port: int | None = 0, control_token: str | None = None, duration_s: float | None = None,
                   on_ready: Callable[[Emulator, ControlServer | None], None] | None = None) -> Emulator:
    """Run the drives on ``bus`` in real time until ``stop`` is set (or ``duration_s``).

    The body of ``crhil sim``: the emulator ticks on the wall clock in its
    thread, a ``ControlServer`` (unless ``control_port`` is None) serves
    its ``SimControl`` to requests carrying ``control_token`` (default: a
    new random one, ``server.token``), and
    ``on_ready`` is called once both run. Returns the stopped emulator (its
    counters final).
    """
    # No spinning: the host's loop, not the emulator, needs the core's attention.
    emulator = Emulator(bus, WallClock(spin_ns=0), rig, lambda_guess=lambda_guess)
    server = None
    if control_port is not None:
        server = ControlServer(emulator, control_port, token=control_token or new_control_token())
    try:
        emulator.start()
        if on_ready is not None:
            on_ready(emulator, server)
        stop.wait(duration_s)
    finally:
        emulator.close()
        if server is not None:
            server.close()
    return emulator


def write_setup(stream: Any, rig: RigParameters, lambda_guess: np.ndarray | None, token: str) -> None:
    """The resolved rig, branch hint and control token for an emulator process this one spawns.

    Written to the child's stdin (a pipe only the two share): a length, then
    one pickle. See ``read_setup``.
    """
    data = pickle.dumps({"rig": rig, "lambda_guess": None if lambda_guess is None else np.asarray(lambda_guess),
                         "token": token})
    stream.write(struct.pack("<Q", len(data)) + data)
    stream.flush()


SETUP_MAX_BYTES = 64 << 20


def read_setup(stream: Any) -> tuple[RigParameters, np.ndarray | None, str]:
    """``write_setup``'s rig, branch hint and token, read from ``stream`` (the child's stdin).

    Only for what this package's parent process wrote into its child's pipe.
    """
    try:
        head = stream.read(8)
        if len(head) != 8:
            raise EOFError("no setup on stdin")
        (size,) = struct.unpack("<Q", head)
        if size > SETUP_MAX_BYTES:
            raise ValueError(f"a setup of {size} bytes")
        body = stream.read(size)
        if len(body) != size:
            raise EOFError("the setup on stdin was cut short")
        data = pickle.loads(body)  # noqa: S301 — written by our parent into the pipe it spawned us with
        return data["rig"], data["lambda_guess"], str(data["token"])
    except (OSError, pickle.UnpicklingError, KeyError, EOFError, ValueError, TypeError) as exc:
        raise ConfigError(f"--setup-stdin: not a setup written by crhil execute --sim ({exc})") from None


def prepare_plant_model(rig: RigParameters) -> None:
    """Compile (where the cache lacks them) every library the plant of ``rig`` loads.

    Done by the process that spawns an emulator, before it waits for the
    ready line: the child then only loads them. Without it a first run for a
    world compiled in the child, beside the host's own compile of the same
    libraries, and on a busy machine outlasted ``READY_TIMEOUT_S``.
    """
    backend_for(StaticsModel(rig.robot, rig.world, n_steps=rig.n_steps).layout).load_all()


class EmulatorProcess:
    """``python -m crhil sim`` in its own process on a private udp_multicast group, and its control.

    Spawned with ``rig`` already set up (``rig_at_start``) and waited for
    until its ready line. It runs in its own session (a terminal's Ctrl-C
    reaches the host only, which ramps down before stopping it) and
    watches its stdin: if this process dies, the pipe closes and the
    emulator exits too. ``close()`` stops it: SIGTERM, then SIGKILL after
    ``STOP_TIMEOUT_S``.

    Attributes
    ----------
    interface, channel
        The bus to open on the host's side.
    control
        ``RemoteSimControl``.
    pid
        The emulator process's id.
    """

    def __init__(self, rig: RigParameters, *, lambda_guess: np.ndarray | None = None,
                 channel: str | None = None, extra_args: Sequence[str] = (),
                 ready_timeout_s: float = READY_TIMEOUT_S,
                 thread_setup: Callable[[], None] | None = None, fifo_priority: int | None = None) -> None:
        self.interface = "udp_multicast"
        self.channel = channel or private_multicast_channel()
        prepare_plant_model(rig)
        # The token and the rig go through the child's stdin, never a file or its command line.
        self.token = new_control_token()
        cmd = [sys.executable, "-m", "crhil", "sim", "--interface", self.interface, "--channel", self.channel,
               "--setup-stdin", "--control-port", "0", "--stop-on-stdin-close", *extra_args]
        if fifo_priority is not None:
            cmd += ["--fifo-priority", str(fifo_priority)]
        self._stderr: list[str] = []
        self._thread_setup = thread_setup
        self.control: RemoteSimControl | None = None
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, start_new_session=True)
        self.pid = self.proc.pid
        assert self.proc.stdin is not None and self.proc.stderr is not None
        self._stderr_text = io.TextIOWrapper(self.proc.stderr, encoding="utf-8", errors="replace")
        # The drives are another machine's: a host pinned with --cpu must not
        # pin its emulator to the same core (the child inherits the mask).
        try:
            os.sched_setaffinity(self.pid, range(os.cpu_count() or 1))
        except (AttributeError, OSError):
            pass
        try:
            with contextlib.suppress(BrokenPipeError):
                write_setup(self.proc.stdin, rig, lambda_guess, self.token)
            port = self._wait_ready(ready_timeout_s)
            self.control = RemoteSimControl(port, token=self.token, thread_setup=thread_setup)
        except BaseException:
            self.close()
            raise

    def _wait_ready(self, timeout_s: float) -> int:
        lines: list[str] = []
        found: list[int] = []
        done = threading.Event()

        def read() -> None:
            if self._thread_setup is not None:
                self._thread_setup()  # a real-time host's worker priority, like its other threads
            for line in self._stderr_text:
                lines.append(line.rstrip("\n"))
                if not found and line.startswith(READY_PREFIX) and " control " in line:
                    found.append(int(line.rsplit(":", 1)[1].split()[0]))
                    done.set()
            done.set()

        self._reader = threading.Thread(target=read, name="crhil-sim-stderr", daemon=True)
        self._reader.start()
        self._stderr = lines
        if not done.wait(timeout_s):
            raise DriverError(f"the emulator process gave no ready line within {timeout_s:g} s")
        if not found:
            self.proc.wait(timeout=STOP_TIMEOUT_S)
            last = next((ln for ln in reversed(lines) if ln.strip()), "no output")
            raise DriverError(f"the emulator process ended before it was ready (exit {self.proc.returncode}): {last}")
        return found[0]

    @property
    def stderr_lines(self) -> list[str]:
        """What the emulator process printed so far."""
        return list(self._stderr)

    def close(self) -> None:
        """Stop the emulator process and wait for it (idempotent)."""
        if self.control is not None:
            self.control.close()
            self.control = None
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.terminate()
            try:
                self.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
