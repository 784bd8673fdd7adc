"""One ``crhil execute`` run: bus, drives (real or emulated), log, executor.

This is the only place that wires CAN, clocks, files and the math
together; ``run_session`` is what the CLI calls and what tests drive.
"""

from __future__ import annotations

import datetime as _dt
import os
import secrets
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from crhil import __version__
from crhil.clock import SimulatedClock, WallClock
from crhil.errors import ConfigError, RecordFileError
from crhil.execution.executor import ExecutionSettings, ExecutionSummary, Executor
from crhil.execution.plan_view import ExecutionPlan
from crhil.execution.realtime import emulator_priority, realtime, worker_thread
from crhil.execution.stops import StopRequest
from crhil.model import RobotParameters, StaticsModel, World
from crhil.records.run_log import RunLogWriter
from crhil.records.topics import TRUTH


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionOptions:
    """How to run: against the emulator (``sim``) or a bus, and with what.

    Attributes
    ----------
    sim
        Run against the emulator: with ``fast`` in this process on a private
        virtual bus; without, in its own process (``crhil sim``) on a private
        udp_multicast group, in real time.
    fast
        With ``sim``: a simulated clock, as fast as the machine allows (deterministic).
    world
        With ``sim``: the true world (default: the plan's).
    rig
        With ``sim``: the true rig (``firmware_interface.RigParameters``); its
        world and initial length are replaced by the run's.
    interface, channel, bitrate
        The bus for a real rig.
    bus_source
        Where that choice came from (``firmware_interface.bus.BusChoice.source``), for the log.
    log_path
        Run log (default next to the plan).
    calibration
        A loaded calibration (``calibration.Calibration``) or None.
    estimator
        Run the EKF (with the world filter beside it).
    chart_monitor
        With ``estimator``: run the chart monitor, which replans when the
        estimate leaves the plan's charts (``crhil execute`` does, unless
        ``--no-estimator``).
    settings
        Executor tuning.
    cpu
        Pin the control cycle to this CPU (real clock only; see ``crhil.execution.realtime``).
    tip_tracker
        The rig's tip tracker (``crhil.estimation.sensors.TipTracker``, a
        robot file's ``[tip_tracker]``), or None: its readings join the
        world's estimate.
    """

    sim: bool = False
    fast: bool = False
    world: World | None = None
    rig: Any = None
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    bus_source: str = "default: nothing configured"
    log_path: Path | None = None
    calibration: Any = None
    estimator: bool = True
    chart_monitor: bool = False
    settings: ExecutionSettings = ExecutionSettings()
    cpu: int | None = None
    tip_tracker: Any = None


def default_log_path(plan_path: Path) -> Path:
    """``PLAN-run-DATE-TIME-XXXXXXXX.mcap`` beside the plan: the suffix is random (32 bits), so a
    name cannot be guessed ahead and planted; the log is created exclusively, and a collision draws again."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return plan_path.with_name(f"{plan_path.stem}-run-{stamp}-{secrets.token_hex(4)}.mcap")


DEFAULT_LOG_ATTEMPTS = 16


def _open_log(options: SessionOptions, plan_path: Path, metadata: dict[str, Any]) -> RunLogWriter:
    """The run log, created exclusively: the user's ``--log``, or a fresh default name."""
    if options.log_path is not None:
        return RunLogWriter(options.log_path, metadata=metadata, version=__version__, thread_setup=worker_thread)
    for _ in range(DEFAULT_LOG_ATTEMPTS - 1):
        path = default_log_path(plan_path)
        try:
            return RunLogWriter(path, metadata=metadata, version=__version__, thread_setup=worker_thread)
        except RecordFileError:
            if not os.path.lexists(path):
                raise
    return RunLogWriter(default_log_path(plan_path), metadata=metadata, version=__version__,
                        thread_setup=worker_thread)


def check_robot(plan: ExecutionPlan, robot: RobotParameters, calibration: Any = None) -> None:
    """Refuse a plan made for another robot configuration (one line naming the keys).

    With a calibration, the plan must have been made for the robot the
    calibration identified (``crhil plan --calibration``): a nominal plan on
    a rod whose stiffness was found 20 % off would miss its goal by millimetres.
    """
    if calibration is not None:
        why = calibration.plan_mismatch(plan.robot, robot)
        if why is not None:
            raise ConfigError(f"{plan.source}: {why}: re-plan for the calibrated robot with "
                              f"`crhil plan PROBLEM.toml --calibration {calibration.source} -o PLAN.mcap`")
        return
    ours, theirs = robot.fingerprint(), plan.robot.fingerprint()
    differing = robot.differing(plan.robot)
    if differing:
        detail = ", ".join(f"{k} {theirs.get(k)!r} (plan) vs {ours[k]!r} (configured)" for k in differing[:3])
        raise ConfigError(f"{plan.source}: plan was made for a different robot configuration: {detail}")


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Signals that end a run the safe way (exit code 128 + n)."""


@contextmanager
def _handling(handler: Callable[[int, Any], None]) -> Iterator[None]:
    """``handler`` for every stop signal while inside; the previous handlers restored after."""
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    for s in STOP_SIGNALS:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """While inside, SIGINT, SIGTERM and SIGHUP request the safe end instead of killing the process.

    The handler only records the request (``StopRequest.request(signum)``,
    or ``set()`` for a plain event); later signals change nothing, so a
    second Ctrl-C cannot cut the ramp-down short. Outside the main thread
    (where Python cannot install handlers) this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: Any) -> None:
        request = getattr(stop, "request", None)
        if request is not None:
            request(signum)
        else:
            stop.set()

    with _handling(handler):
        yield


class SignalStop(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP, raised like Ctrl-C by ``raise_on_signals``.

    A ``KeyboardInterrupt``, so code whose safe stop already runs on Ctrl-C
    (calibration's runner) runs it for the other two as well.
    ``exit_code`` is the shell's 128 + n.
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        self.exit_code = 128 + self.signum
        self.name = signal.Signals(self.signum).name
        super().__init__(self.name)


@contextmanager
def raise_on_signals() -> Iterator[None]:
    """While inside, the first SIGINT, SIGTERM or SIGHUP raises ``SignalStop`` in the main thread.

    Later signals are ignored, so they cannot cut the safe stop short. For
    code that stops safely on an exception; the executor uses
    ``stop_on_signals`` instead (a request it honours at the next cycle).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised: list[int] = []

    def handler(signum: int, _frame: Any) -> None:
        if not raised:
            raised.append(signum)
            raise SignalStop(signum)

    with _handling(handler):
        yield


def _estimator_factory(plan: ExecutionPlan, dt_s: float, tip_tracker: Any = None):  # type: ignore[no-untyped-def]
    """The run's estimator, told its update period ``dt_s`` [s] (its process noise scales with it):
    the EKF of (lambda, tau) in the world the world filter estimates beside it."""
    from crhil.estimation import ManifoldEstimator
    from crhil.estimation.joint import JointEstimator

    hints = tuple(np.asarray(plan.lams[i]) for i in sorted({0, len(plan.lams) // 2, len(plan.lams) - 1}))

    def make(model, lam, tau):  # type: ignore[no-untyped-def]
        ekf = ManifoldEstimator(model, lam=lam, tau=tau, branch_hints=hints, dt_s=dt_s)
        return JointEstimator(model, ekf, uncertainty=plan.uncertainty, seeds=tuple(plan.lams), tracker=tip_tracker)

    return make


def _truth_recorder(control: Any, log: RunLogWriter) -> Callable[[int], bool]:
    """Records the simulated rig's true state on ``/truth`` and each new plant snap as an event.

    Called from the control cycle, so it only takes what ``truth_nowait``
    has (in-process: skipped while the emulator's tick holds its lock, a
    snap can take hundreds of ms; own process: the last polled snapshot).
    It returns False when it had nothing to take, and the executor tries
    again next cycle.
    """
    seen = [0, -1]

    def record(t_ns: int) -> bool:
        snap = control.truth_nowait()
        if snap is None:
            return False
        truth, events = snap
        if truth.time_ns == seen[1]:
            return True  # nothing new since the last sample
        seen[1] = truth.time_ns
        log.write(TRUTH.name, t_ns, TRUTH.payload(truth))
        for e in events[seen[0]:]:
            log.event(t_ns, "snap" if e.kind == "snap" else "plant_lost",
                      f"plant {e.kind} ({e.cause}): tau {list(e.tau_from)} -> {list(e.tau_to)}",
                      lambda_to=list(e.lambda_to), cause=e.cause)
        seen[0] = len(events)
        return True

    return record


FINAL_DRAIN_S = 0.02
"""After the run: time for the drives to read the host's last frames before they stop ticking."""


def _final_sim_details(control: Any, driver: Any, clock: Any) -> dict[str, Any]:
    """Stop the simulated drives and read their counters, so both sides' frame counts are final.

    The drives first read the last frames, then stop; what they sent is
    drained after. A failure here (the emulator process gone) is reported
    in the details, never raised over the run's own outcome.
    """
    clock.sleep_until(clock.now_ns() + round(FINAL_DRAIN_S * 1e9))
    try:
        control.stop()
    except Exception as exc:  # noqa: BLE001 — the run's outcome stands; say why the counts are missing
        return {"emulator_error": str(exc)}
    if not clock.simulated:
        # Frames in flight between the processes when the drives stopped.
        clock.sleep_until(clock.now_ns() + round(FINAL_DRAIN_S * 1e9))
    for _ in range(10_000):  # each poll takes a bounded batch; drain what the drives sent to the last frame
        try:
            if driver.poll() == 0:
                break
        except Exception:  # noqa: BLE001 — faults at shutdown change nothing now
            pass
    c = control.counters()
    return {"emulator_frames_received": int(c.frames_received), "emulator_frames_sent": int(c.frames_sent),
            "emulator_frames_dropped": int(c.dropped_received + c.dropped_sent),
            "faults_injected": [{"t_s": t / 1e9, "kind": k, "node": n} for t, k, n in control.injected()],
            "plant_events": len(control.plant_events())}


def run_session(
    plan: ExecutionPlan,
    robot: RobotParameters,
    options: SessionOptions,
    *,
    plan_path: Path,
    progress: Callable[[str, float, str], None] | None = None,
    monitor_factory: Callable[..., Any] | None = None,
    on_emulator: Callable[[Any], None] | None = None,
    stop_event: threading.Event | None = None,
    sinks: tuple[Any, ...] = (),
) -> tuple[ExecutionSummary, dict[str, Any]]:
    """Execute ``plan``; returns the summary and sim details (emulator counters).

    ``on_emulator`` (tests) receives, before the run starts, the emulator
    (``--fast``: in this process) or the ``SimControl`` of the emulator
    process, to inject faults; ``monitor_factory`` (tests) replaces the
    chart monitor (``options.chart_monitor``) with its
    ``(plan, event, clock=, model=)``; ``stop_event`` lets a caller request the safe end. From
    the main thread, SIGINT, SIGTERM and SIGHUP request it too, for the
    whole session (see ``stop_on_signals``). ``sinks`` (``LiveView``)
    receive the run log's records as they are written.
    """
    stop = stop_event if stop_event is not None else StopRequest()
    with stop_on_signals(stop), realtime(options.cpu, enabled=not options.fast) as notices:
        sys.stderr.writelines(f"crhil: {line}\n" for line in notices)
        return _run_session(plan, robot, options, plan_path=plan_path, progress=progress,
                            monitor_factory=monitor_factory, on_emulator=on_emulator, stop=stop, sinks=sinks)


def _run_session(
    plan: ExecutionPlan,
    robot: RobotParameters,
    options: SessionOptions,
    *,
    plan_path: Path,
    progress: Callable[[str, float, str], None] | None,
    monitor_factory: Callable[..., Any] | None,
    on_emulator: Callable[[Any], None] | None,
    stop: threading.Event,
    sinks: tuple[Any, ...],
) -> tuple[ExecutionSummary, dict[str, Any]]:
    from firmware_interface.bus import open_bus
    from firmware_interface.driver import HostDriver

    check_robot(plan, robot, options.calibration)
    rig: Any = None
    if options.sim:
        from firmware_interface.simrig import rig_at_start

        world = options.world if options.world is not None else plan.world
        rig = rig_at_start(options.rig, robot=plan.robot, world=world, start_tau=np.asarray(plan.taus[0], dtype=float),
                           feedback_rate_hz=options.settings.rate_hz)
    interface = ("virtual" if options.fast else "udp_multicast") if options.sim else options.interface
    metadata = {
        "plan": {"source": plan.source, **plan.config},
        "robot": robot.fingerprint(),
        "settings": {k: getattr(options.settings, k) for k in options.settings.__dataclass_fields__},
        "run": {"sim": options.sim, "fast": options.fast, "interface": interface,
                "channel": None if options.sim else options.channel, "bitrate": options.bitrate,
                "bus_source": "private (--sim)" if options.sim else options.bus_source,
                "calibration": getattr(options.calibration, "source", None),
                "tip_tracker": options.tip_tracker.as_dict() if options.tip_tracker is not None else None,
                "rig": rig.as_dict() if rig is not None else None},
    }
    details: dict[str, Any] = {}
    with _open_log(options, plan_path, metadata) as log, ExitStack() as resources:
        for sink in sinks:
            log.add_sink(sink)
        control: Any = None
        lambda_guess = np.asarray(plan.lams[0], dtype=float)
        if options.sim and options.fast:
            from firmware_interface.simrig import InProcessRig

            clock: Any = SimulatedClock()
            inproc = resources.enter_context(InProcessRig(rig, clock, lambda_guess=lambda_guess, prefix="crhil-exec"))
            if on_emulator is not None:
                on_emulator(inproc.emulator)
            inproc.start()
            control, host_bus = inproc.control, inproc.host_bus
            log.event(clock.now_ns(), "sim", f"emulated rig on virtual channel {inproc.channel} (simulated clock)")
        elif options.sim:
            from firmware_interface.simrig import EmulatorProcess, private_multicast_channel

            clock = WallClock()
            # The host joins the group first, so it hears the drives' very first frame.
            channel = private_multicast_channel()
            host_bus = open_bus("udp_multicast", channel)
            resources.callback(host_bus.shutdown)
            # Stopped at every end: the ExitStack closes it after the drives are read out (below).
            process = resources.enter_context(EmulatorProcess(rig, lambda_guess=lambda_guess, channel=channel,
                                                                    thread_setup=worker_thread,
                                                                    fifo_priority=emulator_priority()))
            control = process.control
            if on_emulator is not None:
                on_emulator(control)
            log.event(clock.now_ns(), "sim", f"emulator process {process.pid} on udp_multicast {process.channel} "
                      "(real time)")
        else:
            clock = WallClock()
            host_bus = open_bus(options.interface, options.channel, options.bitrate)
            resources.callback(host_bus.shutdown)
            log.event(clock.now_ns(), "bus", f"CAN bus {options.interface}:{options.channel} "
                      f"(from {options.bus_source})")
        truth: Callable[[], np.ndarray] | None = None
        if control is not None:
            truth = lambda: np.asarray(control.truth().tip_position_m)  # noqa: E731
        driver = HostDriver(host_bus, robot, clock, frame_hook=log.frame, anomaly_hook=log.event)
        # One statics model for the run: the executor's phases, the estimator and the monitor share it.
        model = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
        if monitor_factory is None and options.estimator and options.chart_monitor:
            from crhil.execution.replan import monitor_factory as chart_monitor_factory

            monitor_factory = chart_monitor_factory
        monitor = None
        if monitor_factory is not None:
            # Its events go to the run log at the loop's time (in the supervisor, into its outputs).
            def event(kind: str, message: str, **extra: Any) -> None:
                log.event(clock.now_ns(), kind, message, **extra)

            monitor = monitor_factory(plan, event, clock=clock, model=model)
        executor = Executor(
            plan, robot=robot, driver=driver, clock=clock, log=log, settings=options.settings,
            stop_event=stop, calibration=options.calibration,
            estimator_factory=(_estimator_factory(plan, options.settings.estimator_dt_s, options.tip_tracker)
                               if options.estimator else None),
            monitor=monitor, truth=truth, record_truth=None if control is None else _truth_recorder(control, log),
            progress=progress, model=model, tip_tracker=options.tip_tracker,
        )
        try:
            summary = executor.run()
        finally:
            if control is not None:
                details.update(_final_sim_details(control, driver, clock))
        log.flush()
        counters = driver.counters
        summary = replace(summary, frames_sent=int(counters.frames_sent),
                          frames_received=int(counters.frames_received),
                          frames_logged=int(log.counts.get("/can/frames", 0)),
                          extra={**summary.extra, **details})
        log.event(clock.now_ns(), "summary", summary.message, summary=summary.as_json())
    return summary, details
