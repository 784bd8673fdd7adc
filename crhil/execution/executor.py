"""Run a plan on the drives: go to the plan's start, verify it, execute, stop safely.

Phases
    connect   every drive answers and is fault-free (else one line, nothing moves)
    enable    drives enabled, holding what they measure
    approach  a jerk-limited move from the measured state to the plan's start tau
    verify    the measured tensions, length and encoder excursions match the
              plan's start equilibrium (the excursions tell scenario 1's
              branches apart); otherwise ramp down and refuse
    execute   the plan's tau path, timed by ruckig, at the control rate;
              the estimator and chart monitor run alongside (issue 6)
    settle    hold the goal, then measure the final tip
Any fault, silent node, limit breach or SIGINT switches to a ramp-down from
the current setpoint state (zero tensions, length held) within limits, then
the drives are disabled and the log is closed.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.clock import Clock
from crhil.errors import CrhilError, DriverError, DriverFaultError, DriverTimeoutError, LimitError
from crhil.execution.loop import FixedRateLoop, Tick
from crhil.execution.plan_view import ExecutionPlan
from crhil.model import RobotParameters, StaticsModel
from crhil.records import foxglove
from crhil.records.run_log import RunLogWriter
from crhil.trajectory import MotionState, Trajectory, plan_trajectory, ramp_down

DEFAULT_RATE_HZ = 250.0


class StopReason(enum.Enum):
    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    DRIVER_FAULT = "driver_fault"
    NODE_SILENT = "node_silent"
    LIMIT = "limit_breach"
    START_MISMATCH = "start_mismatch"
    REPLAN_FAILED = "replan_failed"


EXIT_CODES = {
    StopReason.COMPLETED: 0,
    StopReason.INTERRUPTED: 130,
    StopReason.DRIVER_FAULT: 3,
    StopReason.NODE_SILENT: 3,
    StopReason.LIMIT: 4,
    StopReason.START_MISMATCH: 5,
    StopReason.REPLAN_FAILED: 6,
}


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
    estimator_every
        Run the estimator every this many cycles (0: no estimator).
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
    estimator_every: int = 5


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
            "duration_s": self.duration_s,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "overrun_rate": self.loop.get("overrun_rate", 0.0),
            "cycle_us_p50": self.loop.get("cycle_us_p50"),
            "cycle_us_p99": self.loop.get("cycle_us_p99"),
            "max_tension_n": self.max_tension_n,
            "limit_violations": self.limit_violations,
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "frames_logged": self.frames_logged,
            "replans": self.replans,
            "log": self.log_path,
            **self.extra,
        }


class _Stop(Exception):
    """Internal: leave the current phase for the ramp-down."""

    def __init__(self, reason: StopReason, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message


class Executor:
    """Wires a plan, the drives, the trajectory, the estimator and the run log.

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
        Set it (SIGINT) to ramp down and stop.
    calibration
        Optional object with ``setpoints_to_drive`` and ``correct_feedback``.
    estimator_factory
        Optional ``(model, start_lam, start_tau) -> estimator``; the
        estimator's ``update(reading, dtau)`` runs every ``estimator_every`` cycles.
    monitor
        Optional chart monitor / replanner with ``on_estimate(t_s, update, setpoint) -> Trajectory | None``.
    truth
        Optional ``() -> tip_position_m`` (the emulator's ground truth) for the
        final tip error in simulation.
    progress
        Optional ``(phase, fraction, text) -> None``.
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
        progress: Callable[[str, float, str], None] | None = None,
    ) -> None:
        self.plan = plan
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
        self.progress = progress
        # Called at the scene period with the log time (the session records the emulator's truth).
        self.record_truth: Callable[[int], None] | None = None
        self.model = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
        self._loop = FixedRateLoop(clock, self.settings.rate_hz, on_timing=self._on_timing)
        self._last_setpoint: Any = None
        self._state = MotionState.at_rest(np.asarray(plan.taus[0], dtype=float))
        self._max_tension = 0.0
        self._limit_violations = 0
        self._replans = 0
        self._estimator: Any = None
        self._estimate_lam: np.ndarray | None = None
        self._estimate_tau: np.ndarray | None = None
        self._last_scene_ns = -(10**18)
        self._last_progress = -1e9
        self._t0_ns = clock.now_ns()

    # -- helpers ---------------------------------------------------------------
    def event(self, kind: str, message: str, **extra: Any) -> None:
        """Record an event in the run log at the loop clock's time."""
        self.log.event(self.clock.now_ns(), kind, message, **extra)

    _event = event

    def _on_timing(self, tick: Tick, compute_us: float, overrun: bool) -> None:
        self.log.write("/loop/timing", tick.now_ns, {
            "cycle": tick.cycle, "compute_us": compute_us,
            "lateness_us": (tick.now_ns - tick.deadline_ns) / 1e3, "overrun": overrun,
        })
        self.log.flush()

    def _report(self, phase: str, fraction: float, text: str) -> None:
        if self.progress is None:
            return
        now = time.monotonic()
        if now - self._last_progress >= self.settings.progress_period_s or fraction >= 1.0:
            self._last_progress = now
            self.progress(phase, fraction, text)

    def _measured(self) -> tuple[np.ndarray, np.ndarray, float]:
        fb = self.driver.feedback()
        tensions = np.asarray(fb.tensions_n, dtype=float)
        excursions = np.asarray(fb.tendon_excursions_m, dtype=float)
        length = float(fb.elongation_m)
        if self.calibration is not None:
            tensions, excursions, length = self.calibration.correct_feedback(
                tensions, excursions, length, payouts_m=np.asarray(fb.tendon_payouts_m, dtype=float))
        return tensions, excursions, length

    def _send(self, setpoint: Any) -> None:
        """Check and send one setpoint (after calibration's pre-compensation)."""
        tensions = np.asarray(setpoint.tensions_n, dtype=float)
        length = float(setpoint.elongation_m)
        robot = self.robot
        if self.calibration is not None:
            wanted = length
            tensions, length = self.calibration.setpoints_to_drive(tensions, length)
            # The stage's home offset (micrometres) can push a setpoint at a
            # travel limit just past it: hold the limit instead, a true length
            # off by at most that offset. Anything further out is a breach.
            shift = abs(length - wanted) + 1e-9
            if robot.min_length_m - shift <= length < robot.min_length_m:
                length = robot.min_length_m
            elif robot.max_length_m < length <= robot.max_length_m + shift:
                length = robot.max_length_m
        if (not np.all(np.isfinite(tensions)) or tensions.min() < 0.0 or tensions.max() > robot.max_tension_n
                or not robot.min_length_m <= length <= robot.max_length_m):
            self._limit_violations += 1
            raise _Stop(StopReason.LIMIT, f"setpoint outside the robot's limits: tensions "
                        f"{np.round(tensions, 3).tolist()} N, length {length * 1e3:.3f} mm")
        self.driver.send_setpoints(tensions, length)
        self.driver.heartbeat()
        self._last_setpoint = setpoint
        self._state = MotionState(position=np.asarray(setpoint.tau, dtype=float),
                                  velocity=np.asarray(setpoint.velocity, dtype=float),
                                  acceleration=np.asarray(setpoint.acceleration, dtype=float))
        self.log.write("/setpoints", self.clock.now_ns(), {
            "t_s": float(setpoint.time_s), "tau": [float(v) for v in setpoint.tau],
            "tensions_n": [float(v) for v in tensions], "elongation_m": length,
        })

    def _poll(self) -> None:
        """Read the bus; faults and silence become stops."""
        try:
            self.driver.poll()
            self.driver.check_liveness()
        except DriverFaultError as exc:
            raise _Stop(StopReason.DRIVER_FAULT, str(exc)) from None
        except DriverTimeoutError as exc:
            raise _Stop(StopReason.NODE_SILENT, str(exc)) from None
        tensions, excursions, length = self._measured()
        if np.all(np.isfinite(tensions)):
            self._max_tension = max(self._max_tension, float(np.max(tensions)))
            if float(np.max(tensions)) > self.robot.max_tension_n + 1.0:
                self._limit_violations += 1
                raise _Stop(StopReason.LIMIT, f"measured tension {np.max(tensions):.2f} N exceeds "
                            f"the robot's {self.robot.max_tension_n:g} N")
        self.log.write("/feedback", self.clock.now_ns(), {
            "tensions_n": [float(v) for v in tensions], "excursions_m": [float(v) for v in excursions],
            "elongation_m": length,
        })

    def _follow(self, trajectory: Trajectory, phase: str, *, hold_s: float = 0.0,
                track: bool = False) -> None:
        """Send ``trajectory`` at the control rate, then hold its end for ``hold_s``."""
        start_ns = self.clock.now_ns()
        total = trajectory.duration_s + hold_s
        current = {"traj": trajectory, "start_ns": start_ns}

        def step(tick: Tick) -> bool:
            if self.stop_event.is_set():
                raise _Stop(StopReason.INTERRUPTED, "interrupted (SIGINT)")
            self._poll()
            t_s = (tick.now_ns - current["start_ns"]) / 1e9
            traj = current["traj"]
            setpoint = traj.at_time(min(t_s, traj.duration_s))
            if track:
                replacement = self._estimate(tick, setpoint)
                if replacement is not None:
                    current["traj"], current["start_ns"] = replacement, tick.now_ns
                    setpoint = replacement.at_time(0.0)
                    t_s = 0.0
            self._send(setpoint)
            self._scene(tick.now_ns)
            holding = track and self.monitor is not None and getattr(self.monitor, "holding", False)
            done = t_s >= current["traj"].duration_s + hold_s and not holding
            self._report(phase, min(1.0, t_s / total) if total > 0 else 1.0,
                         f"t {t_s:6.2f}/{total:.2f} s  tau ({setpoint.tau[0]:+6.2f} N, "
                         f"{setpoint.tau[1]:+6.2f} N, {setpoint.tau[2] * 1e3:6.2f} mm)")
            return not done

        self._loop.run(step)

    # -- estimation --------------------------------------------------------------
    def _estimate(self, tick: Tick, setpoint: Any) -> Trajectory | None:
        every = self.settings.estimator_every
        if self._estimator is None or every <= 0 or tick.cycle % every:
            return None
        from crhil.estimation import SensorReading

        tensions, excursions, length = self._measured()
        if not (np.all(np.isfinite(tensions)) and np.all(np.isfinite(excursions)) and math.isfinite(length)):
            return None
        tau_cmd = np.asarray(setpoint.tau, dtype=float)
        dtau = tau_cmd - self._estimator_tau_cmd
        self._estimator_tau_cmd = tau_cmd
        update = self._estimator.update(SensorReading(tension_n=tensions, excursion_m=excursions,
                                                       length_m=length), dtau)
        self._estimate_lam, self._estimate_tau = np.asarray(update.lam), np.asarray(update.tau)
        payload = update.as_dict()
        self.log.write("/estimate", tick.now_ns, payload)
        if getattr(update, "relocalized", False):
            self._event("relocalized", "estimator moved to another branch", lam=self._estimate_lam.tolist())
        for name in getattr(update, "newly_flagged", ()):
            self._event("sensor_flagged", f"sensor {name} flagged and no longer trusted")
        if self.monitor is not None:
            from crhil.execution.replan import ReplanFailed

            t_s = (tick.now_ns - self._t0_ns) / 1e9
            try:
                replacement = self.monitor.on_estimate(t_s, update, self._state)
            except ReplanFailed as exc:
                raise _Stop(StopReason.REPLAN_FAILED, str(exc)) from None
            self._replans = self.monitor.replans
            return replacement
        return None

    def _scene(self, t_ns: int) -> None:
        if t_ns - self._last_scene_ns < self.settings.scene_period_s * 1e9:
            return
        self._last_scene_ns = t_ns
        if self.record_truth is not None:
            self.record_truth(t_ns)
        lam, tau = self._estimate_lam, self._estimate_tau
        if lam is None or tau is None:
            return
        try:
            shape = self.model.shape(lam, tau)
        except CrhilError:
            return
        self.log.backbone(t_ns, [foxglove.backbone_entity(shape.positions_m, t_ns=t_ns, entity_id="estimate",
                                                           rgba=(0.1, 0.4, 1.0, 1.0))])

    # -- phases -------------------------------------------------------------------
    def _prepare(self) -> Trajectory:
        """Load and compile what the run needs, and time the plan (from rest at its start)."""
        start_tau = np.asarray(self.plan.taus[0], dtype=float)
        self.model.measure(np.asarray(self.plan.lams[0]), start_tau)  # compiled library loaded
        if self.estimator_factory is not None:
            self.estimator_factory(self.model, np.asarray(self.plan.lams[0]), start_tau)  # imports, warm-up
        traj = plan_trajectory(np.asarray(self.plan.taus), self.robot)
        self._event("prepared", f"plan timed: {len(self.plan.taus)} waypoints, {traj.duration_s:.2f} s")
        return traj

    def _connect(self) -> None:
        deadline = self.clock.now_ns() + int(self.settings.connect_timeout_s * 1e9)
        period = int(1e9 / self.settings.rate_hz)
        while True:
            try:
                self.driver.poll()
            except DriverFaultError as exc:
                raise _Stop(StopReason.DRIVER_FAULT, f"before moving: {exc}") from None
            fb = self.driver.feedback()
            if fb.all_heard:
                break
            if self.clock.now_ns() >= deadline:
                silent = [n.name for n in fb.nodes if n.last_seen_ns is None]
                raise _Stop(StopReason.NODE_SILENT,
                            f"before moving: no answer from {', '.join(silent)} within "
                            f"{self.settings.connect_timeout_s:g} s")
            self.clock.sleep_until(self.clock.now_ns() + period)
        for node in self.driver.feedback().nodes:
            if node.fault_code:
                raise _Stop(StopReason.DRIVER_FAULT, f"before moving: {node.name} reports fault {node.fault_code}")
        self._event("connected", "every drive answered, fault-free")

    def _enable(self) -> None:
        try:
            self.driver.enable()
        except DriverError as exc:
            raise _Stop(StopReason.DRIVER_FAULT, f"enabling the drives failed: {exc}") from None
        self._event("enabled", "drives enabled")

    def _measured_tau(self) -> np.ndarray:
        tensions, _, length = self._measured()
        return np.array([tensions[0] - tensions[2], tensions[1] - tensions[3], length])

    def _approach(self) -> None:
        here = np.clip(self._measured_tau(), self.robot.tau_lower, self.robot.tau_upper)
        target = np.asarray(self.plan.taus[0], dtype=float)
        self._state = MotionState.at_rest(here)
        traj = plan_trajectory(np.vstack([here, target]), self.robot)
        self._event("approach", f"moving to the plan's start, {traj.duration_s:.2f} s")
        self._follow(traj, "approach", hold_s=self.settings.settle_s)

    def _verify_start(self) -> None:
        s = self.settings
        tensions, excursions, length = self._measured()
        start_tau = np.asarray(self.plan.taus[0], dtype=float)
        expected_t = self.robot.tendon_tensions(start_tau)
        expected_e = self.model.measure(self.plan.lams[0], start_tau).tendon_excursions_m
        problems = []
        if np.max(np.abs(tensions - expected_t)) > s.start_tension_tolerance_n:
            problems.append(f"tensions {np.round(tensions, 2).tolist()} N, plan {np.round(expected_t, 2).tolist()} N")
        if abs(length - start_tau[2]) > s.start_length_tolerance_m:
            problems.append(f"length {length * 1e3:.3f} mm, plan {start_tau[2] * 1e3:.3f} mm")
        de = np.abs(excursions - expected_e)
        if not np.all(np.isfinite(de)) or np.max(de) > s.start_excursion_tolerance_m:
            problems.append(f"tendon excursions {np.round(excursions * 1e3, 3).tolist()} mm, plan "
                            f"{np.round(expected_e * 1e3, 3).tolist()} mm (another branch?)")
        else:
            other = self._better_branch(start_tau, excursions, float(np.linalg.norm(excursions - expected_e)))
            if other is not None:
                problems.append(f"tendon excursions {np.round(excursions * 1e3, 3).tolist()} mm fit another "
                                f"equilibrium at the start's tau (tip x {other * 1e3:+.1f} mm) better than the "
                                "plan's: the robot is on another branch")
        if problems:
            raise _Stop(StopReason.START_MISMATCH, "measured state does not match the plan's start: "
                        + "; ".join(problems))
        self._event("start_verified", "measured state matches the plan's start",
                    excursion_error_um=float(np.max(de) * 1e6))

    def _better_branch(self, tau: np.ndarray, excursions: np.ndarray, fit_m: float) -> float | None:
        """Tip x [m] of an equilibrium at ``tau`` other than the plan's start that
        explains the measured excursions better, or None."""
        start_lam = np.asarray(self.plan.lams[0], dtype=float)
        lams = np.asarray(self.plan.lams, dtype=float)
        # A few seeds, not every waypoint: this runs while the drives hold.
        picks = sorted({len(lams) // 3, (2 * len(lams)) // 3, len(lams) - 1} - {0})
        for guess in (None, *lams[picks]):
            eq = self.model.solve(tau, guess)
            if not eq.valid or np.linalg.norm(eq.lam - start_lam) < 1e-3 * max(1.0, np.linalg.norm(start_lam)):
                continue
            e = self.model.measure(eq.lam, tau).tendon_excursions_m
            if np.linalg.norm(excursions - e) < fit_m:
                return float(eq.tip_position_m[0])
        return None

    def _ramp_down(self) -> None:
        """Bring the robot to zero tension from the current setpoint state; never raises."""
        try:
            traj = ramp_down(self._state, self.robot)
        except CrhilError as exc:
            self._event("ramp_failed", f"no ramp-down trajectory: {exc}; disabling the drives")
            return
        self._event("ramp_down", f"ramping to a safe state, {traj.duration_s:.2f} s")
        start_ns = self.clock.now_ns()

        def step(tick: Tick) -> bool:
            try:
                self.driver.poll()
            except DriverError:
                pass  # keep ramping the drives that still listen
            t_s = (tick.now_ns - start_ns) / 1e9
            setpoint = traj.at_time(min(t_s, traj.duration_s))
            try:
                self._send(setpoint)
            except (_Stop, DriverError, LimitError) as exc:
                self._event("ramp_setpoint_refused", str(exc))
                return False
            return t_s < traj.duration_s + 0.05

        self._loop.run(step)

    def _final_tip_error_mm(self) -> tuple[float | None, str]:
        goal_tip = np.asarray(self.plan.tips[-1], dtype=float)
        if self.truth is not None:
            return float(np.linalg.norm(self.truth() - goal_tip) * 1e3), "emulator ground truth"
        if self._estimate_lam is not None and self._estimate_tau is not None:
            tip = self.model.measure(self._estimate_lam, self._estimate_tau).tip_position_m
            return float(np.linalg.norm(tip - goal_tip) * 1e3), "estimate"
        tau = np.clip(self._measured_tau(), self.robot.tau_lower, self.robot.tau_upper)
        eq = self.model.solve(tau, self.plan.lams[-1])
        if not eq.converged:
            return None, "model (did not converge)"
        return float(np.linalg.norm(eq.tip_position_m - goal_tip) * 1e3), "model at the measured tau"

    # -- entry point ----------------------------------------------------------------
    def run(self) -> ExecutionSummary:
        """Execute the plan; always ends with the drives at rest and the log flushed."""
        self._t0_ns = self.clock.now_ns()
        reason, message = StopReason.COMPLETED, "plan executed"
        moved = False
        tip_error: float | None = None
        source = ""
        self._event("start", f"executing {self.plan.source}")
        try:
            # Everything slow happens before the drives are enabled: once they
            # are, a pause longer than their watchdog (250 ms) is a fault.
            traj = self._prepare()
            self._connect()
            self._enable()
            moved = True
            self._approach()
            self._verify_start()
            if self.estimator_factory is not None:
                self._estimator = self.estimator_factory(self.model, np.asarray(self.plan.lams[0]),
                                                         np.asarray(self.plan.taus[0]))
                self._estimator_tau_cmd = np.asarray(self.plan.taus[0], dtype=float)
            self._event("execute", f"plan: {len(self.plan.taus)} waypoints, {traj.duration_s:.2f} s")
            self._follow(traj, "execute", hold_s=self.settings.settle_s, track=True)
            tip_error, source = self._final_tip_error_mm()
            self._event("goal", f"final tip error {tip_error:.3f} mm ({source})" if tip_error is not None
                        else "final tip unknown")
        except _Stop as stop:
            reason, message = stop.reason, stop.message
            self._event("stop", message, reason=reason.value)
        except KeyboardInterrupt:
            reason, message = StopReason.INTERRUPTED, "interrupted (SIGINT)"
            self._event("stop", message, reason=reason.value)
        finally:
            if reason is not StopReason.COMPLETED and moved:
                self._ramp_down()
            try:
                self.driver.disable()
            except DriverError as exc:
                self._event("disable_failed", str(exc))
            self._event("end", message, reason=reason.value)
            self.log.flush()
        if reason is StopReason.COMPLETED and tip_error is not None and tip_error > self.settings.goal_tip_tolerance_mm:
            message = (f"plan executed but the tip ended {tip_error:.2f} mm from the goal "
                       f"(tolerance {self.settings.goal_tip_tolerance_mm:g} mm)")
        stats = self._loop.stats()
        counters = self.driver.counters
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
            max_tension_n=self._max_tension,
            limit_violations=self._limit_violations,
            frames_sent=int(counters.frames_sent),
            frames_received=int(counters.frames_received),
            frames_logged=int(self.log.counts.get("/can/frames", 0)),
            replans=self._replans,
            log_path=str(self.log.path),
        )
