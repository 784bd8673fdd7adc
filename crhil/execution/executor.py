"""Run a plan on the drives: go to the plan's start, verify it, execute, stop safely.

Phases (``crhil.execution.phases``): prepare, connect, enable, approach,
verify, execute, then settle: hold the goal and judge the final tip,
completed only within ``goal_tip_tolerance_mm``, else the goal was missed
(the honest end, below). During execute the estimator, chart monitor and
replanner run beside the cycle in the supervisor
(``crhil.execution.supervisor``), whose estimates and splices take effect
a stated latency after the cycle sample they answer.

Every run ends the same way, whatever ended it (the goal reached or missed,
a fault, a silent node, a limit breach, a non-finite reading, SIGINT,
SIGTERM or SIGHUP, a failed or silent supervisor, any exception): once the
drives were enabled, a ramp-down from the current setpoint state to zero
tension (length held) within the robot's rate limits, with heartbeat
STOPPING and feedback logged; then DISABLE, the log's ``end`` event with
its reason, and its footer. A stop requested before the drives are enabled
ends the run without enabling them.
Feedback is trusted only once every node has reported since ENABLE.

The honest end: what decides ``completed``
    simulation   the emulator's ground truth (the tip error within the
                 tolerance). What the estimate alone would have said is
                 recorded beside it (``completed_by_estimate``), so that a
                 benchmark can count the runs a rig would have called a
                 success while the truth was out of tolerance.
    rig          the estimate: its tip error plus 3 sigma (the tip's largest
                 1-sigma semi-axis, in the estimated world with theta's
                 covariance when the world is estimated) within the
                 tolerance, and the last readings explained by it
                 (``estimate_explains_readings``: an estimate the excursions
                 refuse - another branch, a world beyond its covariance -
                 backs nothing, however small its sigma). An estimate that
                 cannot be sure is a missed goal (exit 7), even if its mean
                 is within.
    rig, no estimator
                 nothing observes the tip: the run is judged by the model at
                 the measured tau, which assumes the plan's world, and the
                 summary says so (``final_tip_error_source``,
                 ``completed_by_estimate`` None). ``--no-estimator`` is how an
                 operator asks for that; the message names it.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.clock import Clock
from crhil.errors import (
    ConfigError,
    CrhilError,
    DriverError,
    DriverTimeoutError,
    ForeignFrameError,
    LimitError,
    PlanFileError,
    RecordFileError,
)
from crhil.execution.control import ActiveTrajectory, ControlCycle, CycleStop
from crhil.execution.following import DEFAULT_FOLLOWING, FollowingErrorLimits
from crhil.execution.loop import FixedRateLoop, Tick
from crhil.execution.phases import RunPhases
from crhil.execution.plan_view import ExecutionPlan
from crhil.execution.stops import EXIT_CODES, RunStop, StopReason, StopRequest, requested_stop
from crhil.execution.supervisor import (
    CycleSample,
    Supervision,
    SupervisorOutput,
    SupervisorRunner,
    make_supervisor,
)
from crhil.execution.tip_estimate import TipEstimate, estimate_tip
from crhil.model import RobotParameters, StaticsModel
from crhil.model.stability import Check
from crhil.records.run_log import RunLogWriter
from crhil.records.topics import ESTIMATE
from crhil.trajectory import MotionState, Trajectory, plan_trajectory

# How a run ends lives in ``crhil.execution.stops``; named here too, where callers have found it.
__all__ = ["DEFAULT_RATE_HZ", "DISABLE_TIMEOUT_S", "EXIT_CODES", "ExecutionSettings", "ExecutionSummary", "Executor",
           "StopReason", "StopRequest"]

DEFAULT_RATE_HZ = 500.0
# How long the safe end resends DISABLE until no drive reports ENABLED: a
# drive answers within a cycle, and the emulator's transport delay (at most
# 1 s each way, RIG.toml's cap) makes a round trip of up to 2 s.
DISABLE_TIMEOUT_S = 2.5


@dataclass(frozen=True, slots=True, kw_only=True)
class ExecutionSettings:
    """Tuning of ``execute`` (defaults documented in README.md).

    Attributes
    ----------
    rate_hz
        Control rate (setpoints, heartbeat, feedback read).
    connect_timeout_s
        How long every drive has to answer before anything moves.
    start_tension_tolerance_n, start_length_tolerance_m, start_excursion_tolerance_m
        How close the measured state must be to the plan's start. The
        excursion tolerance allows for a world that differs from the plan's
        by millimetres (the estimator and replanner deal with that); the
        branch itself is checked against the other equilibria at the start's
        tau, which differ by several millimetres (8 mm in scenario 1).
    settle_s
        Hold time at the start (before verifying) and at the goal.
    goal_tip_tolerance_mm
        The run counts as having reached the goal when the final tip is this close.
    scene_period_s
        Period of the backbone scene in the run log.
    progress_period_s
        Period of progress reports.
    estimator_rate_hz
        Rate of the supervisor's samples (estimator, chart monitor) [Hz]; the
        estimator runs every ``estimator_every`` control cycles, the nearest
        whole number, and is told its period (0: no estimator).
    supervisor_latency_s
        From a cycle sample to the time its estimate and any trajectory
        splice take effect [s], rounded up to whole control periods. The
        same on a simulated clock (where the supervisor's work runs at fixed
        points of simulated time) and on the wall clock (where it runs in a
        worker thread, and a splice that misses its effect time stops the
        run: ``supervisor_failed``). It covers one local replan
        (``ReplanSettings.wall_time_cap_s``, 0.1 s) and an update.
    supervisor_timeout_s
        Wall clock: the longest the cycle waits for any answer from the
        supervisor [s] (25 estimator periods at 50 Hz) before it stops the
        run (``supervisor_failed``). An estimate may come late; a splice
        may not (it must arrive before the cycle reaches its effect time).
    following_tension_window_n, following_length_window_m, following_time_s
        The following-error window: a measured tension or length outside
        its window around the command for longer than the time stops the
        run (``following_error``, exit 3). Defaults and their reasons in
        ``crhil.execution.following``.
    """

    rate_hz: float = DEFAULT_RATE_HZ
    connect_timeout_s: float = 1.0
    start_tension_tolerance_n: float = 1.0
    start_length_tolerance_m: float = 0.3e-3
    start_excursion_tolerance_m: float = 1.5e-3
    settle_s: float = 0.3
    goal_tip_tolerance_mm: float = 1.0
    scene_period_s: float = 0.1
    progress_period_s: float = 0.5
    estimator_rate_hz: float = 50.0
    supervisor_latency_s: float = 0.15
    supervisor_timeout_s: float = 0.5
    following_tension_window_n: float = DEFAULT_FOLLOWING.tension_window_n
    following_length_window_m: float = DEFAULT_FOLLOWING.length_window_m
    following_time_s: float = DEFAULT_FOLLOWING.time_s

    @property
    def following(self) -> FollowingErrorLimits:
        """The following-error window (a robot file's ``[following_error]`` table sets it)."""
        return FollowingErrorLimits(tension_window_n=self.following_tension_window_n,
                                    length_window_m=self.following_length_window_m,
                                    time_s=self.following_time_s)

    @property
    def estimator_every(self) -> int:
        """Control cycles per supervisor sample (0: no estimator)."""
        if not self.estimator_rate_hz > 0:
            return 0
        return max(1, round(self.rate_hz / self.estimator_rate_hz))

    @property
    def estimator_dt_s(self) -> float:
        """The estimator's update period [s]: ``estimator_every`` control periods."""
        return self.estimator_every / self.rate_hz

    @property
    def supervisor_latency_cycles(self) -> int:
        """``supervisor_latency_s`` in whole control periods (at least one)."""
        return max(1, math.ceil(self.supervisor_latency_s * self.rate_hz - 1e-9))


@dataclass(frozen=True, slots=True)
class ExecutionSummary:
    """What a run did; ``as_json`` is what ``crhil execute --json`` prints."""

    reason: StopReason
    message: str
    completed: bool
    final_tip_error_mm: float | None
    final_tip_error_source: str
    duration_s: float
    cycles: int
    overruns: int
    loop: dict[str, Any]
    max_tension_n: float
    limit_violations: int
    frames_sent: int
    frames_received: int
    frames_logged: int
    replans: int
    log_path: str
    extra: dict[str, Any] = field(default_factory=dict)
    final_tip_error_estimated_mm: float | None = None
    final_tip_error_estimated_sigma_mm: float | None = None
    completed_by_estimate: bool | None = None
    estimate_explains_readings: bool | None = None

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.reason]

    def as_json(self) -> dict[str, Any]:
        return {
            "completed": self.completed,
            "reason": self.reason.value,
            "message": self.message,
            "exit_code": self.exit_code,
            "final_tip_error_mm": self.final_tip_error_mm,
            "final_tip_error_source": self.final_tip_error_source,
            # What a rig can know (None without an estimator): the estimate's
            # tip error, its 1-sigma, and its verdict (error + 3 sigma within
            # the tolerance), beside the truth in simulation.
            "final_tip_error_estimated_mm": self.final_tip_error_estimated_mm,
            "final_tip_error_estimated_sigma_mm": self.final_tip_error_estimated_sigma_mm,
            "completed_by_estimate": self.completed_by_estimate,
            "estimate_explains_readings": self.estimate_explains_readings,
            "duration_s": self.duration_s,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "overrun_rate": self.loop.get("overrun_rate", 0.0),
            "cycle_us_p50": self.loop.get("cycle_us_p50"),
            "cycle_us_p99": self.loop.get("cycle_us_p99"),
            "cycle_cpu_us_p99": self.loop.get("cycle_cpu_us_p99"),
            # The period as the drives see it (start to start, on the loop's clock).
            "control_rate_hz": self.loop.get("control_rate_hz"),
            "worst_period_us": self.loop.get("worst_period_us"),
            "period_jitter_us_p99": self.loop.get("period_jitter_us_p99"),
            "max_tension_n": self.max_tension_n,
            "limit_violations": self.limit_violations,
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "frames_logged": self.frames_logged,
            "replans": self.replans,
            "log": self.log_path,
            **self.extra,
        }


class Executor(RunPhases):
    """Runs a plan's phases on the drives, with the estimator and the run log, and ends every run safely.

    Parameters
    ----------
    plan
        What to run.
    robot
        The configured robot (limits); must match the plan's.
    driver
        A ``firmware_interface.HostDriver`` (anything with its methods).
    clock
        The loop's clock (the driver's).
    log
        The run log (the driver's frame hook should already feed it).
    stop_event
        Set it to end the run safely (a ``StopRequest`` also says which
        signal asked; a plain event counts as SIGINT).
    calibration
        Optional object with ``setpoints_to_drive`` and ``correct_feedback``.
    estimator_factory
        Optional ``(model, start_lam, start_tau) -> estimator``; the
        estimator's ``update(reading, dtau)`` runs in the supervisor every
        ``estimator_every`` cycles, so it must be made for updates
        ``settings.estimator_dt_s`` apart.
    monitor
        Optional chart monitor / replanner with ``on_estimate(t_s, update, setpoint) -> Trajectory | None``.
    truth
        Optional ``() -> tip_position_m`` (the emulator's ground truth) for the
        final tip error in simulation.
    record_truth
        Optional ``(log_time_ns) -> bool | None``, called at the scene period
        to record the emulator's truth; False: nothing to take, ask again
        next cycle.
    model
        The plan's statics model (None: built here from the plan); the
        estimator and the monitor are handed the same one.
    progress
        Optional ``(phase, fraction, text) -> None``.
    check
        Where the robot can be: every waypoint must pass it before the drives
        are enabled, and only an equilibrium it accepts can be "another
        branch" the robot is on at the start. None: the energy check (a
        minimum of the energy; a rod does not stay on a saddle, whatever
        the plan's stability mode).
    """

    def __init__(
        self,
        plan: ExecutionPlan,
        *,
        robot: RobotParameters,
        driver: Any,
        clock: Clock,
        log: RunLogWriter,
        settings: ExecutionSettings | None = None,
        stop_event: threading.Event | None = None,
        calibration: Any = None,
        estimator_factory: Callable[[StaticsModel, np.ndarray, np.ndarray], Any] | None = None,
        monitor: Any = None,
        truth: Callable[[], np.ndarray] | None = None,
        record_truth: Callable[[int], bool | None] | None = None,
        progress: Callable[[str, float, str], None] | None = None,
        check: Check | None = None,
        model: StaticsModel | None = None,
        tip_tracker: Any = None,
    ) -> None:
        self.plan = plan
        self.check = Check() if check is None else check
        self.robot = robot
        self.driver = driver
        self.clock = clock
        self.log = log
        self.settings = settings or ExecutionSettings()
        self.stop_event = stop_event or threading.Event()
        self.calibration = calibration
        self.estimator_factory = estimator_factory
        self.monitor = monitor
        self.truth = truth
        self.record_truth = record_truth
        self.progress = progress
        self.model = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps) if model is None else model
        # On a simulated clock (a shared machine, no real-time class) the wall figure counts other
        # processes' time slices: the cycle's CPU time is measured beside it.
        self._loop = FixedRateLoop(clock, self.settings.rate_hz, on_timing=self._on_timing,
                                   cpu_time=clock.simulated)
        self._cycle = ControlCycle(driver=driver, robot=robot, clock=clock, log=log, calibration=calibration,
                                   start=MotionState.at_rest(np.asarray(plan.taus[0], dtype=float)),
                                   following=self.settings.following, tip_tracker=tip_tracker)
        self._replans = 0
        self._estimator: Any = None
        self._prepared_estimator: Any = None  # built by prepare, at the plan's start
        self._estimate_lam: np.ndarray | None = None
        self._estimate_tau: np.ndarray | None = None
        self._estimate_covariance: np.ndarray | None = None
        self._estimate_world: Any = None
        self._start_estimate: tuple[np.ndarray, np.ndarray] | None = None  # where the robot is, if not at the start
        self._tip_estimate_cache: TipEstimate | None = None
        self._last_scene_ns = -(10**18)
        self._last_progress = -1e9
        self._finished_phase: str | None = None
        self._t0_ns = clock.now_ns()
        self._enabled = False
        self._enable_ns: int | None = None
        self._events_seen: set[str] = set()
        # What went wrong in the safe end (the summary's fields of the same names).
        self.end_failures: dict[str, Any] = {"ramp_failed": None, "drives_not_disabled": []}

    # -- helpers ---------------------------------------------------------------
    def _on_timing(self, tick: Tick, compute_us: float, overrun: bool) -> None:
        self.log.write("/loop/timing", tick.now_ns, {
            "cycle": tick.cycle, "compute_us": compute_us,
            "lateness_us": (tick.now_ns - tick.deadline_ns) / 1e3, "overrun": overrun,
        })
        self.log.flush()

    def _report(self, phase: str, fraction: float, text: str | Callable[[], str]) -> None:
        """Report progress at most every ``progress_period_s`` (and 100 % once per phase).

        ``text`` may be a callable, formatted only when a line is reported:
        the control cycle calls this every period and reports twice a second.
        """
        if self.progress is None:
            return
        now = time.monotonic()
        # The 100 % line once per phase (the end can wait for the supervisor's
        # last answers); a phase that goes on after it (a replan) reports again.
        if fraction >= 1.0:
            if self._finished_phase == phase:
                return
            self._finished_phase = phase
        else:
            if self._finished_phase == phase:
                self._finished_phase = None
            if now - self._last_progress < self.settings.progress_period_s:
                return
        self._last_progress = now
        self.progress(phase, fraction, text if isinstance(text, str) else text())

    def _follow(self, trajectory: Trajectory, phase: str, *, hold_s: float = 0.0,
                track: bool = False) -> None:
        """Send ``trajectory`` at the control rate, then hold its end for ``hold_s``.

        With ``track``, the supervisor runs beside the cycle: every
        ``estimator_every`` cycles the cycle hands it a sample, and adopts
        its outputs (estimates, events, splices, holding) at their effect
        time. The run does not end while the monitor holds, nor before the
        supervisor has answered every sample taken up to the end.
        """
        active = ActiveTrajectory(trajectory, self.clock.now_ns())
        total = trajectory.duration_s + hold_s
        supervisor = self._start_supervisor(active) if track else None
        every = self.settings.estimator_every
        holding = [False]
        # The first cycle at which time and the monitor said "done": the end
        # waits for the answers to every sample taken until then.
        finished_ns: list[int | None] = [None]

        cycle = self._cycle

        def step(tick: Tick) -> bool:
            self._check_stop()
            tensions, excursions, length = cycle.read()
            if supervisor is not None:
                self._adopt(supervisor, tick.now_ns, active, holding)
            setpoint = cycle.follow(active, tick.now_ns)
            t_s = active.elapsed_s(tick.now_ns)
            if supervisor is not None and every > 0 and tick.cycle % every == 0 and finished_ns[0] is None:
                tip, tip_age_s, tip_event = cycle.fresh_tip()
                if tip_event is not None:
                    self._event(*tip_event)
                supervisor.submit(CycleSample(t_ns=tick.now_ns, tensions_n=tensions, excursions_m=excursions,
                                              length_m=length, tau_cmd=np.asarray(setpoint.tau, dtype=float),
                                              tip_m=tip, tip_age_s=tip_age_s))
            done = t_s >= active.trajectory.duration_s + hold_s and not holding[0]
            if supervisor is not None:
                if not done:
                    finished_ns[0] = None
                else:
                    finished = tick.now_ns if finished_ns[0] is None else finished_ns[0]
                    finished_ns[0] = finished
                    done = supervisor.settled(finished)
            if self.progress is not None:
                self._report(phase, min(1.0, t_s / total) if total > 0 else 1.0,
                             lambda: f"t {t_s:6.2f}/{total:.2f} s  tau ({setpoint.tau[0]:+6.2f} N, "
                                     f"{setpoint.tau[1]:+6.2f} N, {setpoint.tau[2] * 1e3:6.2f} mm)")
            return not done

        def after(tick: Tick) -> None:
            # The simulation's ground truth is not the cycle's work: recorded outside its measured compute.
            self._scene(tick.now_ns)

        try:
            self._loop.run(step, after=after)
        finally:
            if supervisor is not None:
                supervisor.close()

    # -- the supervisor -----------------------------------------------------------
    def _start_supervisor(self, active: ActiveTrajectory) -> SupervisorRunner | None:
        """The estimator (the one prepare built at the plan's start) and the monitor, beside the cycle."""
        if self.estimator_factory is None or self.settings.estimator_every <= 0:
            return None
        if self._start_estimate is None and self._prepared_estimator is not None:
            self._estimator = self._prepared_estimator
        else:
            # The robot is elsewhere than the plan's start: the estimator starts where it is.
            start_lam, start_tau = ((np.asarray(self.plan.lams[0]), np.asarray(self.plan.taus[0], dtype=float))
                                    if self._start_estimate is None else self._start_estimate)
            self._estimator = self.estimator_factory(self.model, start_lam, start_tau)
        work = Supervision(
            model=self.model, estimator=self._estimator, monitor=self.monitor, trajectory=active.trajectory,
            trajectory_start_ns=active.start_ns, tau_cmd=np.asarray(self.plan.taus[0], dtype=float), t0_ns=self._t0_ns,
            latency_ns=self.settings.supervisor_latency_cycles * self._loop.period_ns,
            scene_period_ns=int(self.settings.scene_period_s * 1e9),
        )
        # A simulated clock runs the work at fixed points of its time: the
        # same run on any machine. The wall clock runs it in a worker.
        return make_supervisor(work, clock=self.clock, period_ns=self._loop.period_ns,
                               timeout_ns=int(self.settings.supervisor_timeout_s * 1e9))

    def _adopt(self, supervisor: SupervisorRunner, now_ns: int, active: ActiveTrajectory,
               holding: list[bool]) -> None:
        """Take the supervisor's outputs in effect by ``now_ns``; its failure stops the run."""
        outputs, failure = supervisor.due(now_ns)
        for out in outputs:
            self._take(out, active, holding)
        if failure is not None:
            if failure.traceback:
                self._event("supervisor_failed", failure.message, traceback=failure.traceback)
            raise RunStop(StopReason(failure.reason), failure.message)

    def _take(self, out: SupervisorOutput, active: ActiveTrajectory, holding: list[bool]) -> None:
        update = out.update
        if update is not None:
            self._estimate_lam, self._estimate_tau = np.asarray(update.lam), np.asarray(update.tau)
            self._estimate_covariance = np.asarray(update.covariance)
            self._estimate_world = getattr(update, "world", None)
            self._tip_estimate_cache = None
            # Stamped with the sample's time: the estimate is of that moment.
            self.log.write("/estimate", out.sample_ns,
                           out.estimate_record if out.estimate_record is not None else ESTIMATE.payload(update))
        for kind, message, extra in out.events:
            self._event(kind, message, **extra)
        if out.scene_entity is not None:
            self.log.backbone(out.sample_ns, [out.scene_entity])
        if out.failure is not None:
            return
        if out.splice is not None:
            active.splice(out.splice, out.effect_ns)
        holding[0] = out.holding
        self._replans = max(self._replans, out.replans)

    def _scene(self, t_ns: int) -> None:
        """The emulator's truth at the scene period (the estimated backbone is the supervisor's).

        A recorder that could not sample this cycle (it returns False: the
        emulator was busy) is asked again next cycle.
        """
        if t_ns - self._last_scene_ns < self.settings.scene_period_s * 1e9:
            return
        if self.record_truth is not None and self.record_truth(t_ns) is False:
            return
        self._last_scene_ns = t_ns

    def _final_tip_error_mm(self) -> tuple[float | None, str]:
        """The tip error the run is judged by [mm], and where it comes from (the honest end)."""
        goal_tip = np.asarray(self.plan.tips[-1], dtype=float)
        if self.truth is not None:
            return float(np.linalg.norm(self.truth() - goal_tip) * 1e3), "emulator ground truth"
        estimate = self._tip_estimate()
        if estimate is not None:
            return estimate.error_to_m(goal_tip) * 1e3, "estimate"
        tau = np.clip(self._measured_tau(), self.robot.tau_lower, self.robot.tau_upper)
        eq = self.model.solve(tau, self.plan.lams[-1])
        what = ("model at the measured tau (no estimator: the tip is not observed, the plan's world is assumed)"
                if self.estimator_factory is None else "model at the measured tau (the estimator gave no estimate)")
        if not eq.converged:
            return None, "model (did not converge)"
        return float(np.linalg.norm(eq.tip_position_m - goal_tip) * 1e3), what

    def _tip_estimate(self) -> TipEstimate | None:
        """The estimator's final tip and its covariance, or None (no estimator, or no estimate yet)."""
        if self._estimate_lam is None or self._estimate_tau is None or self._estimate_covariance is None:
            return None
        if self._tip_estimate_cache is None:
            joint = getattr(self._estimator, "tip", None)
            world = self._estimate_world
            found = joint() if joint is not None and world is not None else None
            if found is not None:
                # In the estimated world, with what is not known of it (theta's covariance) in the sigma.
                self._tip_estimate_cache = TipEstimate(tip_m=found[0], covariance_m2=found[1])
            else:
                self._tip_estimate_cache = estimate_tip(self.model, self._estimate_lam, self._estimate_tau,
                                                        self._estimate_covariance)
        return self._tip_estimate_cache

    def _readings_explained(self) -> bool:
        """Whether the estimate explains the last readings: a 3-sigma bound of an estimate the
        readings refuse (a branch it is not on, a world beyond its covariance) backs nothing."""
        explained = getattr(self._estimator, "explains_readings", None)
        return True if explained is None else bool(explained())

    def _estimated_end(self) -> tuple[float | None, float | None, bool | None]:
        """(estimated tip error [mm], its 1-sigma [mm], the estimate's verdict), None without an estimate.

        The verdict is the rig's rule: the error plus 3 sigma within the
        goal tolerance.
        """
        estimate = self._tip_estimate()
        if estimate is None:
            return None, None, None
        error_mm = estimate.error_to_m(self.plan.tips[-1]) * 1e3
        sigma_mm = estimate.sigma_m * 1e3
        if not (math.isfinite(error_mm) and math.isfinite(sigma_mm)):
            return None, None, False
        return (error_mm, sigma_mm,
                error_mm + 3.0 * sigma_mm <= self.settings.goal_tip_tolerance_mm and self._readings_explained())

    def _judge_goal(self, tip_error: float | None, source: str) -> tuple[StopReason, str]:
        """Completed or missed (see "The honest end" in the module docstring)."""
        tolerance = self.settings.goal_tip_tolerance_mm
        estimated, sigma, by_estimate = self._estimated_end()
        if self.truth is None and by_estimate is not None:
            # A rig: the estimate's 3-sigma bound decides, not its mean.
            if estimated is None or sigma is None:
                return StopReason.GOAL_MISSED, "plan executed but the estimate of the final tip is not finite"
            bound = estimated + 3.0 * sigma
            if not self._readings_explained():
                return StopReason.GOAL_MISSED, (
                    f"plan executed but the estimate cannot confirm the goal: it puts the tip {estimated:.2f} mm "
                    "from it, but the last readings refuse the estimate (another branch, or a world beyond its "
                    "covariance)")
            if not by_estimate:
                return StopReason.GOAL_MISSED, (
                    f"plan executed but the estimate cannot confirm the goal: tip {estimated:.2f} mm from it "
                    f"+ 3 x {sigma:.2f} mm (1 sigma) = {bound:.2f} mm > the {tolerance:g} mm tolerance (estimate)")
            return StopReason.COMPLETED, (
                f"plan executed; the tip ended {estimated:.3f} mm from the goal, within {bound:.3f} mm at 3 sigma "
                "(estimate)")
        if tip_error is None:
            return StopReason.GOAL_MISSED, f"plan executed but the final tip is unknown ({source})"
        if tip_error > tolerance:
            return StopReason.GOAL_MISSED, (
                f"plan executed but the tip ended {tip_error:.2f} mm from the goal, {tip_error - tolerance:.2f} mm "
                f"beyond the {tolerance:g} mm tolerance ({source})")
        return StopReason.COMPLETED, f"plan executed; the tip ended {tip_error:.3f} mm from the goal ({source})"

    def _classify(self, exc: BaseException) -> tuple[StopReason, str]:
        """What an exception inside the run is, as a reason and a one-line message."""
        where = "" if self._enabled else "before moving: "
        if isinstance(exc, KeyboardInterrupt):
            return StopReason.INTERRUPTED, "interrupted (SIGINT)"
        if isinstance(exc, DriverTimeoutError):
            return StopReason.NODE_SILENT, f"{where}{exc}"
        if isinstance(exc, ForeignFrameError):
            return StopReason.FOREIGN_FRAME, f"{where}{exc}"
        if isinstance(exc, DriverError):
            return StopReason.DRIVER_FAULT, f"{where}{exc}"
        if isinstance(exc, LimitError):
            return StopReason.LIMIT, f"{where}{exc}"
        if isinstance(exc, (ConfigError, PlanFileError, RecordFileError)):
            return StopReason.BAD_INPUT, f"{where}{exc}"
        if isinstance(exc, CrhilError):
            return StopReason.ERROR, f"{where}{exc}"
        return StopReason.ERROR, f"{where}internal error: {type(exc).__name__}: {exc} (traceback in the run log)"

    def _safe_end(self, reason: StopReason, message: str) -> tuple[StopReason, str]:
        """The one way a run ends: ramp down (if enabled), DISABLE, the end event; never raises.

        Returns the run's final reason and message: what happened during the
        end can change them. A signal that arrives while a run that reached
        its goal ramps down (or disables) keeps the ramp and gives the
        signal's reason; a failed ramp or a drive that never reports it is
        disabled gives ``ramp_failed`` / ``disable_failed`` (exit 3) over
        any reason but a drive-level fault (already exit 3, which keeps its
        reason); the earlier message is kept beside theirs.
        """
        ramp_failure: str | None = None
        if self._enabled:
            ramp_failure = self._ramp_down()
        not_disabled: list[str] = []
        try:
            # Repeated until no drive reports ENABLED: a lost or late frame must
            # not leave one enabled until its watchdog fires.
            if self._enabled:
                not_disabled = self.driver.confirm_disabled(DISABLE_TIMEOUT_S)
            else:
                self.driver.disable()
        except Exception as exc:  # noqa: BLE001 — the end event must still be written
            if self._enabled:
                not_disabled = [f"the drives (DISABLE could not be sent: {type(exc).__name__}: {exc})"]
            else:
                self._event("disable_failed", f"{type(exc).__name__}: {exc} (the drives were never enabled)")
        if not_disabled:
            self._event("disable_failed", f"drives not confirmed disabled within {DISABLE_TIMEOUT_S:g} s: "
                        f"{', '.join(not_disabled)}", nodes=not_disabled)
        elif self._enabled:
            self._event("disabled", "every drive reports it is disabled")
        self.end_failures = {"ramp_failed": ramp_failure, "drives_not_disabled": not_disabled}
        if reason in (StopReason.COMPLETED, StopReason.GOAL_MISSED) and self.stop_event.is_set():
            # The run had reached its end: the stop request came while it was stopping.
            reason, why = requested_stop(self.stop_event)
            message = f"{why} while ramping down after the goal (the ramp went on); {message}"
            self._event("stop", message, reason=reason.value)
        # A run already stopped by a drive-level fault (exit 3) keeps that reason, the
        # end's failure added to its message; any other reason gives way to it.
        drive_fault = EXIT_CODES[reason] == 3
        if ramp_failure is not None:
            what = f"the ramp-down failed ({ramp_failure})"
            message = f"{message}; {what}" if drive_fault else f"{what}; the run had ended: {message}"
            reason = reason if drive_fault else StopReason.RAMP_FAILED
        if not_disabled:
            what = f"drives not confirmed disabled: {', '.join(not_disabled)}"
            message = f"{message}; {what}" if drive_fault else f"{what}; the run had ended: {message}"
            reason = reason if drive_fault else StopReason.DISABLE_FAILED
        self._event("end", message, reason=reason.value, exit_code=EXIT_CODES[reason])
        if getattr(self.driver, "anomaly_hook", None) is not None:
            self.driver.anomaly_hook = None  # the end event is the log's last word on the run
        self.log.flush()
        return reason, message

    # -- entry point ----------------------------------------------------------------
    def run(self) -> ExecutionSummary:
        """Execute the plan; every end is the safe end (see the module docstring)."""
        self._t0_ns = self.clock.now_ns()
        reason, message = StopReason.ERROR, "the run did not finish"
        tip_error: float | None = None
        source = ""
        self._event("start", f"executing {self.plan.source}")
        try:
            # Everything slow happens before the drives are enabled: once they
            # are, a pause longer than their watchdog (250 ms) is a fault.
            traj = self._prepare()
            self._check_stop()
            self._connect()
            self._check_stop()
            self._enable()
            self._approach()
            if self._verify_start():
                # Held at the start until the monitor's plan from where the robot is splices in.
                held = np.asarray(self.plan.taus[0], dtype=float)
                traj = plan_trajectory(np.vstack([held, held]), self.robot)
            self._execute(traj)
            tip_error, source = self._final_tip_error_mm()
            self._event("goal", f"final tip error {tip_error:.3f} mm ({source})" if tip_error is not None
                        else "final tip unknown")
            reason, message = self._judge_goal(tip_error, source)
            estimated, sigma, by_estimate = self._estimated_end()
            if estimated is not None and sigma is not None:
                self._event("goal_estimate", f"estimated final tip error {estimated:.3f} mm, 1 sigma {sigma:.3f} mm: "
                            + ("within" if by_estimate else "not within") + " the tolerance at 3 sigma",
                            error_mm=estimated, sigma_mm=sigma, completed_by_estimate=by_estimate)
        except CycleStop as stop:
            reason, message = StopReason(stop.reason), stop.message
            self._event("stop", message, reason=reason.value)
        except (Exception, KeyboardInterrupt) as exc:  # noqa: BLE001 — every end is the safe end
            reason, message = self._classify(exc)
            self._event("stop", message, reason=reason.value,
                        traceback="".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
        finally:
            reason, message = self._safe_end(reason, message)
        stats = self._loop.stats()
        counters = self.driver.counters
        try:
            end_estimate = self._estimated_end()
        except Exception:  # noqa: BLE001 — the summary must still be written
            end_estimate = (None, None, None)
        return ExecutionSummary(
            reason=reason,
            message=message,
            completed=reason is StopReason.COMPLETED,
            final_tip_error_mm=tip_error,
            final_tip_error_source=source,
            duration_s=(self.clock.now_ns() - self._t0_ns) / 1e9,
            cycles=stats.cycles,
            overruns=stats.overruns,
            loop=stats.as_dict(),
            max_tension_n=self._cycle.max_tension_n,
            limit_violations=self._cycle.limit_violations,
            frames_sent=int(counters.frames_sent),
            frames_received=int(counters.frames_received),
            frames_logged=int(self.log.counts.get("/can/frames", 0)),
            replans=self._replans,
            log_path=str(self.log.path),
            extra=dict(self.end_failures),
            final_tip_error_estimated_mm=end_estimate[0],
            final_tip_error_estimated_sigma_mm=end_estimate[1],
            completed_by_estimate=end_estimate[2],
            estimate_explains_readings=None if end_estimate[2] is None else self._readings_explained(),
        )
