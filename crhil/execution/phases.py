"""The phases of a run, in order: prepare, connect, enable, approach, verify, execute, ramp.

prepare   load the model, and check that every waypoint is a minimum of
          the energy in the configured world (a rod does not stay on a
          saddle; a rank-mode plan can pass one): otherwise refuse, exit 5,
          before anything is enabled
connect   every drive has sent feedback and a fault-free status (else one
          line, nothing moves)
enable    drives enabled, holding what they measure; feedback is trusted
          only once every drive has reported again since ENABLE
approach  a jerk-limited move from the measured state to the plan's start tau
verify    the measured tensions, length and encoder excursions match the
          plan's start equilibrium (the excursions tell the bar problem's
          two branches apart); otherwise ramp down and refuse, or, with a
          closed loop, plan from where the robot is
execute   the plan's tau path, timed by ruckig, at the control rate, the
          supervisor beside the cycle; then the goal held
ramp      from the current setpoint state to zero tension within the
          robot's rate limits, heartbeat STOPPING (the safe end's first step)

Each waits on the drives with ``wait_for_nodes`` where it waits at all. A
phase that cannot go on raises ``RunStop``; ``crhil.execution.executor``
runs the phases and ends every run the same way.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from crhil.errors import DriverError, DriverFaultError, DriverTimeoutError, ForeignFrameError, LimitError
from crhil.execution.control import CycleStop
from crhil.execution.loop import Tick
from crhil.execution.preflight import check_waypoints
from crhil.execution.stops import RunStop, StopReason, requested_stop
from crhil.model import branches
from crhil.model.stability import Check, StabilityMode
from crhil.trajectory import MotionState, Trajectory, linear_ramp, plan_trajectory, ramp_down

if TYPE_CHECKING:
    from crhil.clock import Clock
    from crhil.execution.control import ControlCycle
    from crhil.execution.executor import ExecutionSettings
    from crhil.execution.loop import FixedRateLoop
    from crhil.execution.plan_view import ExecutionPlan
    from crhil.model import RobotParameters, StaticsModel
    from crhil.records.run_log import RunLogWriter
    from firmware_interface.driver import NodeStatus


class RunPhases:
    """The phases of a run and the helpers they share; ``Executor`` holds the state and runs them."""

    plan: ExecutionPlan
    robot: RobotParameters
    driver: Any
    clock: Clock
    log: RunLogWriter
    stop_event: threading.Event
    settings: ExecutionSettings
    model: StaticsModel
    check: Check
    monitor: Any
    estimator_factory: Callable[..., Any] | None
    _cycle: ControlCycle
    _loop: FixedRateLoop
    _enabled: bool
    _enable_ns: int | None
    _events_seen: set[str]
    _prepared_estimator: Any
    _start_estimate: tuple[np.ndarray, np.ndarray] | None

    def _follow(self, trajectory: Trajectory, phase: str, *, hold_s: float = 0.0, track: bool = False) -> None:
        """Send ``trajectory`` at the control rate, then hold its end (the executor's cycle)."""
        raise NotImplementedError

    # -- what the phases and the executor share ------------------------------------
    def event(self, kind: str, message: str, **extra: Any) -> None:
        """Record an event in the run log at the loop clock's time."""
        self._events_seen.add(kind)
        self.log.event(self.clock.now_ns(), kind, message, **extra)

    _event = event

    def _check_stop(self) -> None:
        if self.stop_event.is_set():
            raise RunStop(*requested_stop(self.stop_event))

    def _measured(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self._cycle.measured()

    def _measured_tau(self) -> np.ndarray:
        tensions, _, length = self._measured()
        return self.robot.net_actuation(tensions, length)

    @property
    def _state(self) -> MotionState:
        """The setpoint state a ramp-down or an approach starts from."""
        return self._cycle.state()

    def _send(self, setpoint: Any, host_state: Any = None) -> None:
        self._cycle.send(setpoint, host_state)

    def _log_feedback(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self._cycle.log_feedback()

    # -- the phases ------------------------------------------------------------------
    def _prepare(self) -> Trajectory:
        """Load and compile what the run needs, and time the plan (from rest at its start)."""
        start_tau = np.asarray(self.plan.taus[0], dtype=float)
        self.model.measure(np.asarray(self.plan.lams[0]), start_tau)  # compiled library loaded
        if self.estimator_factory is not None:
            # Built here, where slow work is harmless (imports, warm-up); the supervisor runs it.
            self._prepared_estimator = self.estimator_factory(self.model, np.asarray(self.plan.lams[0]), start_tau)
        # Every waypoint must pass the check in the configured world: by
        # default a minimum of the energy, since a rod does not stay on a
        # saddle (a rank-mode plan can pass one).
        verdict = check_waypoints(self.model, self.plan.lams, self.plan.taus, self.check)
        if not verdict.ok:
            raise RunStop(StopReason.UNSTABLE_PLAN, f"plan refused before enabling: {verdict.describe()}")
        traj = plan_trajectory(np.asarray(self.plan.taus), self.robot)
        passed = ("a minimum of the energy" if self.check.mode is StabilityMode.ENERGY
                  else "of full rank (rank mode)")
        self._event("prepared", f"plan timed: {len(self.plan.taus)} waypoints, every one {passed}, "
                                f"{traj.duration_s:.2f} s")
        return traj

    def _connect(self) -> None:
        """Wait until every drive has sent feedback and its status (so its fault code is known)."""
        timeout_s = self.settings.connect_timeout_s
        self.wait_for_nodes(
            lambda n: n.last_feedback_ns is not None and n.boot_count is not None, stage="before moving",
            silent=lambda missing: (f"before moving: no feedback and status from {', '.join(missing) or 'every node'} "
                                    f"within {timeout_s:g} s"))
        for node in self.driver.feedback().nodes:
            if node.fault_code:
                raise RunStop(StopReason.DRIVER_FAULT, f"before moving: {node.name} reports fault {node.fault_code}")
        self._event("connected", "every drive answered, fault-free")

    def wait_for_nodes(self, ready: Callable[[NodeStatus], bool], *, stage: str,
                       silent: Callable[[list[str]], str], heartbeat: bool = False) -> None:
        """Poll at the control rate until every node is ``ready`` and the feedback is finite.

        ``ready(node)`` is asked of each node's ``NodeStatus``; a
        heartbeat is sent after each poll with ``heartbeat``. A drive fault
        stops the run (``driver_fault``, its message after ``stage``), and so
        does a node not ready within ``connect_timeout_s`` (``node_silent``,
        ``silent(names)`` its message), as does a stop request.
        """
        deadline = self.clock.now_ns() + int(self.settings.connect_timeout_s * 1e9)
        period = int(1e9 / self.settings.rate_hz)
        while True:
            self._check_stop()
            try:
                self.driver.poll()
            except DriverFaultError as exc:
                raise RunStop(StopReason.DRIVER_FAULT, f"{stage}: {exc}") from None
            if heartbeat:
                self.driver.heartbeat()
            waiting = [n.name for n in self.driver.feedback().nodes if not ready(n)]
            if not waiting and self._finite_feedback():
                return
            if self.clock.now_ns() >= deadline:
                raise RunStop(StopReason.NODE_SILENT, silent(waiting))
            self.clock.sleep_until(self.clock.now_ns() + period)

    def _finite_feedback(self) -> bool:
        tensions, excursions, length = self._measured()
        return bool(np.all(np.isfinite(tensions)) and np.all(np.isfinite(excursions)) and math.isfinite(length))

    def _hold_measured(self) -> None:
        """Make the measured state (at rest) the setpoint state a ramp-down starts from."""
        self._cycle.hold(MotionState.at_rest(np.clip(self._measured_tau(), self.robot.tau_lower,
                                                      self.robot.tau_upper)))

    def _enable(self) -> None:
        """ENABLE the drives, then trust their feedback once every node has reported since."""
        # The drives hold what they measure once enabled: a stop from here on
        # ramps down from that state (measured before ENABLE, all finite).
        self._hold_measured()
        self._enable_ns = self.clock.now_ns()
        self._enabled = True
        try:
            self.driver.enable()
        except DriverTimeoutError as exc:
            raise RunStop(StopReason.NODE_SILENT, f"enabling the drives failed: {exc}") from None
        except ForeignFrameError as exc:
            raise RunStop(StopReason.FOREIGN_FRAME, f"enabling the drives failed: {exc}") from None
        except DriverError as exc:
            raise RunStop(StopReason.DRIVER_FAULT, f"enabling the drives failed: {exc}") from None
        self._event("enabled", "drives enabled")
        self._await_feedback()

    def _await_feedback(self) -> None:
        """Hold (heartbeat only) until every node has sent feedback since ENABLE; only then trust it."""
        from firmware_interface.protocol import DriveState

        enable_ns = self._enable_ns if self._enable_ns is not None else self.clock.now_ns()
        timeout_s = self.settings.connect_timeout_s
        self.wait_for_nodes(
            lambda n: (n.last_feedback_ns is not None and n.last_feedback_ns > enable_ns
                       and n.state is DriveState.ENABLED),
            stage="after enabling", heartbeat=True,
            silent=lambda stale: f"after enabling: no feedback from {', '.join(stale)} within {timeout_s:g} s")
        self._log_feedback()
        self._hold_measured()
        self._event("feedback_trusted", "every node has reported since ENABLE")

    def _approach(self) -> None:
        here = self._state.position
        target = np.asarray(self.plan.taus[0], dtype=float)
        traj = plan_trajectory(np.vstack([here, target]), self.robot)
        self._event("approach", f"moving to the plan's start, {traj.duration_s:.2f} s")
        self._follow(traj, "approach", hold_s=self.settings.settle_s)

    def _execute(self, traj: Trajectory) -> None:
        """The plan's tau path at the control rate, the supervisor beside the cycle, then the goal held."""
        self._event("execute", f"plan: {len(self.plan.taus)} waypoints, {traj.duration_s:.2f} s")
        self._follow(traj, "execute", hold_s=self.settings.settle_s, track=True)

    def _verify_start(self) -> bool:
        """Whether the robot is elsewhere than the plan's start and the monitor will plan from
        where it is (True); a mismatch without a closed loop to plan it stops the run (exit 5)."""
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
            why = "; ".join(problems)
            start_elsewhere = getattr(self.monitor, "start_elsewhere", None)
            found = self._measured_start(excursions, length, tensions) if start_elsewhere is not None else None
            if self.estimator_factory is None or found is None:
                raise RunStop(StopReason.START_MISMATCH, "measured state does not match the plan's start: " + why)
            # Start where the robot is: the estimator starts there, and the monitor plans from it.
            self._start_estimate = found
            start_elsewhere(why)
            self._event("start_elsewhere", f"measured state does not match the plan's start ({why}): planning from "
                        "where the robot is", lam=found[0].tolist(), tau=found[1].tolist())
            return True
        self._event("start_verified", "measured state matches the plan's start",
                    excursion_error_um=float(np.max(de) * 1e6))
        return False

    def _measured_start(self, excursions: np.ndarray, length: float,
                        tensions: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The usable equilibrium at the measured tau whose excursions fit the readings best (the
        plan's waypoints and free space as seeds), as (lambda, tau); None if there is none."""
        tau = self.robot.net_actuation(tensions, length, within_limits=True)
        found = branches.equilibria_at(self.model, tau, [None, *np.asarray(self.plan.lams, dtype=float)],
                                       Check(self.check.mode, explain=False))
        best: tuple[float, np.ndarray] | None = None
        for eq in found.values():
            misfit = float(np.linalg.norm(excursions - self.model.measure(eq.lam, tau).tendon_excursions_m))
            if best is None or misfit < best[0]:
                best = (misfit, eq.lam)
        return None if best is None else (best[1], tau)

    def _better_branch(self, tau: np.ndarray, excursions: np.ndarray, fit_m: float) -> float | None:
        """Tip x [m] of an equilibrium at ``tau`` other than the plan's start that
        explains the measured excursions better, or None.

        Only an equilibrium ``check`` accepts counts: readings that happen
        to fit a saddle do not put the robot on it.
        """
        usable = Check(self.check.mode, explain=False)
        start_lam = np.asarray(self.plan.lams[0], dtype=float)
        lams = np.asarray(self.plan.lams, dtype=float)
        # A few seeds, not every waypoint: this runs while the drives hold.
        picks = sorted({len(lams) // 3, (2 * len(lams)) // 3, len(lams) - 1} - {0})
        for eq in branches.equilibria_at(self.model, tau, [None, *lams[picks]], usable).values():
            if np.linalg.norm(eq.lam - start_lam) < 1e-3 * max(1.0, np.linalg.norm(start_lam)):
                continue
            e = self.model.measure(eq.lam, tau).tendon_excursions_m
            if np.linalg.norm(excursions - e) < fit_m:
                return float(eq.tip_position_m[0])
        return None

    def _ramp_down(self) -> str | None:
        """Bring the robot to zero tension from the current setpoint state; never raises.

        Heartbeat STOPPING on every cycle, feedback logged; faults and silent
        nodes do not stop it (the drives that still listen are ramped). If
        ruckig gives no ramp, or the ramp aborts, a straight ramp at the
        robot's tension rate limit takes over from the last setpoint sent
        (``linear_ramp``). Returns why the planned ramp failed and how the
        straight one went, or None.
        """
        try:
            traj: Any = ramp_down(self._state, self.robot)
        except Exception as exc:  # noqa: BLE001 — the drives must still reach zero tension
            failure = f"no ramp-down trajectory: {exc}"
        else:
            self._event("ramp_down", f"ramping to a safe state, {traj.duration_s:.2f} s")
            aborted = self._run_ramp(traj)
            if aborted is None:
                return None
            failure = f"ramp-down aborted: {aborted}"
        fallback = linear_ramp(self._state, self.robot)
        self._event("ramp_failed", f"{failure}; a straight ramp to zero tension at "
                    f"{self.robot.max_tension_rate_n_per_s:g} N/s instead, {fallback.duration_s:.2f} s")
        if "ramp_down" not in self._events_seen:
            self._event("ramp_down", f"ramping to a safe state (straight ramp), {fallback.duration_s:.2f} s")
        again = self._run_ramp(fallback)
        if again is not None:
            self._event("ramp_failed", f"the straight ramp aborted too: {again}; disabling the drives")
            return f"{failure}; the straight ramp aborted too: {again}"
        return f"{failure}; a straight ramp at {self.robot.max_tension_rate_n_per_s:g} N/s brought the tensions to zero"

    def _run_ramp(self, traj: Any) -> str | None:
        """Send ``traj`` with heartbeat STOPPING at the control rate; why it stopped early, or None."""
        from firmware_interface.protocol import HostState

        start_ns = self.clock.now_ns()
        refused: list[str] = []

        def step(tick: Tick) -> bool:
            try:
                self.driver.poll()
            except DriverError:
                pass  # keep ramping the drives that still listen
            self._log_feedback()
            t_s = (tick.now_ns - start_ns) / 1e9
            setpoint = traj.at_time(min(t_s, traj.duration_s))
            try:
                self._send(setpoint, HostState.STOPPING)
            except (CycleStop, DriverError, LimitError) as exc:
                self._event("ramp_setpoint_refused", str(exc))
                refused.append(f"setpoint refused: {exc}")
                return False
            return t_s < traj.duration_s + 0.05

        try:
            self._loop.run(step)
        except Exception as exc:  # noqa: BLE001 — the drives must still be disabled
            return f"{type(exc).__name__}: {exc}"
        return refused[0] if refused else None
