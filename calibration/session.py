"""The routines' handle on the rig: limit-checked, jerk-limited moves and averaged feedback.

``RigSession`` wraps a ``HostDriver`` on a ``Clock``. Every pose it is asked
for is in true units (tensions the tendons really carry, the backbone's
true length) and goes through the calibration found so far
(``Calibration.setpoints_to_drive``), so each routine profits from the ones
before it. Moves are ruckig trajectories within the robot's rate,
acceleration and jerk limits; every control cycle polls (raising on any
drive fault), checks every node's liveness, checks the measured tensions
against the robot's limit, sends the setpoints and a heartbeat.
``safe_stop`` brings the rig to rest after a failure.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from calibration.file import Calibration
from crhil.clock import Clock
from crhil.errors import CrhilError, DriverError, DriverTimeoutError, LimitError
from firmware_interface.driver import HostDriver
from firmware_interface.protocol import NODE_NAMES, DriveState, HostState

log = logging.getLogger(__name__)
T = TypeVar("T")

DEFAULT_RATE_HZ = 100.0
# Measured tension this far above the robot's limit stops the routine.
TENSION_ALARM_MARGIN_N = 5.0
START_TIMEOUT_S = 1.0
DISABLE_TIMEOUT_S = 0.3


@dataclass(frozen=True, slots=True)
class Sample:
    """Feedback averaged over a hold.

    Attributes
    ----------
    readings_n, readings_std_n
        (4,) [N] mean and standard deviation of the load-cell readings.
    payouts_m
        (4,) [m] mean reported spool payouts.
    elongation_m
        Mean reported stage position [m].
    count
        Feedback snapshots averaged.
    """

    readings_n: np.ndarray
    readings_std_n: np.ndarray
    payouts_m: np.ndarray
    elongation_m: float
    count: int

    @property
    def readings_sem_n(self) -> np.ndarray:
        """(4,) [N] standard error of the mean readings."""
        return self.readings_std_n / math.sqrt(max(self.count, 1))


class RigSession:
    """A calibration's control of the rig.

    Parameters
    ----------
    driver
        The host driver (its robot's limits bound every move).
    clock
        The driver's clock.
    calibration
        Corrections known so far (``Calibration.nominal`` to start).
    rate_hz
        Host control rate. The drives' watchdog needs a frame every 250 ms
        and the driver's liveness check a feedback every 100 ms, so anything
        from ~20 Hz up works; 100 Hz keeps simulation cheap.
    """

    def __init__(self, driver: HostDriver, clock: Clock, calibration: Calibration, *,
                 rate_hz: float = DEFAULT_RATE_HZ) -> None:
        if not (math.isfinite(rate_hz) and 20.0 <= rate_hz <= 1000.0):
            raise LimitError(f"calibration control rate must be in [20, 1000] Hz, got {rate_hz}")
        self.driver = driver
        self.clock = clock
        self.calibration = calibration
        self.robot = driver.robot
        self.period_ns = round(1e9 / rate_hz)
        self.detached: set[int] = set()
        """Tendons whose load cell carries a reference mass (their tension is not checked)."""
        self.enabled = False
        self.tensions_n = np.zeros(4)
        self.length_m = math.nan
        self._next_ns = clock.now_ns()
        self._started_ns = clock.now_ns()

    @property
    def elapsed_s(self) -> float:
        """Clock time since the session was created [s]."""
        return (self.clock.now_ns() - self._started_ns) * 1e-9

    # -- lifecycle ---------------------------------------------------------------

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Wait until every drive has been heard and none is latched in a fault."""
        deadline = self.clock.now_ns() + round(timeout_s * 1e9)
        while True:
            self.driver.poll()
            fb = self.driver.feedback()
            booted = all(n.state not in (None, DriveState.BOOT) for n in fb.nodes)
            if fb.all_heard and booted and not math.isnan(fb.elongation_m) and np.all(np.isfinite(fb.tensions_n)):
                break
            if self.clock.now_ns() >= deadline:
                self.driver.check_liveness()
                raise DriverTimeoutError(f"drives not ready within {timeout_s:g} s: " + ", ".join(
                    f"{n.name} {'never heard' if n.state is None else n.state.name}" for n in fb.nodes))
            self.driver.heartbeat(HostState.IDLE)
            self._sleep()
        for node in fb.nodes:
            if node.state in (DriveState.FAULT, DriveState.ESTOP):
                raise DriverError(f"drive {node.name} is in {node.state.name} (fault code {node.fault_code}): "
                                  "clear the fault before calibrating")
            if node.state is DriveState.ENABLED:
                raise DriverError(f"drive {node.name} is already ENABLED by another host: calibrate from rest")
        self.length_m = fb.elongation_m - self.calibration.elongation_offset_m

    def release(self) -> None:
        """Enable, ramp every tendon to zero from wherever it is, disable: the known rest state.

        A rig left bent may hold its tensions on the drives' brakes until
        first enabled; the routines start from slack tendons.
        """
        self.enable()
        self.disable()

    def enable(self) -> None:
        """Enable every drive; the first setpoints hold the present tensions and length.

        A drive enables at its present tension; starting the ramps from the
        measured tensions (read through the calibration so far, so the first
        command equals the present reading) avoids any step.
        """
        if self.enabled:
            return
        self.driver.enable()
        self.hold(0.0)  # fresh feedback
        fb = self.driver.feedback()
        self.length_m = fb.elongation_m - self.calibration.elongation_offset_m
        self.tensions_n = np.clip(self.calibration.true_tensions(fb.tensions_n), 0.0, self.robot.max_tension_n)
        self.enabled = True
        self.hold(0.0)

    def disable(self) -> None:
        """Ramp the tensions to zero, then disable every drive (tendons go slack)."""
        if not self.enabled:
            return
        self.move_to(np.zeros(4), self.length_m)
        self.enabled = False
        self.driver.disable(timeout_s=DISABLE_TIMEOUT_S)

    def safe_stop(self, cause: BaseException) -> str:
        """Bring the rig to rest after ``cause``; returns what was done, for the error message.

        After a drive fault or a silent drive, the drives are disabled at once
        (a disabled drive ramps its own tension to zero; the faulted one
        already has). After any other failure the host first ramps the
        tensions to zero itself. Drives that do not confirm DISABLED are
        e-stopped. Never raises.
        """
        ramped = False
        if self.enabled and not isinstance(cause, DriverError):
            try:
                self.move_to(np.zeros(4), self.length_m, check_tensions=False)
                ramped = True
            except BaseException as exc:  # a safe stop must not stop halfway
                log.warning("ramp to zero tension failed during the safe stop: %s", exc)
        self.enabled = False
        try:
            self.driver.disable()
            deadline = self.clock.now_ns() + round(DISABLE_TIMEOUT_S * 1e9)
            # No heartbeat here: a drive that missed the DISABLE must time
            # out on its own watchdog rather than be kept alive.
            while self.clock.now_ns() < deadline:
                try:
                    self.driver.poll()
                except DriverError:
                    pass
                states = [n.state for n in self.driver.feedback().nodes]
                if DriveState.ENABLED not in states:
                    break
                self.driver.disable()
                self._sleep()
            still = [NODE_NAMES[i] for i, s in enumerate(self.driver.feedback().nodes) if s.state is DriveState.ENABLED]
            if still:
                self.driver.estop()
                return f"e-stopped the drives ({', '.join(still)} did not confirm DISABLED)"
        except BaseException as exc:
            try:
                self.driver.estop()
            except BaseException:
                return f"could not reach the drives to disable them ({exc}): check the rig"
            return f"e-stopped the drives (disable failed: {exc})"
        return "tensions ramped to zero, drives disabled" if ramped else "drives disabled (they ramp to zero tension)"

    # -- motion ----------------------------------------------------------------------

    def check_pose(self, tensions_n: np.ndarray, length_m: float) -> None:
        """LimitError unless the true pose and the setpoints it needs are within the robot's limits."""
        t = np.asarray(tensions_n, dtype=float)
        robot = self.robot
        if t.shape != (4,) or not np.all(np.isfinite(t)):
            raise LimitError(f"calibration pose tensions must be 4 finite numbers, got {t.tolist()}")
        for i, v in enumerate(t):
            if not 0.0 <= v <= robot.max_tension_n:
                raise LimitError(f"calibration pose: tendon {i} tension {v:g} N is outside [0, {robot.max_tension_n:g}] N")
        if not (math.isfinite(length_m) and robot.min_length_m <= length_m <= robot.max_length_m):
            raise LimitError(f"calibration pose: length {length_m:g} m is outside "
                             f"[{robot.min_length_m:g}, {robot.max_length_m:g}] m")
        cmd, length_cmd = self.calibration.setpoints_to_drive(t, length_m)
        for i, v in enumerate(cmd):
            if v > robot.max_tension_n:
                raise LimitError(f"calibration pose: tendon {i} needs setpoint {v:.3f} N, above the "
                                 f"{robot.max_tension_n:g} N limit")
        if not robot.min_length_m <= length_cmd <= robot.max_length_m:
            raise LimitError(f"calibration pose: length {length_m:g} m needs stage setpoint {length_cmd:.6f} m, "
                             "outside the robot's limits")

    def check_poses(self, poses: Iterable[tuple[np.ndarray, float]]) -> None:
        """``check_pose`` for a whole routine before it moves anything."""
        for tensions, length in poses:
            self.check_pose(tensions, length)

    def move_to(self, tensions_n: np.ndarray, length_m: float, *, check_tensions: bool = True) -> None:
        """Move to the true pose along a jerk-limited trajectory within the robot's limits."""
        if not self.enabled:
            raise CrhilError("calibration session: the drives must be enabled to move")
        target = np.asarray(tensions_n, dtype=float)
        self.check_pose(target, length_m)
        robot = self.robot
        start = [*self.tensions_n.tolist(), self.length_m]
        goal = [*target.tolist(), float(length_m)]
        if np.allclose(start, goal, rtol=0.0, atol=1e-12):
            return
        inp = InputParameter(5)
        inp.current_position = start
        inp.target_position = goal
        inp.max_velocity = [robot.max_tension_rate_n_per_s] * 4 + [robot.max_length_rate_m_per_s]
        inp.max_acceleration = [robot.max_tension_accel_n_per_s2] * 4 + [robot.max_length_accel_m_per_s2]
        inp.max_jerk = [robot.max_tension_jerk_n_per_s3] * 4 + [robot.max_length_jerk_m_per_s3]
        trajectory = Trajectory(5)
        result = Ruckig(5).calculate(inp, trajectory)
        if result not in (Result.Working, Result.Finished):
            raise LimitError(f"calibration move {start} -> {goal} could not be planned ({result})")
        duration = trajectory.duration
        t0 = self.clock.now_ns()
        while True:
            t_s = min((self.clock.now_ns() - t0) * 1e-9 + self.period_ns * 1e-9, duration)
            position = trajectory.at_time(t_s)[0]
            # Monotone within each DOF between rest points, so the limits checked at the ends hold.
            self.tensions_n = np.clip(np.array(position[:4]), 0.0, robot.max_tension_n)
            self.length_m = min(max(float(position[4]), robot.min_length_m), robot.max_length_m)
            self.cycle(check_tensions=check_tensions)
            if t_s >= duration:
                break
        self.tensions_n = target.copy()
        self.length_m = float(length_m)

    def hold(self, duration_s: float) -> None:
        """Keep the present pose (or, disabled, keep listening) for ``duration_s``."""
        end = self.clock.now_ns() + round(duration_s * 1e9)
        while True:
            self.cycle()
            if self.clock.now_ns() >= end:
                return

    def sample(self, duration_s: float) -> Sample:
        """Keep the present pose for ``duration_s`` and average the feedback of every cycle."""
        end = self.clock.now_ns() + round(duration_s * 1e9)
        readings, payouts, lengths = [], [], []
        while True:
            self.cycle()
            fb = self.driver.feedback()
            readings.append(fb.tensions_n)
            payouts.append(fb.tendon_payouts_m)
            lengths.append(fb.elongation_m)
            if self.clock.now_ns() >= end:
                break
        r = np.array(readings)
        return Sample(readings_n=r.mean(axis=0), readings_std_n=r.std(axis=0, ddof=1) if len(r) > 1 else np.zeros(4),
                      payouts_m=np.array(payouts).mean(axis=0), elongation_m=float(np.mean(lengths)), count=len(r))

    def compute(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` while the rig keeps being commanded: a fit must not starve the drives' watchdogs.

        On a simulated clock no time passes while the host computes, so
        ``fn`` simply runs (deterministic). On any other clock it runs in a
        worker thread while this thread keeps cycling; the compiled model
        and numpy release the GIL, so the cycles keep their rate.
        """
        if self.clock.simulated:
            return fn(*args)
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="crhil-calibration-fit") as pool:
            future = pool.submit(fn, *args)
            while not future.done():
                self.cycle()
            return future.result()

    def cycle(self, *, check_tensions: bool = True) -> None:
        """One control cycle: poll, liveness, tension alarm, setpoints (when enabled), heartbeat, sleep."""
        self.driver.poll()
        self.driver.check_liveness()
        if check_tensions:
            self._check_tensions()
        if self.enabled:
            cmd, length_cmd = self.calibration.setpoints_to_drive(self.tensions_n, self.length_m)
            self.driver.send_setpoints(cmd, length_cmd)
        self.driver.heartbeat(HostState.RUNNING if self.enabled else HostState.IDLE)
        self._sleep()

    def drain(self) -> None:
        """Catch up on the frames that queued while the host waited (e.g. for the operator)."""
        while self.driver.poll() > 0:
            pass

    def _check_tensions(self) -> None:
        true = self.calibration.true_tensions(self.driver.feedback().tensions_n)
        limit = self.robot.max_tension_n + TENSION_ALARM_MARGIN_N
        for i, value in enumerate(true):
            if i not in self.detached and value > limit:
                raise LimitError(f"tendon {i} carries {value:.1f} N, above the robot's {self.robot.max_tension_n:g} N "
                                 "limit")

    def _sleep(self) -> None:
        now = self.clock.now_ns()
        self._next_ns = max(self._next_ns + self.period_ns, now)
        self.clock.sleep_until(self._next_ns)
