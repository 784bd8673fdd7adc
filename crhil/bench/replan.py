"""Local replanning cost: AtlasRRT* from perturbed estimates back onto a plan's path."""

from __future__ import annotations

import time

import numpy as np

from crhil.bench.statics import bundled_problem
from crhil.execution.replan import ChartMonitor
from crhil.model import StaticsModel


def _scenario_plan(name: str, seed: int):  # type: ignore[no-untyped-def]
    from crhil.execution.plan_view import ExecutionPlan
    from crhil.planning import config_from_mapping, plan
    from crhil.planning.atlas import Metric

    problem = bundled_problem(name)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    config = config_from_mapping(problem.planner)
    result = plan(model, problem.start, [problem.goal], config, rng=np.random.default_rng(seed), seed=seed,
                  clock=time.perf_counter)
    if not result.success:
        return None, model
    return ExecutionPlan.from_result(result, problem, Metric.of(config.metric), source=name), model


def replan_times_ms(count: int = 10, seed: int = 0) -> tuple[list[float], int]:
    """Wall times [ms] of ``count`` local replans on scenario 2, and how many found a path.

    Each starts from an equilibrium near a path waypoint whose tau is
    perturbed by ~1 N / 1 mm (an estimate that left the plan), and rejoins
    the rest of the path. An estimate counts only where the check of the
    plan's stability mode accepts it (the robot is never found on a
    saddle), and the replanner decides with the same check.
    """
    from crhil.planning import config_from_mapping

    check = config_from_mapping(bundled_problem("scenario2").planner).check
    plan, model = _scenario_plan("scenario2", seed)
    if plan is None:
        return [], 0
    rng = np.random.default_rng(seed)
    from crhil.trajectory import MotionState

    times, landed = [], 0
    for i in range(count):
        k = int(rng.integers(0, max(1, len(plan.taus) - 2)))
        tau = plan.taus[k] + rng.normal(size=3) * np.array([1.0, 1.0, 1e-3])
        tau = np.clip(tau, plan.robot.tau_lower, plan.robot.tau_upper)
        eq = model.solve(tau, plan.lams[k])
        if not check(model, eq).ok:
            continue
        monitor = ChartMonitor(plan, model, check=check)
        monitor._rng = np.random.default_rng(seed + i)
        x = eq.x
        try:
            monitor._replan(0.0, x, k, MotionState.at_rest(tau))
        except Exception:  # noqa: BLE001 — a failed replan is a data point, not a crash
            pass
        times.append(monitor.plan_ms[-1])
        landed += monitor.replans
    return times, landed
