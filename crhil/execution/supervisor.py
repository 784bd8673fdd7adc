"""The supervisor: the estimator, the chart monitor, replanning and the scene, off the control cycle.

The control cycle (``crhil.execution.control``) hands the supervisor a
:class:`CycleSample` at the estimator rate - the corrected feedback, the
commanded tau and the loop time - and picks up :class:`SupervisorOutput`\\ s:
the estimate, the events to record, the estimated backbone for the scene,
and trajectory splices. Every output takes effect at a stated time, the
sample's time plus the supervisor latency (a whole number of control
periods): the cycle adopts it at its first cycle at or after that time, and
a splice starts there, so it was planned from the state the active
trajectory reaches at that very moment and joins it without a jump.

Two runners, one piece of work (:class:`Supervision`):

* :class:`SynchronousSupervisor` (a simulated clock, ``--fast``) runs the
  work in the clock's own thread, at a fixed point of simulated time: half
  a control period after the sample, while the loop sleeps (so not inside
  a cycle's compute). Its outputs still wait for their effect time. What
  the run does depends on the samples alone, never on how fast the machine is.
* :class:`ThreadedSupervisor` (the wall clock) runs it in a worker thread.
  CasADi's compiled calls release the GIL, and the cycle's wait for the GIL
  is bounded by ``sys.setswitchinterval`` (set to ``SWITCH_INTERVAL_S``
  while it runs), so the worker's Python and numpy cost only delays the
  cycle by a fraction of a millisecond (measured:
  ``python -m crhil.bench.estimation``). A late estimate is only late (it
  is recorded at its sample's time all the same), but a splice that
  arrives after the cycle has passed its effect time could not join the
  trajectory smoothly: that is a failure, as is no answer at all within
  the timeout (a hung or dead worker) and an exception in the worker. The
  cycle then stops the run safe (``supervisor_failed``).

The work is pure of clocks: it learns time only from the samples.
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

from crhil.errors import CrhilError
from crhil.estimation import SensorReading
from crhil.execution.realtime import worker_thread

# Imported here, not on first use: a first import in the worker holds the
# interpreter for tens of milliseconds (module code, dataclass creation),
# and the cycle waits that long (measured: 122 ms for the first sample's
# work, which made 10 of a run's 11 overruns in its first 0.2 s).
from crhil.execution.replan import ReplanFailed
from crhil.records import foxglove
from crhil.records.topics import ESTIMATE
from crhil.trajectory import MotionState, Trajectory

SWITCH_INTERVAL_S = 1e-4
"""The interpreter's switch interval while a supervisor thread runs [s].

Python's default, 5 ms, lets a worker in pure Python hold the GIL for 5 ms
after the cycle asked for it: a 2 ms period's deadline gone. 0.1 ms bounds
that wait; the cost is more frequent switches while both threads run.
"""


@dataclass(frozen=True, slots=True, kw_only=True)
class CycleSample:
    """What the cycle hands the supervisor.

    Attributes
    ----------
    t_ns
        The cycle's loop time [ns].
    tensions_n
        (4,) [N] corrected tendon tensions.
    excursions_m
        (4,) [m] corrected tendon excursions.
    length_m
        Corrected elongation [m].
    tau_cmd
        (3,) [N, N, m] the tau commanded in this cycle.
    tip_m
        (3,) [m] the tip tracker's reading, when one arrived since the last sample.
    tip_age_s
        How long before ``t_ns`` it arrived [s].
    """

    t_ns: int
    tensions_n: np.ndarray
    excursions_m: np.ndarray
    length_m: float
    tau_cmd: np.ndarray
    tip_m: np.ndarray | None = None
    tip_age_s: float = 0.0


@dataclass(frozen=True, slots=True, kw_only=True)
class Failure:
    """Why the supervisor cannot go on: a stop reason's value and a one-line message."""

    reason: str
    message: str
    traceback: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class SupervisorOutput:
    """The supervisor's answer to one sample, in effect from ``effect_ns``.

    Attributes
    ----------
    sample_ns, effect_ns
        The sample's time and the time the output takes effect [ns].
    update
        The estimator's update (``EstimatorUpdate``), or None.
    events
        ``(kind, message, extra)`` to record.
    splice
        A trajectory that replaces the active one from ``effect_ns``, or None.
    holding
        The monitor holds the robot (a failed replan): the run does not end.
    replans
        Replans so far.
    backbone_m
        (n, 3) [m] the estimated backbone for the scene, or None.
    estimate_record, scene_entity
        The estimate's ``/estimate`` payload and the backbone's scene
        entity, built here so the cycle only queues them.
    failure
        Set when the work failed; the run must stop.
    """

    sample_ns: int
    effect_ns: int
    update: Any = None
    events: tuple[tuple[str, str, dict[str, Any]], ...] = ()
    splice: Trajectory | None = None
    holding: bool = False
    replans: int = 0
    backbone_m: np.ndarray | None = None
    estimate_record: dict[str, Any] | None = None
    scene_entity: Any = None
    failure: Failure | None = None


class Supervision:
    """One sample's work: estimator update, monitor, scene shape (no threads, no clock).

    Parameters
    ----------
    model
        The statics model (for the scene's backbone).
    estimator
        ``update(reading, dtau) -> EstimatorUpdate``, or None.
    monitor
        ``on_estimate(t_s, update, state) -> Trajectory | None``, or None. Its
        events are collected into the outputs (``events_to(sink)`` if it has it).
    trajectory, trajectory_start_ns
        The active trajectory and when it started (loop time [ns]).
    tau_cmd
        (3,) [N, N, m] the commanded tau when the estimator was started.
    t0_ns
        The run's start (the monitor's times are relative to it) [ns].
    latency_ns
        From a sample to its output's effect [ns].
    scene_period_ns
        Period of the estimated backbone [ns].
    """

    def __init__(self, *, model: Any, estimator: Any, monitor: Any, trajectory: Trajectory,
                 trajectory_start_ns: int, tau_cmd: np.ndarray, t0_ns: int, latency_ns: int,
                 scene_period_ns: int) -> None:
        self.model = model
        self.estimator = estimator
        self.monitor = monitor
        self.latency_ns = int(latency_ns)
        self.scene_period_ns = int(scene_period_ns)
        self._t0_ns = int(t0_ns)
        self._tau_cmd = np.asarray(tau_cmd, dtype=float)
        # The trajectories the cycle follows, as the supervisor issued them:
        # (start_ns, trajectory), in start order. The cycle adopts every
        # splice at its effect time or stops the run, so this is its timeline.
        self._timeline: list[tuple[int, Trajectory]] = [(int(trajectory_start_ns), trajectory)]
        self._last_scene_ns = -(10**18)
        self._events: list[tuple[str, str, dict[str, Any]]] = []
        sink = getattr(monitor, "events_to", None)
        if sink is not None:
            sink(self._collect)

    def _collect(self, kind: str, message: str, **extra: Any) -> None:
        self._events.append((kind, message, extra))

    def state_at(self, t_ns: int) -> MotionState:
        """The setpoint state the cycle sends at ``t_ns`` (the latest trajectory started by then)."""
        start_ns, traj = self._timeline[0]
        for s, tr in self._timeline:
            if s <= t_ns:
                start_ns, traj = s, tr
        setpoint = traj.at_time(min(max(t_ns - start_ns, 0) / 1e9, traj.duration_s))
        return MotionState(position=np.asarray(setpoint.tau, dtype=float),
                           velocity=np.asarray(setpoint.velocity, dtype=float),
                           acceleration=np.asarray(setpoint.acceleration, dtype=float))

    def process(self, sample: CycleSample) -> SupervisorOutput:
        """The work for one sample; faults become a ``failure``, never an exception."""
        effect_ns = sample.t_ns + self.latency_ns
        self._events = []
        try:
            return self._process(sample, effect_ns)
        except ReplanFailed as exc:
            return SupervisorOutput(sample_ns=sample.t_ns, effect_ns=effect_ns, events=tuple(self._events),
                                    failure=Failure(reason=exc.reason, message=str(exc)))
        except Exception as exc:  # noqa: BLE001 — any fault of the worker stops the run safe
            return SupervisorOutput(
                sample_ns=sample.t_ns, effect_ns=effect_ns, events=tuple(self._events),
                failure=Failure(reason="supervisor_failed",
                                message=f"supervisor failed: {type(exc).__name__}: {exc}",
                                traceback="".join(traceback.format_exception(type(exc), exc, exc.__traceback__))))

    def _status(self, sample: CycleSample, effect_ns: int, **fields: Any) -> SupervisorOutput:
        return SupervisorOutput(sample_ns=sample.t_ns, effect_ns=effect_ns, events=tuple(self._events),
                                holding=bool(getattr(self.monitor, "holding", False)),
                                replans=int(getattr(self.monitor, "replans", 0)), **fields)

    def _process(self, sample: CycleSample, effect_ns: int) -> SupervisorOutput:
        finite = (np.all(np.isfinite(sample.tensions_n)) and np.all(np.isfinite(sample.excursions_m))
                  and math.isfinite(sample.length_m))
        if self.estimator is None or not finite:
            return self._status(sample, effect_ns)
        tau_cmd = np.asarray(sample.tau_cmd, dtype=float)
        dtau = tau_cmd - self._tau_cmd
        self._tau_cmd = tau_cmd
        update = self.estimator.update(SensorReading(tension_n=sample.tensions_n, excursion_m=sample.excursions_m,
                                                     length_m=sample.length_m, tip_position_m=sample.tip_m,
                                                     tip_age_s=sample.tip_age_s), dtau)
        if getattr(update, "relocalized", False):
            self._collect("relocalized", "estimator moved to another branch", lam=np.asarray(update.lam).tolist())
        for name in getattr(update, "newly_flagged", ()):
            self._collect("sensor_flagged", f"sensor {name} flagged and no longer trusted")
        for name in getattr(update, "withdrawn", ()):
            self._collect("sensor_unflagged", f"sensor {name} trusted again: its opposite tendon's encoder was "
                          "flagged with it, which is the model's error, not two faults")
        splice: Trajectory | None = None
        if self.monitor is not None:
            t_s = (sample.t_ns - self._t0_ns) / 1e9
            splice = self.monitor.on_estimate(t_s, update, self.state_at(effect_ns))
            if splice is not None:
                self._timeline = [*[e for e in self._timeline if e[0] < effect_ns], (effect_ns, splice)]
        backbone = entity = None
        if sample.t_ns - self._last_scene_ns >= self.scene_period_ns:
            self._last_scene_ns = sample.t_ns
            try:
                backbone = np.asarray(self.model.shape(np.asarray(update.lam), np.asarray(update.tau)).positions_m)
            except CrhilError:
                backbone = None
            if backbone is not None:
                entity = foxglove.backbone_entity(backbone, t_ns=sample.t_ns, entity_id="estimate",
                                                  rgba=(0.1, 0.4, 1.0, 1.0))
        return self._status(sample, effect_ns, update=update, splice=splice, backbone_m=backbone,
                            estimate_record=ESTIMATE.payload(update), scene_entity=entity)


class SynchronousSupervisor:
    """Runs the work on the simulated clock, half a control period after each sample (deterministic).

    Parameters
    ----------
    work
        The work.
    clock
        A ``SimulatedClock``: the work is its periodic callback, run while the loop sleeps.
    period_ns
        The control period [ns].
    """

    def __init__(self, work: Supervision, *, clock: Any, period_ns: int) -> None:
        self.work = work
        self._clock = clock
        self._inbox: list[CycleSample] = []
        self._pending: list[SupervisorOutput] = []
        self._handle = clock.every(int(period_ns), self._run, first_ns=clock.now_ns() + int(period_ns) // 2)

    def _run(self, _t_ns: int) -> None:
        inbox, self._inbox = self._inbox, []
        for sample in inbox:
            self._pending.append(self.work.process(sample))

    def submit(self, sample: CycleSample) -> None:
        self._inbox.append(sample)

    def due(self, now_ns: int) -> tuple[list[SupervisorOutput], Failure | None]:
        """Outputs in effect by ``now_ns`` (in sample order) and a failure, if any.

        A failure is reported as soon as it is known, without waiting for its effect time.
        """
        ready = [o for o in self._pending if o.effect_ns <= now_ns or o.failure is not None]
        self._pending = [o for o in self._pending if o not in ready]
        failure = next((o.failure for o in ready if o.failure is not None), None)
        return ready, failure

    def settled(self, t_ns: int) -> bool:
        """Every output of a sample taken at or before ``t_ns`` has been handed out."""
        return not any(o.sample_ns <= t_ns for o in self._pending) and not any(
            s.t_ns <= t_ns for s in self._inbox)

    def close(self) -> None:
        self._clock.cancel(self._handle)
        self._inbox, self._pending = [], []

    def __enter__(self) -> SynchronousSupervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ThreadedSupervisor:
    """Runs the work in a worker thread: for the wall clock.

    ``due(now_ns)`` reports a failure when the worker raised, when a splice
    arrives after the cycle has passed its effect time, or when a sample
    has had no answer for ``timeout_ns`` (a slow, hung or dead worker); the
    worker is never waited for.

    Parameters
    ----------
    work
        The work.
    timeout_ns
        Longest wait for the answer to a sample [ns] (None: the work's latency).
    """

    def __init__(self, work: Supervision, *, timeout_ns: int | None = None,
                 name: str = "crhil-supervisor") -> None:
        self.work = work
        self.timeout_ns = max(int(timeout_ns if timeout_ns is not None else work.latency_ns), work.latency_ns)
        self._previous_now_ns: int | None = None
        self._inbox: queue.SimpleQueue[CycleSample | threading.Event | None] = queue.SimpleQueue()
        self._outbox: queue.SimpleQueue[SupervisorOutput] = queue.SimpleQueue()
        self._outstanding: list[int] = []  # sample times submitted, output not yet received
        self._pending: list[SupervisorOutput] = []
        self._closed = threading.Event()
        self._previous_switch = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        worker_thread()
        while True:
            sample = self._inbox.get()
            if sample is None or self._closed.is_set():
                return
            if isinstance(sample, threading.Event):
                sample.set()
                continue
            self._outbox.put(self.work.process(sample))

    def submit(self, sample: CycleSample) -> None:
        self._outstanding.append(sample.t_ns)
        self._inbox.put(sample)

    def wait_answered(self, timeout_s: float) -> bool:
        """Block until the worker has answered every sample submitted so far (replays, tests)."""
        marker = threading.Event()
        self._inbox.put(marker)
        return marker.wait(timeout_s)

    def due(self, now_ns: int) -> tuple[list[SupervisorOutput], Failure | None]:
        previous_ns, self._previous_now_ns = self._previous_now_ns, now_ns
        failure: Failure | None = None
        while True:
            try:
                out = self._outbox.get_nowait()
            except queue.Empty:
                break
            self._outstanding.remove(out.sample_ns)
            if (out.splice is not None and previous_ns is not None and previous_ns >= out.effect_ns
                    and failure is None and out.failure is None):
                # The cycle already sent the old trajectory at or after the splice's start.
                failure = Failure(reason="supervisor_failed", message=(
                    f"supervisor failed: a trajectory splice arrived {(now_ns - out.effect_ns) / 1e6:.0f} ms after "
                    f"its effect time ({self.work.latency_ns / 1e6:.0f} ms after its sample): the worker is too slow"))
            self._pending.append(out)
        ready = [o for o in self._pending if o.effect_ns <= now_ns or o.failure is not None]
        self._pending = [o for o in self._pending if o not in ready]
        failure = failure or next((o.failure for o in ready if o.failure is not None), None)
        if failure is None and self._outstanding:
            waited_ns = now_ns - self._outstanding[0]
            if waited_ns > self.timeout_ns:
                failure = Failure(reason="supervisor_failed", message=(
                    f"supervisor failed: no estimate for {waited_ns / 1e6:.0f} ms (timeout "
                    f"{self.timeout_ns / 1e6:.0f} ms): the worker is slow or hung"))
        return ready, failure

    def settled(self, t_ns: int) -> bool:
        return not any(t <= t_ns for t in self._outstanding) and not any(o.sample_ns <= t_ns for o in self._pending)

    def close(self, timeout_s: float = 0.2) -> None:
        """Stop the worker; a hung one is left behind (a daemon), never waited for long.

        Samples it has not started are dropped.
        """
        self._closed.set()
        self._inbox.put(None)
        self._thread.join(timeout_s)
        sys.setswitchinterval(self._previous_switch)

    def __enter__(self) -> ThreadedSupervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


SupervisorRunner = SynchronousSupervisor | ThreadedSupervisor


def make_supervisor(work: Supervision, *, clock: Any, period_ns: int, timeout_ns: int | None = None) -> SupervisorRunner:
    """The runner for ``clock``: on a ``SimulatedClock`` the work runs at fixed points of
    simulated time; on any other clock (the wall) in a worker thread."""
    if clock.simulated:
        return SynchronousSupervisor(work, clock=clock, period_ns=period_ns)
    return ThreadedSupervisor(work, timeout_ns=timeout_ns)

