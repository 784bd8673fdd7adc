"""The bundled bar problem: two stable branches at one tau, joined only by a detour.

A path is shown to exist by hand continuation: retract beneath the bar,
swing, extend. Every point on it is a converged, collision-free equilibrium
reached from its neighbour without a jump.
"""

from __future__ import annotations

import numpy as np
import pytest

from crhil.bench.statics import bundled_problem
from crhil.model import StaticsModel

# tau via points [N, N, m]: release the bar, retract beneath it, swing, extend.
DETOUR = np.array([[3.0, 0.0, 0.085], [-3.0, 0.0, 0.085], [-3.0, 0.0, 0.040],
                   [3.0, 0.0, 0.040], [3.0, 0.0, 0.085]])
STEPS_PER_LEG = 80
# A continuation step whose Lambda(0) moves more than this has jumped branches [N].
JUMP_LAMBDA0 = 0.3


@pytest.fixture(scope="module")
def bar():  # type: ignore[no-untyped-def]
    problem = bundled_problem("bar")
    return problem, StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)


def _follow(model: StaticsModel, lam: np.ndarray, via: np.ndarray) -> list:  # type: ignore[type-arg]
    states = [model.solve(via[0], lam)]
    for a, b in zip(via[:-1], via[1:], strict=True):
        for t in np.linspace(0.0, 1.0, STEPS_PER_LEG + 1)[1:]:
            eq = model.solve(a + t * (b - a), states[-1].lam)
            assert eq.rank_valid, f"not valid at tau {eq.tau.tolist()}: {eq.status}, clearance {eq.clearance_m}"
            assert np.linalg.norm(eq.lambda0 - states[-1].lambda0) < JUMP_LAMBDA0, f"jump at {eq.tau.tolist()}"
            states.append(eq)
    return states


def test_start_and_goal_are_two_branches_at_one_tau(bar) -> None:  # type: ignore[no-untyped-def]
    problem, model = bar
    start = model.solve(problem.start.tau, problem.start.lambda_guess)
    goal = model.solve(problem.goal.tau, problem.goal.lambda_guess)
    assert start.rank_valid and goal.rank_valid
    np.testing.assert_array_equal(start.tau, goal.tau)
    # On either side of the bar (its axis is x = 0), clear of its solid.
    assert start.tip_position_m[0] < -3e-3 and goal.tip_position_m[0] > 3e-3
    assert np.linalg.norm(start.lam - goal.lam) > 1.0


def test_a_detour_beneath_the_bar_joins_the_branches(bar) -> None:  # type: ignore[no-untyped-def]
    problem, model = bar
    states = _follow(model, np.asarray(problem.start.lambda_guess), DETOUR)
    goal = model.solve(problem.goal.tau, problem.goal.lambda_guess)
    np.testing.assert_allclose(states[-1].lam, goal.lam, atol=1e-6)
    # The swing happens beneath the bar's field: nowhere near the solid.
    lowest = min(s.clearance_m for s in states if s.tau[2] < 0.045)
    assert lowest > 0.010


def test_without_retracting_the_swing_stays_on_the_start_branch(bar) -> None:  # type: ignore[no-untyped-def]
    problem, model = bar
    swing = np.array([[3.0, 0.0, 0.085], [-3.0, 0.0, 0.085], [3.0, 0.0, 0.085]])
    states = _follow(model, np.asarray(problem.start.lambda_guess), swing)
    start = model.solve(problem.start.tau, problem.start.lambda_guess)
    np.testing.assert_allclose(states[-1].lam, start.lam, atol=1e-6)


def test_the_default_planner_finds_the_detour(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json
    import subprocess
    import sys

    out = tmp_path / "bar.mcap"
    run = subprocess.run([sys.executable, "-m", "crhil", "plan", "plans/bar.toml", "-o", str(out),
                          "--seed", "0", "--json"], capture_output=True, text=True, timeout=600,
                         cwd=__file__.rsplit("/tests/", 1)[0])
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["success"] and result["status"] == "exact"
    from crhil.records.plan_file import read_plan

    plan = read_plan(out)
    taus = np.array([w.tau for w in plan.waypoints])
    # The path retracts beneath the bar's field (its lowest edge is at z = 44 mm).
    assert taus[:, 2].min() < 0.050
    # Every waypoint is a minimum of the energy (the default, energy mode).
    from crhil.execution.preflight import check_waypoints

    problem = bundled_problem("bar")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    assert plan.stability == "energy"
    assert check_waypoints(model, np.array([w.lam for w in plan.waypoints]), taus).ok


def test_both_ends_are_minima_of_the_energy(bar) -> None:  # type: ignore[no-untyped-def]
    from crhil.model.stability import stability

    problem, model = bar
    for end in (problem.start, problem.goal):
        assert stability(model, model.solve(end.tau, end.lambda_guess)).morse_index == 0
