"""Tip accuracy of the solver configuration the planner and executor use,
against the adaptive oracle, on every waypoint of the shipped plans and at
every bundled problem's endpoints."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.bench.statics import BUNDLED_PROBLEMS, bundled_problem
from crhil.execution.plan_view import ExecutionPlan
from crhil.model import StaticsModel
from crhil.model import reference as ref
from tests.conftest import PLANS

TIP_TOLERANCE_M = 1e-6
SHIPPED_PLANS = sorted(PLANS.glob("*.mcap"))


def _tip_error_m(model: StaticsModel, tau: np.ndarray, guess: np.ndarray) -> float:
    eq = model.solve(tau, guess)
    assert eq.converged, f"tau={tau.tolist()}: {eq.status}"
    oracle = ref.refine(model.robot, model.world, eq.tau, eq.lam, eq.jacobian_lambda)
    assert oracle["converged"], f"tau={tau.tolist()}: the oracle did not settle"
    return float(np.linalg.norm(eq.tip_position_m - oracle["tip_position_m"]))


def test_the_suite_has_shipped_plans() -> None:
    assert len(SHIPPED_PLANS) >= 3


@pytest.mark.parametrize("path", SHIPPED_PLANS, ids=lambda p: p.stem)
def test_every_waypoint_of_a_shipped_plan_is_within_a_micron(path) -> None:
    plan = ExecutionPlan.from_plan_file(path)
    # The model exactly as the executor builds it (and the planner: both
    # take the problem's n_steps, default_steps when it names none).
    model = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
    errors = [_tip_error_m(model, tau, lam) for tau, lam in zip(plan.taus, plan.lams, strict=True)]
    worst = int(np.argmax(errors))
    assert errors[worst] <= TIP_TOLERANCE_M, (
        f"{path.name} waypoint {worst}: tip error {errors[worst] * 1e6:.3f} um"
    )


@pytest.mark.parametrize("name", BUNDLED_PROBLEMS)
def test_every_bundled_endpoint_is_within_a_micron(name) -> None:
    problem = bundled_problem(name)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    for end in (problem.start, problem.goal):
        assert end is not None
        error = _tip_error_m(model, np.array(end.tau), end.lambda_guess)
        assert error <= TIP_TOLERANCE_M, f"{name} tau={end.tau}: tip error {error * 1e6:.3f} um"
