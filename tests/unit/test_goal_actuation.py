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


def test_the_goal_is_found_where_the_world_has_moved_its_branch_off_the_goal_tau() -> None:
    from dataclasses import replace

    from crhil.bench.statics import bundled_problem
    from crhil.execution.goal import goal_search

    problem = bundled_problem("branches")
    assert problem.goal is not None
    plan_model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    goal = plan_model.solve(np.array(problem.goal.tau), problem.goal.lambda_guess)
    assert goal.converged and goal.lam[0] > 0.0  # the rail's -y flank
    # The rail 2.4 mm shorter at its free end, 1 mm towards -y and 2 mm lower, softer; the rod 6 % stiffer.
    rail = problem.world.obstacles[0]
    shift = np.array([-2.39e-3, -0.96e-3, -2.07e-3])
    moved = replace(rail, start_m=tuple(np.add(rail.start_m, shift)), end_m=tuple(np.add(rail.end_m, shift)),
                    stiffness_n_per_m2=0.73 * rail.stiffness_n_per_m2, field_radius_m=0.975 * rail.field_radius_m)
    robot = replace(problem.robot, youngs_modulus_pa=1.063 * problem.robot.youngs_modulus_pa)
    model = StaticsModel(robot, replace(problem.world, obstacles=(moved,)), n_steps=problem.n_steps)
    check = Check(explain=False)
    # There the goal's flank no longer reaches the goal's tau: Newton from the goal lands elsewhere.
    direct = goal_actuation(model, goal.tip_position_m, goal.lam, goal.tau)
    assert direct is None or not check(model, direct).ok
    found = goal_search(model, goal.tip_position_m, goal.lam, goal.tau, check)
    assert found is not None and check(model, found).ok
    assert np.linalg.norm(found.tip_position_m - goal.tip_position_m) <= 1e-5
    assert found.lam[0] > 0.0  # on the goal's flank
    assert np.linalg.norm(found.tau[:2] - goal.tau[:2]) > 0.5  # at another tau


def test_a_goal_inside_an_objects_core_is_not_found() -> None:
    from crhil.execution.goal import goal_search

    plan = ExecutionPlan.from_plan_file("plans/bar.mcap")
    model = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
    bar = plan.world.obstacles[0]
    inside = 0.5 * (np.asarray(bar.start_m) + np.asarray(bar.end_m))  # on the bar's axis
    assert goal_search(model, inside, plan.lams[-1], plan.taus[-1], Check(explain=False)) is None
