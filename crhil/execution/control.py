"""The control cycle: poll, correct the reading, sample the active trajectory, check the limits, send, heartbeat, queue the records.

``ControlCycle`` is the part of a run that must be on time, every period;
``Executor._follow`` (and the executor's other phases) call it once per
cycle. What it may not do on time - the estimator, the chart monitor,
replanning, the scene - is the supervisor's (``crhil.execution.supervisor``).
``ActiveTrajectory`` is the one piece of state the two share: which
trajectory is active, since when.

The cycle allocates little: the feedback is read without the per-node
status snapshot, the limit checks run on plain floats, and the records it
queues are built from lists the writer thread encodes later. A stop (a
fault, a silent node, a non-finite reading, a limit) is a ``CycleStop``
carrying the run's stop reason; the executor ends the run safely on it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from crhil.clock import Clock
from crhil.errors import DriverFaultError, DriverTimeoutError, ForeignFrameError
from crhil.execution.following import FollowingErrorLimits
from crhil.model import RobotParameters
from crhil.trajectory import MotionState, Trajectory

# How far a measured tension may exceed the robot's limit before it is a breach [N]
# (load-cell noise on a setpoint at the limit).
MEASURED_TENSION_MARGIN_N = 1.0


class CycleStop(Exception):
    """The cycle cannot go on: ``reason`` is the run's stop reason (a ``StopReason`` value)."""

    def __init__(self, reason: Any, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message


def _json_list(values: list[float]) -> list[float | None]:
    """A JSON-safe copy: non-finite values become null (strict JSON)."""
    return [v if math.isfinite(v) else None for v in values]


class ActiveTrajectory:
    """The trajectory the cycle samples, started at ``start_ns`` (loop time).

    Parameters
    ----------
    trajectory
        The first trajectory.
    start_ns
        Loop time of its t = 0 [ns].
    """

    __slots__ = ("trajectory", "start_ns")

    def __init__(self, trajectory: Trajectory, start_ns: int) -> None:
        self.trajectory = trajectory
        self.start_ns = int(start_ns)

    def elapsed_s(self, now_ns: int) -> float:
        """Time into the active trajectory [s] (negative before it starts)."""
        return (now_ns - self.start_ns) / 1e9

    def setpoint(self, now_ns: int) -> Any:
        """The setpoint at ``now_ns``: the trajectory's end once it is over."""
        traj = self.trajectory
        return traj.at_time(min(max(self.elapsed_s(now_ns), 0.0), traj.duration_s))

    def splice(self, trajectory: Trajectory, effect_ns: int) -> None:
        """Follow ``trajectory`` from ``effect_ns`` on (its t = 0 is then)."""
        self.trajectory = trajectory
        self.start_ns = int(effect_ns)


class ControlCycle:
    """What one control cycle does with the drives, and what it remembers between cycles.

    Parameters
    ----------
    driver
        A ``firmware_interface.HostDriver`` (anything with its methods).
    robot
        The limits every setpoint and reading is checked against.
    clock
        The loop's clock (record times).
    log
        The run log; records are queued, the writer thread encodes them.
    calibration
        Optional object with ``setpoints_to_drive`` and ``correct_feedback``.
    start
        The setpoint state before anything was sent (a ramp-down starts from it).
    following
        The following-error window (``crhil.execution.following``).

    Attributes
    ----------
    max_tension_n
        The highest measured (corrected) tension so far [N].
    limit_violations
        Setpoints refused and readings beyond the limits.
    last_setpoint
        The last setpoint sent (None: none yet, or the state was held since).
    """

    def __init__(self, *, driver: Any, robot: RobotParameters, clock: Clock, log: Any,
                 calibration: Any = None, start: MotionState,
                 following: FollowingErrorLimits | None = None, tip_tracker: Any = None) -> None:
        self.driver = driver
        self.tip_tracker = tip_tracker
        self._tip_frames = 0
        self._tip_silent_ns = round(tip_tracker.silent_after_s * 1e9) if tip_tracker is not None else 0
        self._tip_since_ns = clock.now_ns()  # the newest tracker reading, or the start
        self.tip_silent = False
        self.robot = robot
        self.clock = clock
        self.log = log
        self.calibration = calibration
        self.max_tension_n = 0.0
        self.limit_violations = 0
        self.last_setpoint: Any = None
        self._held = start
        self._max_tension = float(robot.max_tension_n)
        self._min_length = float(robot.min_length_m)
        self._max_length = float(robot.max_length_m)
        self.following = following or FollowingErrorLimits()
        self._following_ns = round(self.following.time_s * 1e9)
        # Since when (loop time) a measurement is outside its window; None: inside.
        self._outside_since_ns: int | None = None

    # -- the state a ramp-down starts from ---------------------------------------
    def state(self) -> MotionState:
        """The setpoint state: the last setpoint sent, or the state held since."""
        sp = self.last_setpoint
        if sp is None:
            return self._held
        # Built on demand (a ramp-down, an approach), not on every cycle.
        return MotionState(position=np.array(sp.tau, dtype=float), velocity=np.array(sp.velocity, dtype=float),
                           acceleration=np.array(sp.acceleration, dtype=float))

    def hold(self, state: MotionState) -> None:
        """Make ``state`` the setpoint state (the drives hold what they measure)."""
        self._held = state
        self.last_setpoint = None
        self._outside_since_ns = None

    # -- reading ------------------------------------------------------------------
    def measured(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The latest feedback, corrected: tensions (4,) [N], excursions (4,) [m], length [m]."""
        tensions, payouts, excursions, length = self.driver.readings()
        if self.calibration is not None:
            tensions, excursions, length = self.calibration.correct_feedback(
                tensions, excursions, length, payouts_m=payouts)
        return tensions, excursions, length

    def log_feedback(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Record the latest (corrected) feedback and return it."""
        tensions, excursions, length = self.measured()
        self.log.write("/feedback", self.clock.now_ns(), {
            "tensions_n": _json_list(tensions.tolist()),
            "excursions_m": _json_list(excursions.tolist()),
            "elongation_m": length if math.isfinite(length) else None,
        })
        return tensions, excursions, length

    def fresh_tip(self) -> tuple[np.ndarray | None, float, tuple[str, str] | None]:
        """The tip tracker's reading when one arrived since the last call (None: none, or the
        tracker does not see the sensor), its age [s] (now minus its frame's arrival), and an
        event when the tracker fell silent or came back.

        A silent tracker stops nothing: the estimate goes on with the tendons alone.
        """
        if self.tip_tracker is None:
            return None, 0.0, None
        position, received_ns, frames = self.driver.tip_reading()
        now = self.clock.now_ns()
        tip: np.ndarray | None = None
        if frames != self._tip_frames:
            self._tip_frames = frames
            visible = bool(np.all(np.isfinite(position)))
            self.log.write("/tip_tracker", now, {
                "position_m": _json_list(position.tolist()), "received_ns": int(received_ns),
                "visible": visible})
            if visible:
                tip = position
                self._tip_since_ns = now
        event = None
        if tip is not None and self.tip_silent:
            self.tip_silent = False
            event = ("tip_tracker_back", "the tip tracker reads the tip again")
        elif tip is None and not self.tip_silent and now - self._tip_since_ns > self._tip_silent_ns:
            self.tip_silent = True
            event = ("tip_tracker_silent", f"no tip tracker reading for {(now - self._tip_since_ns) / 1e6:.0f} ms "
                     f"(ten of its periods): the estimate goes on with the tendons alone")
        age_s = max(0.0, (now - received_ns) / 1e9) if tip is not None else 0.0
        return tip, age_s, event

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Drain the bus and check the reading; faults, silence, non-finite readings and overloads stop.

        Returns the corrected feedback: tensions (4,) [N], excursions (4,) [m], length [m].

        Raises
        ------
        CycleStop
            ``driver_fault``, ``node_silent``, ``bad_feedback`` or ``limit_breach``.
        """
        try:
            self.driver.poll()
            self.driver.check_liveness()
        except DriverFaultError as exc:
            raise CycleStop("driver_fault", str(exc)) from None
        except DriverTimeoutError as exc:
            raise CycleStop("node_silent", str(exc)) from None
        except ForeignFrameError as exc:
            raise CycleStop("foreign_frame", str(exc)) from None
        tensions, excursions, length = self.log_feedback()
        t = tensions.tolist()
        if not (all(map(math.isfinite, t)) and all(map(math.isfinite, excursions.tolist()))
                and math.isfinite(length)):
            raise CycleStop("bad_feedback", f"non-finite feedback: tensions {t} N, "
                            f"excursions {excursions.tolist()} m, length {length} m")
        highest = max(t)
        if highest > self.max_tension_n:
            self.max_tension_n = highest
        if highest > self._max_tension + MEASURED_TENSION_MARGIN_N:
            self.limit_violations += 1
            raise CycleStop("limit_breach", f"measured tension {highest:.2f} N exceeds "
                            f"the robot's {self.robot.max_tension_n:g} N")
        self._check_following(t, length)
        return tensions, excursions, length

    def _check_following(self, tensions: list[float], length: float) -> None:
        """Measured against the last command: outside the window for longer than its time is a fault."""
        sp = self.last_setpoint
        if sp is None:  # nothing commanded since the drives were told to hold what they measure
            self._outside_since_ns = None
            return
        limits = self.following
        commanded = sp.tensions_n.tolist()
        worst_i = max(range(len(tensions)), key=lambda i: abs(tensions[i] - commanded[i]))
        tension_error = abs(tensions[worst_i] - commanded[worst_i])
        length_error = abs(length - float(sp.elongation_m))
        if tension_error <= limits.tension_window_n and length_error <= limits.length_window_m:
            self._outside_since_ns = None
            return
        now = self.clock.now_ns()
        if self._outside_since_ns is None:
            self._outside_since_ns = now
        if now - self._outside_since_ns < self._following_ns:
            return
        if tension_error > limits.tension_window_n:
            what = (f"tendon {worst_i} measured {tensions[worst_i]:.2f} N against {commanded[worst_i]:.2f} N "
                    f"commanded (window {limits.tension_window_n:g} N)")
        else:
            what = (f"length measured {length * 1e3:.3f} mm against {float(sp.elongation_m) * 1e3:.3f} mm "
                    f"commanded (window {limits.length_window_m * 1e3:g} mm)")
        raise CycleStop("following_error", f"following error: {what} for "
                        f"{(now - self._outside_since_ns) / 1e6:.0f} ms (limit {limits.time_s:g} s)")

    # -- sending ------------------------------------------------------------------
    def send(self, setpoint: Any, host_state: Any = None) -> None:
        """Check and send one setpoint (after calibration's pre-compensation), then the heartbeat.

        ``host_state`` is the heartbeat's ``HostState`` (default RUNNING).

        Raises
        ------
        CycleStop
            ``limit_breach``: the setpoint (after calibration) is outside the
            robot's limits. Nothing is sent then.
        """
        length = float(setpoint.elongation_m)
        if self.calibration is not None:
            wanted = length
            tensions_a, length = self.calibration.setpoints_to_drive(np.asarray(setpoint.tensions_n, dtype=float),
                                                                     length)
            tensions = [float(v) for v in tensions_a]
            # The stage's home offset (micrometres) can push a setpoint at a
            # travel limit just past it: hold the limit instead, a true length
            # off by at most that offset. Anything further out is a breach.
            shift = abs(length - wanted) + 1e-9
            if self._min_length - shift <= length < self._min_length:
                length = self._min_length
            elif self._max_length < length <= self._max_length + shift:
                length = self._max_length
        else:
            tensions = setpoint.tensions_n.tolist()
        top = self._max_tension
        # NaN fails every comparison: written so that it is refused.
        if not (all(0.0 <= v <= top for v in tensions) and self._min_length <= length <= self._max_length):
            self.limit_violations += 1
            raise CycleStop("limit_breach", f"setpoint outside the robot's limits: tensions "
                            f"{[round(v, 3) for v in tensions]} N, length {length * 1e3:.3f} mm")
        self.driver.send_setpoints(np.asarray(tensions, dtype=float) if self.calibration is not None
                                   else setpoint.tensions_n, length)
        if host_state is None:
            self.driver.heartbeat()
        else:
            self.driver.heartbeat(host_state)
        self.last_setpoint = setpoint
        self.log.write("/setpoints", self.clock.now_ns(), {
            "t_s": float(setpoint.time_s), "tau": setpoint.tau.tolist(), "tensions_n": tensions,
            "elongation_m": length,
        })

    def follow(self, active: ActiveTrajectory, now_ns: int) -> Any:
        """Sample ``active`` at ``now_ns``, check and send it; returns the setpoint sent."""
        setpoint = active.setpoint(now_ns)
        self.send(setpoint)
        return setpoint
