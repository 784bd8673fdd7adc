"""What the executor needs of a plan, independent of how the plan was stored."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crhil.model import RobotParameters, World
from crhil.model.stability import Check


@dataclass(frozen=True, slots=True)
class ExecutionPlan:
    """A path on the manifold, ready to execute.

    Attributes
    ----------
    source
        Where it came from (a file name), for messages.
    robot, world, n_steps
        The model the plan was made with.
    lams, taus, tips
        (K, 6), (K, 3), (K, 3): the path's equilibria and tip positions [m].
    chart_ids
        (K,) chart of each waypoint (-1 if unknown).
    charts
        The charts the path passes through (``crhil.planning.atlas.Chart``), by id.
    metric
        The planner's metric (``crhil.planning.atlas.Metric``) or None.
    config
        The resolved robot/problem/planner configuration, for the run log.
    """

    source: str
    robot: RobotParameters
    world: World
    n_steps: int | None
    lams: np.ndarray
    taus: np.ndarray
    tips: np.ndarray
    chart_ids: np.ndarray
    charts: dict[int, Any] = field(default_factory=dict)
    metric: Any = None
    config: dict[str, Any] = field(default_factory=dict)
    uncertainty: Any = None  # the problem's [world.uncertainty] (None: the world filter's defaults)

    @classmethod
    def through(cls, states: Sequence[Any], *, robot: RobotParameters, world: World, n_steps: int | None = None,
                source: str, charts: dict[int, Any] | None = None, metric: Any = None,
                config: dict[str, Any] | None = None, uncertainty: Any = None) -> ExecutionPlan:
        """A plan through ``states``, in order: anything with ``lam`` (6,), ``tau`` (3,) and
        ``tip_position_m`` (3,), such as Equilibria or path Waypoints.

        A state's ``chart_id`` is read where it has one (-1 else). For plans
        made by hand (tests, benchmarks); a planner's result or a plan file
        has ``from_result`` and ``from_plan_file``.
        """
        return cls(source=source, robot=robot, world=world, n_steps=n_steps,
                   lams=np.array([s.lam for s in states]), taus=np.array([s.tau for s in states]),
                   tips=np.array([s.tip_position_m for s in states]),
                   chart_ids=np.array([getattr(s, "chart_id", -1) for s in states], dtype=int),
                   charts={} if charts is None else charts, metric=metric,
                   config={} if config is None else config, uncertainty=uncertainty)

    @classmethod
    def from_result(cls, result: Any, problem: Any, metric: Any, *, source: str) -> ExecutionPlan:
        """The path of a successful planner result (``crhil.planning.PlanResult``) for ``problem``
        (``crhil.config.Problem``), with the planner's ``metric`` (``crhil.planning.atlas.Metric``)."""
        return cls.through(result.path, robot=problem.robot, world=problem.world, n_steps=problem.n_steps,
                           source=source, charts={c.chart_id: c for c in result.charts}, metric=metric,
                           uncertainty=problem.uncertainty)

    @classmethod
    def from_plan_file(cls, path: str | Path) -> ExecutionPlan:
        """Read and validate a plan file (``crhil plan``) for execution.

        A file that does not hold a path is a PlanFileError: there is nothing to run.
        """
        from crhil.config import problem_from_dict, robot_from_table
        from crhil.errors import ConfigError, PlanFileError
        from crhil.planning.atlas import Metric
        from crhil.records.plan_file import read_plan

        p = Path(path)
        plan = read_plan(p)
        if not plan.success or not plan.waypoints:
            raise PlanFileError(f"{p}: the plan holds no path ({plan.status}); nothing to execute")
        try:
            robot = robot_from_table(plan.robot, str(p), "plan robot.")
            problem = problem_from_dict(plan.problem, f"{p} (plan problem)")
        except ConfigError as exc:
            raise PlanFileError(f"{p}: inconsistent plan: {exc}") from None
        return cls.through(
            plan.waypoints, robot=robot, world=problem.world, n_steps=problem.n_steps, source=str(p),
            charts={c.chart_id: c for c in plan.charts}, metric=Metric.of(plan.metric),
            config={"robot": plan.robot, "problem": plan.problem, "planner": plan.planner,
                    "planner_name": plan.planner_name, "seed": plan.seed, "cost_mm": plan.cost_mm,
                    "crhil_version": plan.metadata.crhil_version},
            uncertainty=problem.uncertainty,
        )


def continuation_plan(robot: RobotParameters, world: World, taus: np.ndarray, *, lambda_guess: np.ndarray | None = None,
                      source: str = "continuation", n_steps: int | None = None,
                      check: Check | None = None) -> ExecutionPlan:
    """An ExecutionPlan through ``taus`` (K, 3), each equilibrium continued from the last.

    For benchmarks and tests that need a known-valid path without a planner;
    raises ValueError if ``check`` refuses a configuration on the way.
    ``check`` defaults to the energy check: the path is one the executor's
    pre-flight accepts, with no saddle on it.
    """
    from crhil.model import StaticsModel, branches

    check = Check(explain=False) if check is None else check

    model = StaticsModel(robot, world, n_steps=n_steps)
    states = []
    lam = lambda_guess
    tau_from = np.asarray(taus, dtype=float)[0]
    for tau in np.asarray(taus, dtype=float):
        # One warm-started solve per waypoint, which ``check`` must accept.
        moved = branches.follow(model, branches.Point(lam, tau_from), tau, check)
        if moved.outcome is not branches.Outcome.REACHED:
            status = moved.last.status if moved.last is not None else ""
            raise ValueError(f"configuration at tau {tau.tolist()} is not valid ({moved.reason}; {status})")
        eq = moved.states[-1]
        lam, tau_from = eq.lam, tau
        states.append(eq)
    return ExecutionPlan.through(states, robot=robot, world=world, n_steps=n_steps, source=source)
