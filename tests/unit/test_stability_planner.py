"""The planner's energy stability: every configuration a minimum, index changes rejected."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from crhil.model import Check, StabilityMode, StaticsModel, stability
from crhil.planning import (
    ContinuationSettings,
    Metric,
    PlanStatus,
    State,
    continue_edge,
    default_config,
    plan,
)


def _model(problem):  # type: ignore[no-untyped-def]
    return StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)


@pytest.fixture(scope="module")
def rank_plan1(scenario1):
    return plan(_model(scenario1), scenario1.start, [scenario1.goal], default_config(stability="rank"),
                rng=np.random.default_rng(1), seed=1)


def test_energy_mode_refuses_the_saddle_start(scenario1) -> None:
    result = plan(_model(scenario1), scenario1.start, [scenario1.goal], default_config(),
                  rng=np.random.default_rng(0))
    assert result.status is PlanStatus.INVALID_START and result.stats.samples == 0
    assert result.message.startswith("start is unstable: Morse index 1 (out-of-plane bending)")


def test_an_edge_onto_the_saddle_is_rejected_in_energy_mode_only(scenario1, rank_plan1) -> None:
    model = _model(scenario1)
    path = rank_plan1.path
    assert rank_plan1.success
    eqs = [model.solve(w.tau, w.lam) for w in path]
    index = [stability(model, eq).morse_index for eq in eqs]
    assert index[0] == 1 and index[-1] == 0
    # The planner's own edge where det F_lambda changes sign, leaving the
    # saddle's side (the index need not change at that very step: the
    # tendons switch where a tension crosses zero, and F_lambda jumps):
    # rank mode accepts it (the plan used it), energy mode refuses it.
    k = next(i for i, eq in enumerate(eqs) if eq.det_sign != eqs[0].det_sign)
    a, b = path[k - 1], path[k]
    eq_a = model.solve(a.tau, a.lam)
    slope = model.tangent_basis(eq_a.lam, eq_a.tau)[:6] @ (b.tau - a.tau)
    config = default_config()
    metric = Metric.of(config.metric)
    steps = dict(step=config.continuation_step, max_halvings=config.max_halvings,
                 max_iterations=config.max_iterations)
    rank = continue_edge(model, State.of(eq_a, model), b.tau, slope, metric,
                         ContinuationSettings(**steps, check=Check(StabilityMode.RANK)), lam_target=b.lam)
    assert rank.valid
    energy = continue_edge(model, State.of(eq_a, model), b.tau, slope, metric, ContinuationSettings(**steps),
                           lam_target=b.lam)
    assert not energy.valid and energy.reason == "det F_lambda changed sign"
    assert eq_a.det_sign < 0 < model.solve(b.tau, b.lam).det_sign


@pytest.mark.parametrize("planner", ["atlas-rrt-star", "rrt-star-tau", "rrt-star-lambda-tau"])
def test_every_tree_node_is_a_minimum(scenario2, planner) -> None:
    model = _model(scenario2)
    result = plan(model, scenario2.start, [scenario2.goal], default_config(planner, max_nodes=30),
                  rng=np.random.default_rng(0))
    assert result.config["stability"] == "energy"
    assert len(result.tree) > 1
    for node in result.tree:
        eq = model.solve(node.tau, node.lam)
        assert Check()(model, eq).ok


def test_a_saddle_among_several_goals_is_dropped(scenario1, scenario2) -> None:
    model = _model(scenario1)
    start = model.solve(np.array(scenario1.goal.tau), scenario1.goal.lambda_guess)
    saddle = model.solve(np.array(scenario1.start.tau), scenario1.start.lambda_guess)
    result = plan(model, start, [saddle, start], default_config(stop_at_first_path=True),
                  rng=np.random.default_rng(0))
    assert result.success and result.goal_index == 1
    only = plan(model, start, [saddle], default_config(), rng=np.random.default_rng(0))
    assert only.status is PlanStatus.INVALID_GOAL and "goal is unstable: Morse index 1" in only.message


def test_an_edge_onto_a_known_node_checks_its_inner_points_only(scenario2) -> None:
    """The last point of an edge onto a known node is that node (its check passed already); off it, the edge fails."""
    model = _model(scenario2)
    a = model.solve(np.array(scenario2.start.tau), scenario2.start.lambda_guess, quasi_newton=False)
    checked: list[np.ndarray] = []

    @dataclass(frozen=True)
    class Counting:
        mode: StabilityMode = StabilityMode.ENERGY

        def __call__(self, model, eq):  # type: ignore[no-untyped-def]
            checked.append(eq.tau)
            return Check(explain=False)(model, eq)

    metric = Metric.of(default_config().metric)
    step = np.array([1.5, -1.0, 0.002])
    b = model.solve(a.tau + step, a.lam)
    assert Check()(model, b).ok
    slope = model.tangent_basis(a.lam, a.tau)[:6] @ step
    settings = ContinuationSettings(step=1.0, check=Counting())  # several steps on this edge
    edge = continue_edge(model, State.of(a, model), b.tau, slope, metric, settings, lam_target=b.lam)
    assert edge.valid and len(edge.states) >= 3
    np.testing.assert_allclose(edge.end.lam, b.lam, atol=1e-8)
    # Every point but the last was checked; the last is b itself.
    assert len(checked) == len(edge.states) - 1
    assert all(model.solve(s.tau, s.lam).converged and stability(model, model.solve(s.tau, s.lam)).morse_index == 0
               for s in edge.states)
    checked.clear()
    off = continue_edge(model, State.of(a, model), b.tau, slope, metric, settings, lam_target=b.lam + 1e-3)
    assert not off.valid and off.reason == "arrived on another branch"
    assert len(checked) == len(edge.states) - 1
