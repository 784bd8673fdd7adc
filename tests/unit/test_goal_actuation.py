"""The goal as a configuration: the tau that puts the tip on the goal in another world, on the goal's branch."""

from __future__ import annotations

import numpy as np

from crhil.estimation.world import WorldParameters, WorldUncertainty
from crhil.execution.goal import goal_actuation, straight_path_ok
from crhil.execution.plan_view import ExecutionPlan
from crhil.model import StaticsModel
from crhil.model.stability import Check


def test_the_goal_tip_is_reached_in_a_shifted_world_on_the_goal_branch() -> None:
    plan = ExecutionPlan.from_plan_file("plans/bar.mcap")
    layout = WorldParameters(plan.robot, plan.world, WorldUncertainty())
    robot, world = layout.world_at(np.array([2e-3, 0.0, 1e-3, np.log(0.7), np.log(1.05), np.log(1.05)]))
    model = StaticsModel(robot, world, n_steps=plan.n_steps)
    at_plan_tau = model.solve(plan.taus[-1], plan.lams[-1])
    assert np.linalg.norm(at_plan_tau.tip_position_m - plan.tips[-1]) > 0.5e-3  # the plan's tau misses there
    eq = goal_actuation(model, plan.tips[-1], at_plan_tau.lam, at_plan_tau.tau)
    assert eq is not None and np.linalg.norm(eq.tip_position_m - plan.tips[-1]) <= 1e-5
    assert Check()(model, eq).ok
    # Still the goal's branch (the +x side of the bar: the tip's x has the goal's sign).
    assert np.sign(eq.tip_position_m[0]) == np.sign(plan.tips[-1][0])
    assert straight_path_ok(model, at_plan_tau, eq.tau, Check(explain=False))


def test_an_unreachable_goal_is_none() -> None:
    plan = ExecutionPlan.from_plan_file("plans/bar.mcap")
    model = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
    start = model.solve(plan.taus[-1], plan.lams[-1])
    # 30 mm above the longest backbone: no tau reaches it.
    assert goal_actuation(model, plan.tips[-1] + np.array([0.0, 0.0, 0.03]), start.lam, start.tau) is None
