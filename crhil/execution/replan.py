"""Chart monitor and local replanning during execution.

Every estimator update, the monitor asks which of the plan's charts holds
the estimate x = (lambda, tau), with the paper's criteria (||Phi_c y||_M <= R,
||phi_c(y) - x||_M <= epsilon and the neighbour half-spaces; the planner's
own tests, through ``crhil.planning.path_charts.locate``). It first tries
the current chart, then the charts of the path ahead (in path order).
Charts are keyed by (generation, id): the plan's are generation 0, the
n-th local replan's generation n. When the estimate is in none
of them, it has left the configurations the plan assumed: the monitor plans
locally with AtlasRRT* from the estimated equilibrium to the remaining path
(any later path node, or the goal) under a work budget (tree nodes and
samples), and hands the executor a new trajectory, re-timed by ruckig from the current setpoint
state so the motion stays smooth. A replan that fails holds the robot
(a trajectory to rest at the current setpoint), waits, and retries; after
``max_attempts`` failures in a row execution stops with a clear reason. A
streak of failures ends only with a replan that lands or with progress past
the path node where it began: an estimate that drifts back into a chart
while the robot is held resumes the path, but a robot that leaves the
charts again before it gets further is the same failure, not a new one
(else hold and resume could take turns without end).

The monitor also looks ahead: each new world estimate that explains its
readings follows the next ``look_ahead`` path nodes from the estimate in
the estimated world, and where a segment ends there (a fold, a collision)
the next estimate replans to the path beyond it, before the robot snaps
across. At the path's end it aims at the goal's tip in the estimated world
(``crhil.execution.goal``). A start elsewhere than the plan's is read
first (the identification motion) and planned from.

The budget that decides a replan's outcome is work, never wall time, so a
run on the simulated clock does the same thing on any machine, however
busy. The monitor runs in the supervisor (``crhil.execution.supervisor``),
off the control cycle; on a real clock its output must still be there by
the supervisor's stated latency, so a wall-time cap (``wall_time_cap_s``)
bounds a local plan as well; when the cap ends a replan the event says so
(``deadline_hit``), and the monitor counts it (``deadline_hits``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.stats import chi2

from crhil.errors import CrhilError
from crhil.execution.plan_view import ExecutionPlan
from crhil.model import StaticsModel, branches
from crhil.model.stability import Check
from crhil.planning import path_charts
from crhil.planning.atlas import Chart, ChartKey
from crhil.trajectory import MotionState, Trajectory, plan_trajectory


class ReplanFailed(CrhilError):
    """Local replanning failed ``max_attempts`` times in a row."""

    exit_code = 6
    reason = "replan_failed"


class NoPathFromStart(ReplanFailed):
    """The robot is not at the plan's start, and no path from where it is reaches the goal."""

    exit_code = 5
    reason = "start_mismatch"


@dataclass(frozen=True, slots=True, kw_only=True)
class ReplanSettings:
    """Tuning of the monitor and the local planner.

    Attributes
    ----------
    max_nodes
        Node budget of one local plan (the budget that decides).
    max_samples
        Sample budget of one local plan (guards against a region where every
        extension fails).
    wall_time_cap_s
        Real clock only: a safety cap on one local plan's wall time [s]
        (None: no cap). The plan runs in the supervisor, whose output is
        due within its latency (``ExecutionSettings.supervisor_latency_s``),
        so the cap stays below that. Never applied on a simulated clock.
    max_attempts
        Failed replans in a row before execution stops: with no replan landing
        between them and no progress past the path node where the first failed.
    retry_after_s
        Hold time between failed attempts.
    cooldown_s
        After a replan, the estimate gets this long to settle into the new charts.
    max_replans
        Replans per run; beyond it the monitor only logs departures.
    goals_ahead
        How many later path nodes (plus the goal) a local plan may rejoin.
    aim_within_mm
        At the path's end, the estimated world's predicted tip may miss the
        goal by this much before the monitor aims again (a quarter of the
        default goal tolerance: the estimate's own sigma needs the rest).
    max_aims
        Corrections toward the goal per run.
    identify_fraction
        At a start elsewhere than the plan's, in contact: the identification
        motion's amplitude, as a fraction of the tension limit (1.1 N at 70
        N), on each differential tension in turn, both ways. It moves the
        excursions by tens of micrometres there, far above the encoders'
        noise, so the world is estimated from readings at several actuations
        before a plan is made in it; 0 plans from the first estimate.
    look_ahead
        Path nodes ahead of the estimate that each new world estimate follows
        in the estimated world (``ChartMonitor`` replans before the robot
        reaches a segment that ends there: a fold the robot would snap
        across, or a collision). About 3 s of a plan's motion, at ~25 ms of
        continuation.
    observed_clearance_m
        Plans made in the estimated world give the robot's estimated shape
        this clearance from every solid core (see
        ``crhil.estimation.world.free_where_observed``): the robot is where
        it is, so no core is larger than its shape allows. 0.1 mm is about
        3 sigma of the estimated tip.
    """

    max_nodes: int = 60
    max_samples: int = 240
    wall_time_cap_s: float | None = 0.1
    max_attempts: int = 3
    retry_after_s: float = 0.2
    cooldown_s: float = 0.5
    max_replans: int = 5
    goals_ahead: int = 6
    aim_within_mm: float = 0.25
    max_aims: int = 4
    look_ahead: int = 6
    identify_fraction: float = 1.0 / 64.0
    observed_clearance_m: float = 1.0e-4


# A replan's start may sit this far (squared Mahalanobis, lambda's 6 dof) from the estimate: the
# chi-square's 1e-4 tail.
_START_GATE = float(chi2.ppf(1.0 - 1e-4, 6))
# The path ahead is followed in this many equal steps per segment (halved where one fails).
_LOOK_SETTINGS = branches.FollowSettings(steps=4)
# On one path node, the path ahead is followed again after this many world estimates (1 s at 10 Hz).
_LOOK_EVERY = 10


class _Target:
    """A goal for the planner (tau and the lambda that picks its branch)."""

    def __init__(self, lam: np.ndarray, tau: np.ndarray) -> None:
        self.lam = np.asarray(lam, dtype=float)
        self.tau = np.asarray(tau, dtype=float)


class ChartMonitor:
    """Tracks the estimate's chart; replans when it leaves them all.

    ``on_estimate(t_s, update, state)`` returns a new trajectory (replan or
    hold) or None; it raises ``ReplanFailed`` after too many failures.

    Parameters
    ----------
    realtime
        The loop runs on a real clock: apply ``settings.wall_time_cap_s``.
        Otherwise (simulated clock, benchmarks, tests) only the work budget
        bounds a replan, and its outcome depends on nothing but its inputs.
    check
        Which equilibria a local plan may start from and pass through (its
        mode is the local planner's stability); None: the energy check, since
        the robot cannot rest on a saddle whatever the plan's mode.
    """

    def __init__(self, plan: ExecutionPlan, model: StaticsModel, event: Any = None,
                 settings: ReplanSettings | None = None, *, realtime: bool = False,
                 check: Check | None = None) -> None:
        from crhil.planning import default_config

        self.settings = settings or ReplanSettings()
        self.model = model
        self._sink = event
        self.robot = plan.robot
        self.metric = plan.metric
        # The plan's charts are generation 0; the n-th replan's are generation n.
        self._set_path(plan.lams, plan.taus, [(0, int(c)) for c in plan.chart_ids],
                       {(0, int(cid)): replace(c, generation=0) for cid, c in plan.charts.items()})
        self.current: ChartKey | None = self.chart_ids[0] if self.chart_ids else None
        self.goal_tip = np.asarray(plan.tips[-1], dtype=float)
        self._goal = _Target(plan.lams[-1], plan.taus[-1])  # the goal's branch
        # Corrections toward the goal in the estimated world; after the first, the path
        # is a straight continuation there, checked as it is made, not a chart of the plan.
        self.aims = 0
        # The world the estimator estimated (the file's until it does): replans are made in it.
        self.world_model = model
        # The robot is not at the plan's start (another branch, or excursions off): the
        # first estimate plans from where it is to the goal (``start_elsewhere``).
        self._from_start: str | None = None
        # The identification motion at a start elsewhere: the tau it returns to, once begun.
        self._identify_at: np.ndarray | None = None
        self._identified = False
        self.replans = 0
        self.failures = 0
        # After a failed replan the robot holds; it resumes the path when the
        # estimate is back in the plan's charts, or a retry lands.
        self.holding = False
        self.plan_ms: list[float] = []
        self.realtime = realtime
        self.deadline_hits = 0
        self._quiet_until_s = -1.0
        # The world estimate (its update count) and path node the path ahead was last followed from.
        self._looked: tuple[int, int] | None = None
        self._rng = np.random.default_rng(0)
        self._config = default_config(
            "atlas-rrt-star", max_nodes=self.settings.max_nodes, max_samples=self.settings.max_samples,
            time_limit_s=self.settings.wall_time_cap_s if realtime else None, stop_at_first_path=True,
            stability=(Check() if check is None else check).mode.value,
        )
        # The start search decides as the local planner will (in its inner-loop form).
        self.check = self._config.check
        # A whole plan (from a start elsewhere) is planned as the plan itself was: its planner
        # and settings, stopped at the first path, bounded by the same real-clock cap.
        self._whole_config = _whole_plan_config(plan, self._config)

    def _set_path(self, lams: np.ndarray, taus: np.ndarray, chart_ids: list[ChartKey],
                  charts: dict[ChartKey, Chart]) -> None:
        self.lams = np.asarray(lams, dtype=float)
        self.taus = np.asarray(taus, dtype=float)
        self.chart_ids = list(chart_ids)
        self.charts = dict(charts)
        self._progress = 0
        # The path node where the streak of failed replans began: only progress past it, a
        # replan that lands or a new path ends the streak.
        self._failed_at = -1
        self._ahead_fails_at: int | None = None  # the path node the look ahead found unreachable
        self._ahead_quiet_before = 0  # no look ahead before the estimate reaches this node
        self._lam_cov: np.ndarray | None = None  # the last estimate's Cov(lambda)

    def events_to(self, sink: Any) -> None:
        """Send the monitor's events to ``sink(kind, message, **extra)`` from now on."""
        self._sink = sink

    def _event(self, kind: str, message: str, **extra: Any) -> None:
        if self._sink is not None:
            self._sink(kind, message, **extra)

    def _progress_index(self, x: np.ndarray) -> int:
        """How far along the path the estimate is: the waypoint nearest it in (lambda, tau),
        among those not behind the progress already made.

        Nearest in tau alone cannot tell two branches at one tau apart (a
        path whose start and goal share tau), and the nearest of all
        waypoints can jump back to the start; progress only moves forward.
        """
        if self.metric is not None:
            d = np.linalg.norm((np.hstack([self.lams, self.taus]) - x)[self._progress:] * self.metric.sqrt, axis=1)
        else:
            scale = np.array([1.0, 1.0, 1e3])
            d = np.linalg.norm((self.taus - x[6:])[self._progress:] * scale, axis=1)
        self._progress += int(np.argmin(d))
        return self._progress

    def locate(self, x: np.ndarray, progress: int) -> ChartKey | None:
        """The chart holding ``x``: the current one, else one ahead on the path (``path_charts.locate``)."""
        if self.metric is None or not self.charts:
            return None
        order = ([] if self.current is None else [self.current]) + self.chart_ids[progress:]
        return path_charts.locate(self.charts, order, x, self.metric)

    def start_elsewhere(self, why: str) -> None:
        """The measured start disagrees with the plan's (``why``): hold, and plan from the first
        estimate to the goal; refuse (``NoPathFromStart``) only when no such path is found."""
        self._from_start = why
        self.holding = True

    def on_estimate(self, t_s: float, update: Any, state: MotionState) -> Trajectory | None:
        x = np.concatenate([np.asarray(update.lam, dtype=float), np.asarray(update.tau, dtype=float)])
        covariance = getattr(update, "covariance", None)
        self._lam_cov = None if covariance is None else np.asarray(covariance, dtype=float)[:6, :6]
        if self._from_start is not None:
            world = getattr(update, "world", None)
            model = world.model if world is not None else self.world_model
            if not self._identified:
                identifying = self._identify(x, model, state)
                if identifying is not None or not self._identified:
                    return identifying
            return self._plan_from_start(t_s, x, model, state)
        world = getattr(update, "world", None)
        if world is not None:
            self.world_model = world.model
        if (world is not None and self.aims < self.settings.max_aims and t_s >= self._quiet_until_s
                and not self.holding and self._at_end(state)):
            aimed = self._aim(t_s, update, world.model, state)
            if aimed is not None:
                return aimed
        if self.aims:
            return None
        progress = self._progress_index(x)
        cid = self.locate(x, progress)
        if cid is not None:
            if cid != self.current:
                self._event("chart", f"estimate entered chart {_named(cid)}", chart=cid[1], generation=cid[0])
            self.current = cid
            if progress > self._failed_at:
                self.failures = 0
            if self.holding:
                self.holding = False
                self._event("resume", f"estimate back in chart {cid}: resuming the path at node {progress}")
                return plan_trajectory(np.vstack([state.position, self.taus[progress:]]), self.robot, start=state)
            if self._ahead_fails_at is not None:
                # The look ahead's replan, one estimate after it (the two would not fit in one
                # supervisor latency on a real clock).
                first_join, self._ahead_fails_at = self._ahead_fails_at, None
                return self._replan(t_s, x, progress, state, first_join=max(first_join, progress + 1))
            if world is not None and t_s >= self._quiet_until_s and self.replans < self.settings.max_replans:
                self._look_ahead(x, progress, world)
            return None
        if t_s < self._quiet_until_s or not self.charts:
            return None
        if self.replans >= self.settings.max_replans:
            self._event("left_chart", "estimate left the plan's charts; replan limit reached, continuing")
            self._quiet_until_s = t_s + self.settings.cooldown_s
            return None
        self._event("left_chart", f"estimate left chart {_named(self.current)} and is in none ahead",
                    lam=x[:6].tolist(), tau=x[6:].tolist())
        return self._replan(t_s, x, progress, state)

    def _look_ahead(self, x: np.ndarray, progress: int, world: Any) -> None:
        """Follow the next ``look_ahead`` path nodes in the estimated world from the estimate; where a
        segment ends there (a fold, a collision), the next estimate replans from where the robot is
        to the path beyond it.

        The chart monitor sees a departure only once the robot has made it:
        a fold the world moved onto the path is crossed by a snap to
        another branch, which no replan may undo. Done once per new world
        estimate and path node, with no event while the path holds, and
        only from a world estimate that explains its readings (``accepted``)
        and an equilibrium there in the estimate's chart: a world that does
        not have the robot's branch would start the plan on another one.
        """
        if world.status != "accepted" or progress < self._ahead_quiet_before:
            return
        key = (int(world.updates), progress)
        if self._looked is not None and key[0] == self._looked[0]:
            return
        if self._looked is not None and key[1] == self._looked[1] and key[0] < self._looked[0] + _LOOK_EVERY:
            return
        self._looked = key
        last = len(self.taus) - 1
        if progress >= last:
            return  # at the end: the aim's work
        from crhil.estimation.world import free_where_observed

        here = self._clamped(x)
        model, _ = free_where_observed(world.model, here, self.settings.observed_clearance_m)
        eq = model.solve(here.tau, here.lam)
        if (not eq.converged or not self.check(model, eq).ok or self.current is None or self.metric is None
                or path_charts.locate(self.charts, [self.current], np.concatenate([eq.lam, eq.tau]),
                                      self.metric) is None):
            return  # not on a usable equilibrium of the estimate's chart: the charts decide
        for k in range(progress + 1, min(last, progress + self.settings.look_ahead) + 1):
            followed = branches.follow(model, eq, self.taus[k], self.check, settings=_LOOK_SETTINGS)
            if followed.outcome is not branches.Outcome.REACHED:
                self._event("look_ahead", f"in the estimated world the path ends on its way to node {k} "
                            f"({followed.outcome.value}{': ' + followed.reason if followed.reason else ''}): "
                            "replanning from here past it", node=k, outcome=followed.outcome.value)
                self._ahead_fails_at = k
                return
            eq = followed.states[-1]

    def _replan(self, t_s: float, x: np.ndarray, progress: int, state: MotionState,
                first_join: int | None = None) -> Trajectory | None:
        """A local plan from the estimate to a path node ahead (from ``first_join`` on, if given)
        or the goal.

        With ``first_join`` it is the look ahead's: advice, not a departure. Only the nodes
        usable in the estimated world are its goals, and when none is, or no plan is found, the
        path is kept (an event says so; the robot does not hold, and nothing counts as a failed
        replan): the estimate is still on it, and the charts and the aim answer what follows.
        """
        from crhil.planning import plan

        self._ahead_fails_at = None
        advisory = first_join is not None
        s = self.settings
        last = len(self.taus) - 1
        first = min(max(progress + 1, first_join or 0), last)
        ahead = sorted({*range(first, last, max(1, (last - first) // s.goals_ahead)), last})
        goals = [_Target(self.lams[i], self.taus[i]) for i in ahead]
        model = self._observed_free(self.world_model, self._clamped(x))
        start = self._valid_start(x, model)
        if not self._near_estimate(start.lam, x[:6]):
            # The estimated world has no usable equilibrium near the estimate at its tau (that
            # world lacks the robot's branch there): a plan from what it has would start where
            # the robot is not. The path goes on; the charts and the next world estimates decide.
            self._quiet_until_s = t_s + s.cooldown_s
            self._event("replan_deferred", "the estimated world has no usable equilibrium near the estimate: "
                        "not planning from there; following the path")
            return None
        joins = list(ahead)
        aimed_goal: _Target | None = None
        if ahead[-1] == last:
            # The goal is a configuration: in the estimated world the path's last tau may put the
            # tip elsewhere, or not be usable there at all (an object nearer than its file). The
            # equilibrium on the goal's branch whose tip is the goal's, there, is a goal too.
            from crhil.execution.goal import goal_search

            aimed = goal_search(model, self.goal_tip, self.lams[last], self.taus[last], self.check)
            if aimed is not None:
                aimed_goal = _Target(aimed.lam, aimed.tau)
                goals.append(aimed_goal)
                joins.append(last)
        if advisory:
            usable = [k for k, g in enumerate(goals) if self.check(model, model.solve(g.tau, g.lam)).ok]
            goals, joins = [goals[k] for k in usable], [joins[k] for k in usable]
            if not goals:
                self._keep_path(first, "no node beyond it is usable in the estimated world")
                return None
            if first == last and aimed_goal is not None and aimed_goal in goals:
                hop = self._straight_to_goal(t_s, start, aimed_goal, model, state)
                if hop is not None:
                    return hop
        # The wall clock is read here only to report the cost (plan_ms, the
        # events); it reaches the planner only as the real-clock cap.
        t0 = time.perf_counter()
        result = plan(model, start, goals, self._config, rng=self._rng,
                      clock=time.perf_counter if self.realtime else None)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        self.plan_ms.append(elapsed_ms)
        deadline_hit = result.stats.deadline_hit
        if deadline_hit:
            self.deadline_hits += 1
        if not result.success:
            why = (f"hit the real-clock cap of {(self._config.time_limit_s or 0.0) * 1e3:g} ms" if deadline_hit
                   else f"{result.status.value} after {len(result.tree)} nodes, {result.stats.samples} samples")
            if advisory:
                self._keep_path(first, f"no local plan past it ({why}, {elapsed_ms:.0f} ms)")
                return None
            if self.failures == 0:
                self._failed_at = progress
            self.failures += 1
            self._event("replan_failed", f"local replan {why} ({elapsed_ms:.0f} ms)"
                        + (f": {result.message}" if result.message else ""), attempt=self.failures,
                        status=result.status.value, deadline_hit=deadline_hit,
                        nodes=len(result.tree), samples=result.stats.samples)
            if self.failures >= s.max_attempts:
                raise ReplanFailed(f"local replanning failed {self.failures} times in a row, the robot not past "
                                   f"path node {self._failed_at} between them (last: {result.status.value})")
            self._quiet_until_s = t_s + s.retry_after_s
            self.holding = True
            return plan_trajectory(np.vstack([state.position, state.position]), self.robot, start=state)
        self.failures = 0
        self.holding = False
        self.replans += 1
        joined = joins[result.goal_index]
        new_lams = np.vstack([[w.lam for w in result.path], self.lams[joined + 1:]])
        new_taus = np.vstack([[w.tau for w in result.path], self.taus[joined + 1:]])
        generation = self.replans
        new_ids = [(generation, w.chart_id) for w in result.path] + self.chart_ids[joined + 1:]
        charts = dict(self.charts)
        for chart in result.charts:
            charts[(generation, chart.chart_id)] = replace(chart, generation=generation)
        self._set_path(new_lams, new_taus, new_ids, charts)
        self.current = new_ids[0]
        self._quiet_until_s = t_s + s.cooldown_s
        self._event("replan", f"local replan in {elapsed_ms:.0f} ms rejoins path node {joined}",
                    elapsed_ms=elapsed_ms, nodes=len(result.tree), samples=result.stats.samples, rejoin=joined)
        return plan_trajectory(np.vstack([state.position, new_taus]), self.robot, start=state)


    def _straight_to_goal(self, t_s: float, start: _Target, goal: _Target, model: StaticsModel,
                          state: MotionState) -> Trajectory | None:
        """The goal's equilibrium in the estimated world straight from the start, if the straight
        way there stays on usable equilibria: an aim made on the path's last segment, before its
        end (the charts of the path no longer hold; the aims that follow at its end judge the
        rest)."""
        from crhil.execution.goal import straight_path_ok

        here = model.solve(start.tau, start.lam)
        if not here.converged or not straight_path_ok(model, here, goal.tau, self.check):
            return None
        self.aims += 1
        self.replans += 1
        self._set_path(np.vstack([here.lam, goal.lam]), np.vstack([state.position, goal.tau]),
                       [self.current or (0, -1)] * 2, self.charts)
        self._quiet_until_s = t_s + self.settings.cooldown_s
        self._event("aim", "ahead of the path's end, the goal's equilibrium in the estimated world is a straight, "
                    f"usable way from here: moving to tau ({goal.tau[0]:+.2f} N, {goal.tau[1]:+.2f} N, "
                    f"{goal.tau[2] * 1e3:.2f} mm)", tau=goal.tau.tolist())
        return plan_trajectory(np.vstack([state.position, goal.tau]), self.robot, start=state)

    def _near_estimate(self, lam: np.ndarray, estimate: np.ndarray) -> bool:
        """Whether a plan's start ``lam`` is within the estimate's own uncertainty of it (chi-square,
        6 dof, 1e-4 tail): Newton in a wrong world can land on the other branch."""
        if self._lam_cov is None:
            return True
        d = np.asarray(lam, dtype=float) - estimate
        try:
            return float(d @ np.linalg.solve(self._lam_cov, d)) <= _START_GATE
        except np.linalg.LinAlgError:
            return True

    def _keep_path(self, node: int, why: str) -> None:
        """The look ahead's replan found nothing better: follow the path, and look ahead again once
        the estimate has passed ``node``."""
        self._ahead_quiet_before = node
        self._event("look_ahead_kept", f"{why}: following the path", node=node)

    def _identify(self, x: np.ndarray, model: StaticsModel, state: MotionState) -> Trajectory | None:
        """The identification motion at a start elsewhere: each differential tension in turn by
        +-``identify_fraction`` of the limit and back, along usable equilibria of the estimated
        world, so the world is read at several actuations before a plan is made in it.

        Returns the motion's trajectory when it begins, then None while it runs; it is done
        (``_identified``) once the setpoints rest again where it began. Skipped in free space,
        where no object's parameter moves the readings, and where no such move stays usable.
        """
        from crhil.execution.goal import straight_path_ok

        robot = self.robot
        if self._identify_at is not None:
            self._identified = _rests_at(state, self._identify_at)
            return None
        self._identified = True
        here_t = self._clamped(x)
        here = model.solve(here_t.tau, here_t.lam)
        amplitude = self.settings.identify_fraction * robot.max_tension_n
        if amplitude <= 0.0 or not here.converged or not self.check(model, here).ok:
            return None
        if not any(here.clearance_m < ob.field_radius_m - ob.radius_m for ob in model.world.obstacles):
            return None  # in free space: the readings say nothing of the world here
        waypoints = [here.tau]
        for axis in (0, 1):
            for sign in (1.0, -1.0):
                to = here.tau.copy()
                to[axis] += sign * amplitude
                to = np.clip(to, robot.tau_lower, robot.tau_upper)
                if straight_path_ok(model, here, to, self.check):
                    waypoints += [to, here.tau]
        if len(waypoints) == 1:
            return None
        self._identified = False
        self._identify_at = here.tau.copy()
        self._event("identify", f"the robot is not at the plan's start: moving each differential tension by "
                    f"+-{amplitude:.2f} N about where it is, to estimate the world before planning from there "
                    f"({(len(waypoints) - 1) // 2} moves)", amplitude_n=amplitude, moves=(len(waypoints) - 1) // 2)
        return plan_trajectory(np.vstack([state.position, *waypoints]), robot, start=state)

    def _plan_from_start(self, t_s: float, x: np.ndarray, model: StaticsModel, state: MotionState) -> Trajectory:
        """A whole plan, from the estimated start to the plan's goal (on its branch)."""
        from crhil.planning import plan

        why, self._from_start = self._from_start, None
        model = self._observed_free(model, self._clamped(x))
        start = self._valid_start(x, model)
        t0 = time.perf_counter()
        result = plan(model, start, [self._goal], self._whole_config, rng=self._rng,
                      clock=time.perf_counter if self.realtime else None)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        if not result.success:
            raise NoPathFromStart(f"measured state does not match the plan's start ({why}), and no path from where "
                                  f"the robot is to the goal was found ({result.status.value} after "
                                  f"{len(result.tree)} nodes)")
        self.replans += 1
        generation = self.replans
        charts = dict(self.charts)
        for chart in result.charts:
            charts[(generation, chart.chart_id)] = replace(chart, generation=generation)
        self._set_path(np.array([w.lam for w in result.path]), np.array([w.tau for w in result.path]),
                       [(generation, w.chart_id) for w in result.path], charts)
        self.current = self.chart_ids[0]
        self.holding = False
        self._quiet_until_s = t_s + self.settings.cooldown_s
        self._event("replan", f"the robot is not at the plan's start ({why}): a plan from where it is reaches the "
                              f"goal ({elapsed_ms:.0f} ms, {len(result.path)} waypoints)",
                    elapsed_ms=elapsed_ms, nodes=len(result.tree), samples=result.stats.samples, rejoin=-1)
        return plan_trajectory(np.vstack([state.position, self.taus]), self.robot, start=state)

    def _at_end(self, state: MotionState) -> bool:
        """The setpoints have reached the path's end and rest there."""
        return _rests_at(state, self.taus[-1])

    def _aim(self, t_s: float, update: Any, model: StaticsModel, state: MotionState) -> Trajectory | None:
        """At the path's end: when the estimated world puts the tip off the goal, move to the
        actuation that puts it on the goal there (the goal is a configuration, not a tau)."""
        from crhil.execution.goal import goal_actuation, goal_search, straight_path_ok

        s = self.settings
        # At the setpoint the drives hold (the estimate's tau carries its noise, and between world
        # corrections the EKF's tau leans on the excursions).
        here = model.solve(np.clip(state.position, self.robot.tau_lower, self.robot.tau_upper), update.lam)
        if not here.converged:
            return None
        miss_mm = float(np.linalg.norm(here.tip_position_m - self.goal_tip) * 1e3)
        if miss_mm <= s.aim_within_mm:
            return None
        self._quiet_until_s = t_s + s.cooldown_s
        model = self._observed_free(model, here)
        target = goal_actuation(model, self.goal_tip, here.lam, here.tau)
        why = None
        if target is None:
            why = "no actuation on this branch puts the tip on the goal in the estimated world"
        elif not self.check(model, target).ok:
            why = f"the equilibrium that reaches the goal there is not usable ({self.check(model, target).reason})"
        elif not straight_path_ok(model, here, target.tau, self.check):
            why = "the straight way there leaves the usable equilibria"
        if why is not None:
            self.aims += 1
            # Not from here: the goal on its own branch in the estimated world, planned to.
            goal = goal_search(model, self.goal_tip, self._goal.lam, self._goal.tau, self.check)
            if goal is None:
                self._event("aim_failed", f"the estimated world puts the tip {miss_mm:.2f} mm from the goal; {why}, "
                            "and none on the goal's branch does", predicted_miss_mm=miss_mm)
                return None
            return self._plan_to_goal(t_s, here, goal, miss_mm, why, model, state)
        assert target is not None
        self.aims += 1
        self._set_path(np.vstack([here.lam, target.lam]), np.vstack([state.position, target.tau]),
                       [self.current or (0, -1)] * 2, self.charts)
        self._event("aim", f"the estimated world puts the tip {miss_mm:.2f} mm from the goal: moving to tau "
                           f"({target.tau[0]:+.2f} N, {target.tau[1]:+.2f} N, {target.tau[2] * 1e3:.2f} mm), "
                           "where it reaches the goal there", predicted_miss_mm=miss_mm, tau=target.tau.tolist())
        return plan_trajectory(np.vstack([state.position, target.tau]), self.robot, start=state)

    def _plan_to_goal(self, t_s: float, here: Any, goal: Any, miss_mm: float, why: str, model: StaticsModel,
                      state: MotionState) -> Trajectory | None:
        """A local plan in the estimated world from the robot's equilibrium to the goal's."""
        from crhil.planning import plan

        t0 = time.perf_counter()
        config = replace(self._config, max_nodes=4 * self.settings.max_nodes, max_samples=4 * self.settings.max_samples)
        start = _Target(self._valid_lambda(here.lam, here.tau, model), here.tau)
        result = plan(model, start, [_Target(goal.lam, goal.tau)], config, rng=self._rng,
                      clock=time.perf_counter if self.realtime else None)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        if not result.success:
            self._event("aim_failed", f"the estimated world puts the tip {miss_mm:.2f} mm from the goal; {why}, and a "
                        f"local plan to the goal's branch there failed ({result.status.value} after "
                        f"{len(result.tree)} nodes)", predicted_miss_mm=miss_mm)
            return None
        self.replans += 1
        lams = np.array([w.lam for w in result.path])
        taus = np.array([w.tau for w in result.path])
        self._set_path(lams, taus, [self.current or (0, -1)] * len(taus), self.charts)
        self._event("replan", f"the estimated world puts the tip {miss_mm:.2f} mm from the goal and {why}: a local plan "
                              f"in it ({elapsed_ms:.0f} ms, {len(taus)} waypoints) reaches the goal on its branch",
                    elapsed_ms=elapsed_ms, nodes=len(result.tree), samples=result.stats.samples, rejoin=-1)
        return plan_trajectory(np.vstack([state.position, taus]), self.robot, start=state)

    def _observed_free(self, model: StaticsModel, here: Any) -> StaticsModel:
        """``model`` with no solid core where the robot's estimated shape ``here`` is (an event says
        by how much a core was shrunk): plans start where the robot is."""
        from crhil.estimation.world import free_where_observed

        free, shrunk_m = free_where_observed(model, here, self.settings.observed_clearance_m)
        if shrunk_m > 0.0:
            self._event("observed_free", f"the estimated world puts a solid core {shrunk_m * 1e3:.2f} mm into the "
                        "robot's measured shape (the object softer or nearer than its file): planning with that core "
                        f"shrunk so the shape clears it by {self.settings.observed_clearance_m * 1e3:g} mm, no deeper "
                        "into it than the robot is", shrunk_mm=shrunk_m * 1e3)
        return free

    def _clamped(self, x: np.ndarray) -> _Target:
        """The estimate (lambda, tau) with tau clamped into the robot's limits."""
        return _Target(x[:6], np.clip(x[6:], self.robot.tau_lower, self.robot.tau_upper))

    def _valid_start(self, x: np.ndarray, model: StaticsModel | None = None) -> _Target:
        """The local plan's start: the estimate with its tau clamped into the robot's limits.

        The setpoints never leave the limits, so an estimate outside them
        (a length estimated a hair past ``max_length_m`` while the robot sits
        on that limit) is estimation noise; the nearest tau within the limits
        is where the robot is. Planning from the raw estimate would refuse
        the start outright.
        """
        clamped = self._clamped(x)
        return _Target(self._valid_lambda(clamped.lam, clamped.tau, model), clamped.tau)

    def _valid_lambda(self, lam: np.ndarray, tau: np.ndarray, model: StaticsModel | None = None) -> np.ndarray:
        """A lambda seed from which ``tau`` solves to a usable equilibrium.

        Newton from the estimate itself can fall onto a shape through an
        obstacle (near zero tension, with the field nearly axisymmetric, the
        deflection's azimuth is barely determined); the estimate turned about
        the axis is tried too, and the usable equilibrium nearest the estimate
        wins. Usable is ``check``'s verdict: a saddle is refused (the local
        planner would refuse to start there, and the robot is not on one).
        """
        model = self.world_model if model is None else model
        here = branches.equilibria_at(model, tau, [lam], self.check)
        if here:
            return here[0].lam
        found = branches.equilibria_at(model, tau, [*branches.turned_seeds(lam, 11), *self.lams], self.check)
        best = branches.nearest(list(found.values()), lam)
        return lam if best is None else best.lam


# Setpoints within this of a tau [N, N, m], and moving slower than it per second, rest there.
_AT_REST = np.array([1e-3, 1e-3, 1e-6])


def _rests_at(state: MotionState, tau: np.ndarray) -> bool:
    """The setpoints have reached ``tau`` and rest there."""
    return bool(np.all(np.abs(state.position - tau) <= _AT_REST) and np.all(np.abs(state.velocity) <= _AT_REST))


def _whole_plan_config(plan: ExecutionPlan, local: Any) -> Any:
    """The plan's own planner configuration (its file's record), stopped at the first path."""
    from crhil.planning import config_from_mapping

    name = plan.config.get("planner_name")
    table = plan.config.get("planner") or {}
    try:
        config = config_from_mapping({k: v for k, v in table.items() if k != "planner" and v is not None}, plan.source,
                                     planner=name if isinstance(name, str) else None)
    except CrhilError:
        return local
    return replace(config, stop_at_first_path=True, time_limit_s=local.time_limit_s, stability=local.stability)


def _named(key: ChartKey | None) -> str:
    """A chart for a message: its id, and the replan that made it if any."""
    if key is None:
        return "none"
    generation, cid = key
    return str(cid) if generation == 0 else f"{cid} of replan {generation}"


def monitor_factory(plan: ExecutionPlan, event: Any, *, clock: Any = None,
                    model: StaticsModel | None = None) -> ChartMonitor | None:
    """The executor's monitor for ``plan`` (None when the plan carries no charts).

    ``event(kind, message, **extra)`` records the monitor's events. ``clock``
    is the loop's: only a ``WallClock`` (the rig, or a real-time sim) puts
    the wall-time cap on local replans. ``model``: the run's statics model
    (None: one built from the plan).
    """
    from crhil.clock import WallClock

    if not plan.charts or plan.metric is None:
        return None
    model = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps) if model is None else model
    return ChartMonitor(plan, model, event, realtime=isinstance(clock, WallClock))
