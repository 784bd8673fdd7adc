"""AtlasRRT* and the baselines: paths found, every configuration checked, statuses not exceptions."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.config import problem_from_dict
from crhil.model import Check, StabilityMode, StaticsModel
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


def _plan(problem, seed=0, **overrides):  # type: ignore[no-untyped-def]
    config = default_config(overrides.pop("planner", "atlas-rrt-star"), **overrides)
    return plan(_model(problem), problem.start, [problem.goal], config, rng=np.random.default_rng(seed), seed=seed)


@pytest.fixture(scope="module")
def plan1(scenario1):
    # Seed 1: scenario 1 succeeds on most seeds, not all (crhil bench planners
    # reports the rate); a fixed seed keeps the test reproducible. Its start
    # is an energy saddle, so only the paper's rank stability plans it.
    return _plan(scenario1, seed=1, stability="rank")


@pytest.fixture(scope="module")
def plan2(scenario2):
    return _plan(scenario2, seed=0)


def _check_path(problem, result):  # type: ignore[no-untyped-def]
    model = _model(problem)
    assert result.status is PlanStatus.EXACT and result.success
    assert len(result.path) >= 2
    for w in result.path:
        eq = model.solve(w.tau, w.lam)
        assert eq.converged and eq.rank_stable and eq.collision_free, w
        assert eq.iterations <= 1  # the stored lambda already solves F = 0
        np.testing.assert_allclose(eq.lam, w.lam, atol=1e-9)
        assert problem.robot.tau_violation(w.tau) is None
    start = model.solve(np.array(problem.start.tau), problem.start.lambda_guess)
    goal = model.solve(np.array(problem.goal.tau), problem.goal.lambda_guess)
    np.testing.assert_allclose(result.path[0].x, start.x, atol=1e-9)
    np.testing.assert_allclose(result.path[-1].x, goal.x, atol=1e-6)
    # Every waypoint is covered by the chart it names.
    charts = {c.chart_id: c for c in result.charts}
    metric = Metric.of(result.config["metric"])
    from crhil.planning import atlas as at

    for w in result.path:
        assert at.contains(charts[w.chart_id], w.x, metric)
    # The tip path cost adds up along the waypoints.
    tips = np.array([w.tip_position_m for w in result.path])
    assert result.cost_mm == pytest.approx(np.sum(np.linalg.norm(np.diff(tips, axis=0), axis=1)) * 1e3, rel=1e-9)


def test_atlas_rrt_star_finds_a_path_on_scenario1(scenario1, plan1):
    _check_path(scenario1, plan1)
    # Start and goal share tau and differ in lambda: the path must leave and come back.
    np.testing.assert_allclose(plan1.path[0].tau, plan1.path[-1].tau)
    assert np.linalg.norm(plan1.path[0].lam - plan1.path[-1].lam) > 1.0
    assert plan1.stats.nodes == 300
    assert plan1.stats.samples_to_first_path is not None and plan1.stats.samples_to_first_path <= 300


def test_atlas_rrt_star_finds_a_path_on_scenario2(scenario2, plan2):
    _check_path(scenario2, plan2)
    assert len(plan2.charts) > 1


def test_tree_is_a_tree_with_consistent_costs(plan2):
    tree = plan2.tree
    assert tree[0].parent_id == -1 and tree[0].cost_mm == 0.0
    for node in tree[1:]:
        assert 0 <= node.parent_id < len(tree)
        assert node.cost_mm >= tree[node.parent_id].cost_mm
        assert node.chart_id >= 0


def test_same_seed_same_plan_different_seed_different_tree(scenario2):
    a = _plan(scenario2, seed=5, max_nodes=40)
    b = _plan(scenario2, seed=5, max_nodes=40)
    c = _plan(scenario2, seed=6, max_nodes=40)
    assert [n.tau.tolist() for n in a.tree] == [n.tau.tolist() for n in b.tree]
    assert [n.tau.tolist() for n in a.tree] != [n.tau.tolist() for n in c.tree]


def test_time_budget_is_a_status_with_an_injected_clock(scenario1):
    ticks = iter(np.arange(0.0, 1e6, 0.01))
    result = plan(_model(scenario1), scenario1.start, [scenario1.goal],
                  default_config(time_limit_s=0.05, stability="rank"), rng=np.random.default_rng(0),
                  clock=lambda: next(ticks))
    assert result.status is PlanStatus.TIMEOUT
    assert result.stats.nodes < 300 and result.path == ()


def test_stop_at_first_path_and_any_of_several_goals(scenario2, plan2):
    goals = [plan2.path[len(plan2.path) // 2], scenario2.goal]
    result = plan(_model(scenario2), scenario2.start, goals, default_config(stop_at_first_path=True),
                  rng=np.random.default_rng(1))
    assert result.success and result.goal_index in (0, 1)
    target = goals[result.goal_index]
    np.testing.assert_allclose(result.path[-1].tau, target.tau, atol=1e-12)
    assert result.stats.nodes < 300


def _with(problem, **changes):  # type: ignore[no-untyped-def]
    d = problem.as_dict()
    d.pop("schema_version")
    d.update(changes)
    return problem_from_dict(d, "<test>")


def test_start_in_collision_is_rejected_before_planning(scenario1):
    # Straight up through the ball's solid core.
    bad = _with(scenario1, start={"tau": [0.0, 0.0, 0.09]})
    result = _plan(bad)
    assert result.status is PlanStatus.INVALID_START
    assert "collision" in result.message and result.stats.samples == 0


def test_goal_that_does_not_converge_is_rejected(scenario2):
    bad = _with(scenario2, goal={"tau": [14.0, 4.0, 0.07], "lambda_guess": [50.0, -50.0, 50.0, 500.0, 500.0, -500.0]})
    result = _plan(bad)
    assert result.status is PlanStatus.INVALID_GOAL
    assert "converge" in result.message or "collision" in result.message


def test_continuation_will_not_join_two_branches_at_one_tau(scenario1):
    model = _model(scenario1)
    start = model.solve(np.array(scenario1.start.tau), np.array(scenario1.start.lambda_guess))
    goal = model.solve(np.array(scenario1.goal.tau), np.array(scenario1.goal.lambda_guess))
    metric = Metric.of(default_config().metric)
    rank = ContinuationSettings(check=Check(StabilityMode.RANK))  # the start is an energy saddle
    edge = continue_edge(model, State.of(start, model), goal.tau, goal.lam - start.lam, metric,
                         rank, lam_target=goal.lam)
    assert not edge.valid
    # A short step along the branch is fine, and its cost is the tip travel.
    step = np.array([-2.0, 0.0, 0.0])
    slope = model.tangent_basis(start.lam, start.tau)[:6] @ step
    edge = continue_edge(model, State.of(start, model), start.tau + step, slope, metric, rank)
    assert edge.valid and edge.cost_mm > 0.0
    assert all(model.solve(s.tau, s.lam).rank_valid for s in edge.states)


@pytest.mark.parametrize("planner", ["rrt-star-tau", "rrt-star-lambda-tau"])
def test_baselines_run_and_keep_the_edge_rule(scenario2, planner):
    # Seed 0 reaches the goal within 40 nodes with either baseline (seed 1 does not with
    # RRT*-(lambda,tau)): a fixed seed whose outcome is known keeps the test determined.
    result = _plan(scenario2, seed=0, planner=planner, max_nodes=40)
    assert result.status is PlanStatus.EXACT
    assert result.planner == planner
    model = _model(scenario2)
    for node in result.tree:
        assert model.solve(node.tau, node.lam).rank_valid
    assert result.charts, "baseline paths get charts built along them"
    assert {w.chart_id for w in result.path} <= {c.chart_id for c in result.charts}


def test_a_step_cut_short_only_by_the_swept_test_gets_its_own_halvings():
    """Near the bar the clearance sets the step: with ``sweep_halvings`` the extension arrives, every step proven clear."""
    from crhil.bench.statics import bundled_problem
    from crhil.planning.continuation import swept_clear

    bar = bundled_problem("bar")
    model = _model(bar)
    # A node of the default planner's bar tree (seed 0), pressed against the bar's field.
    lam = np.array([-0.12017577225231282, -0.21190878486696738, 0.020138078673629857, -3.39791844470128,
                    -7.341147526250903e-08, -8.695769177881289])
    parent = State.of(model.solve(np.array([-0.08252312516905302, 8.0, 0.07649134303985983]), lam), model)
    tau = np.array([-0.3512438426321065, 5.839855725419579, 0.06354217253997961])
    slope = np.array([0.029351564419713122, 0.010596412007951188, -0.007189584805406181, 0.23592289826057863,
                      2.0871738738748907e-07, 1.5248276575751092])
    metric = Metric.of(default_config().metric)
    plain = ContinuationSettings(step=8.0, max_halvings=1)
    cut = continue_edge(model, parent, tau, slope, metric, plain, partial=True)
    assert cut.truncated and cut.reason == "backbone moved farther than its clearance allows"
    edge = continue_edge(model, parent, tau, slope, metric, ContinuationSettings(step=8.0, max_halvings=1,
                                                                                 sweep_halvings=3), partial=True)
    assert edge.valid and not edge.truncated
    np.testing.assert_allclose(edge.end.tau, tau, atol=1e-12)
    assert len(edge.states) > len(cut.states)
    for a, b in zip((parent, *edge.states[:-1]), edge.states, strict=True):
        assert model.solve(b.tau, b.lam).rank_valid and swept_clear(model, a, b)


@pytest.mark.parametrize("value", [-1, 9])
def test_sweep_halvings_out_of_range_is_a_config_error(value):
    from crhil.errors import ConfigError

    with pytest.raises(ConfigError, match="sweep_halvings"):
        default_config(sweep_halvings=value)


def test_the_corrector_is_undamped_and_a_step_it_cannot_descend_is_halved(scenario2):
    """A Newton step that does not reduce the residual ends the solve (``newton_halvings`` 0): the edge halves its step."""
    model = _model(scenario2)
    a = model.solve(np.array(scenario2.start.tau), scenario2.start.lambda_guess, quasi_newton=False)
    step = np.array([3.8052235109955177, 12.456623645373021, 0.015])
    slope = model.tangent_basis(a.lam, a.tau)[:6] @ step
    metric = Metric.of(default_config().metric)
    # Damped, the whole step converges in one solve.
    damped = model.solve(a.tau + step, a.lam + slope, max_iterations=6, quasi_newton=False)
    assert damped.converged
    undamped = model.solve(a.tau + step, a.lam + slope, max_iterations=6, quasi_newton=False, max_halvings=0)
    assert undamped.status == "stalled"
    assert undamped.jacobian_evaluations < damped.jacobian_evaluations
    # One continuation step for the whole edge; each solve from the exact Jacobian at its predictor.
    one = dict(step=100.0, max_halvings=3, reuse_jacobian=False)
    edge_damped = continue_edge(model, State.of(a, model), a.tau + step, slope, metric,
                                ContinuationSettings(**one, newton_halvings=10))
    edge = continue_edge(model, State.of(a, model), a.tau + step, slope, metric, ContinuationSettings(**one))
    assert edge_damped.valid and len(edge_damped.states) == edge_damped.solves == 1
    assert edge.valid and len(edge.states) == 2 and edge.solves == 3  # stalled, then two halves
    np.testing.assert_allclose(edge.end.lam, edge_damped.end.lam, atol=1e-8)


def test_the_corrector_first_steps_on_the_previous_points_jacobian(scenario2, monkeypatch):
    """``reuse_jacobian``: each solve's first Newton step takes the previous point's exact F_lambda (one
    residual evaluation, no Jacobian, at the predictor), and the edge reaches the same branch.
    The solves are counted on the Python continuation (the compiled one, which gives the same edges,
    ``test_edge_loop.py``, calls the solver from C)."""
    from crhil.planning import edge_loop

    monkeypatch.setattr(edge_loop, "follow_edge", lambda *a, **k: None)
    model = _model(scenario2)
    a = State.of(model.solve(np.array(scenario2.start.tau), scenario2.start.lambda_guess), model)
    assert a.jacobian_lambda is not None
    step = np.array([1.5, -2.0, 0.004])
    slope = model.tangent_basis(a.lam, a.tau)[:6] @ step
    metric = Metric.of(default_config().metric)
    calls: list[dict] = []
    solve = model.solve

    def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
        eq = solve(*args, **kwargs)
        calls.append({"guess": kwargs.get("jacobian_guess"), "jac": eq.jacobian_evaluations,
                      "res": eq.evaluations - eq.jacobian_evaluations, "ok": eq.converged})
        return eq

    model.solve = counted  # type: ignore[method-assign]
    try:
        edges = {}
        for reuse in (False, True):
            calls.clear()
            edges[reuse] = continue_edge(model, a, a.tau + step, slope, metric,
                                         ContinuationSettings(step=1.0, reuse_jacobian=reuse))
            edges[reuse, "calls"] = list(calls)
    finally:
        del model.solve
    plain, reused = edges[False, "calls"], edges[True, "calls"]
    assert all(c["guess"] is None and c["res"] == 0 for c in plain)
    assert all(c["guess"] is not None and c["res"] >= 1 for c in reused) and all(c["ok"] for c in reused)
    assert sum(c["jac"] for c in reused) < sum(c["jac"] for c in plain)
    assert edges[True].valid and edges[False].valid and len(edges[True].states) >= 3
    # Each point's Jacobian is the exact one at that point.
    for s in edges[True].states:
        np.testing.assert_allclose(s.jacobian_lambda, model.residual_jacobian(s.lam, s.tau)[1], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(edges[True].end.lam, edges[False].end.lam, atol=1e-8)
