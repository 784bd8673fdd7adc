"""One rule for "usable" in the closed loop: every caller decides with a Check, and a saddle fails it.

Scenario 1's start (tau = (3 N, 0, 80 mm), its ``lambda_guess``) is a
full-rank, collision-free saddle of the energy (Morse index 1): the paper's
rank test passes it, the energy check refuses it. Its goal, at the same
tau, is a minimum. Each test hands a caller that saddle where the rank test
used to let it through.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from crhil.execution.plan_view import ExecutionPlan, continuation_plan
from crhil.model import Check, StabilityMode, StaticsModel
from crhil.model.statics import Equilibrium


@pytest.fixture(scope="module")
def branches(scenario1):  # type: ignore[no-untyped-def]
    """Scenario 1's model, its saddle (the start) and its minimum (the goal) at one tau."""
    model = StaticsModel(scenario1.robot, scenario1.world, n_steps=scenario1.n_steps)
    tau = np.array(scenario1.start.tau, dtype=float)
    saddle = model.solve(tau, scenario1.start.lambda_guess)
    minimum = model.solve(tau, scenario1.goal.lambda_guess)
    # The premise: the rank test passes both, the energy check only the minimum.
    assert saddle.rank_valid and minimum.rank_valid
    assert not Check()(model, saddle).ok and Check()(model, minimum).ok
    return model, saddle, minimum


def _plan(model: StaticsModel, states: list[Equilibrium]) -> ExecutionPlan:
    return ExecutionPlan.through(states, robot=model.robot, world=model.world, n_steps=model.layout.n_steps,
                                 source="test")


def _is_saddle(model: StaticsModel, lam: np.ndarray, saddle: Equilibrium) -> bool:
    return bool(np.allclose(lam, saddle.lam, rtol=0.0, atol=1e-6))


def test_equilibrium_has_no_property_that_reads_as_stability() -> None:
    assert not hasattr(Equilibrium, "stable") and not hasattr(Equilibrium, "valid")
    assert hasattr(Equilibrium, "rank_stable") and hasattr(Equilibrium, "rank_valid")


def test_ekf_does_not_relocalise_onto_a_saddle(branches) -> None:  # type: ignore[no-untyped-def]
    from crhil.estimation import ManifoldEstimator

    model, saddle, minimum = branches
    est = ManifoldEstimator(model, lam=minimum.lam, tau=minimum.tau, branch_hints=[saddle.lam], compiled=False)
    # Readings that the saddle explains exactly: the rank test let the EKF jump there.
    excursions = model.measure(saddle.lam, saddle.tau).tendon_excursions_m
    moved = est._relocalize(excursions, np.ones(4, dtype=bool))
    assert not moved
    assert not _is_saddle(model, est.x[:6], saddle)
    np.testing.assert_allclose(est.x[:6], minimum.lam, rtol=0.0, atol=1e-9)


def test_ekf_with_a_rank_check_keeps_the_papers_relocalisation(branches) -> None:  # type: ignore[no-untyped-def]
    from crhil.estimation import ManifoldEstimator

    model, saddle, minimum = branches
    est = ManifoldEstimator(model, lam=minimum.lam, tau=minimum.tau, branch_hints=[saddle.lam], compiled=False,
                            check=Check(StabilityMode.RANK, explain=False))
    excursions = model.measure(saddle.lam, saddle.tau).tendon_excursions_m
    assert est._relocalize(excursions, np.ones(4, dtype=bool))
    assert _is_saddle(model, est.x[:6], saddle)


def test_executor_does_not_take_a_saddle_for_the_branch_the_robot_is_on(branches) -> None:  # type: ignore[no-untyped-def]
    from crhil.execution.executor import Executor

    model, saddle, minimum = branches
    # The plan starts on the minimum; a later waypoint seeds Newton onto the saddle.
    plan = _plan(model, [minimum, saddle])
    excursions = model.measure(saddle.lam, saddle.tau).tendon_excursions_m
    fit_m = float(np.linalg.norm(excursions - model.measure(minimum.lam, minimum.tau).tendon_excursions_m))
    assert fit_m > 1e-6
    for check, expected in ((Check(), None), (Check(StabilityMode.RANK), float(saddle.tip_position_m[0]))):
        executor = SimpleNamespace(plan=plan, model=model, check=check)
        assert Executor._better_branch(executor, minimum.tau, excursions, fit_m) == expected  # type: ignore[arg-type]


def test_chart_monitor_starts_a_local_plan_on_a_minimum_not_the_saddle(branches) -> None:  # type: ignore[no-untyped-def]
    from crhil.execution.replan import ChartMonitor

    model, saddle, minimum = branches
    monitor = ChartMonitor(_plan(model, [minimum]), model)
    lam = monitor._valid_lambda(saddle.lam, saddle.tau)
    assert not _is_saddle(model, lam, saddle)
    assert Check()(model, model.solve(saddle.tau, lam)).ok
    assert monitor.check.mode is StabilityMode.ENERGY and monitor._config.stability == "energy"
    # A rank-mode monitor plans in rank mode and may start on the saddle.
    rank = ChartMonitor(_plan(model, [minimum]), model, check=Check(StabilityMode.RANK))
    assert rank._config.stability == "rank"
    assert _is_saddle(model, rank._valid_lambda(saddle.lam, saddle.tau), saddle)


def test_continuation_plan_refuses_a_path_through_a_saddle(branches) -> None:  # type: ignore[no-untyped-def]
    model, saddle, _ = branches
    taus = np.tile(saddle.tau, (2, 1))
    with pytest.raises(ValueError, match="Morse index 1"):
        continuation_plan(model.robot, model.world, taus, lambda_guess=saddle.lam, n_steps=model.layout.n_steps)
    plan = continuation_plan(model.robot, model.world, taus, lambda_guess=saddle.lam,
                             n_steps=model.layout.n_steps, check=Check(StabilityMode.RANK))
    assert _is_saddle(model, plan.lams[0], saddle)


def test_replan_bench_never_starts_a_replan_on_a_saddle(branches, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import crhil.bench.replan as bench

    model, saddle, _ = branches
    # Every perturbed estimate of a one-waypoint plan at the saddle is solved from the saddle's lambda.
    monkeypatch.setattr(bench, "_scenario_plan", lambda name, seed: (_plan(model, [saddle]), model))
    starts: list[np.ndarray] = []

    class Recorder:
        def __init__(self, plan, model, **kwargs):  # type: ignore[no-untyped-def]
            self.plan_ms = [0.0]
            self.replans = 0

        def _replan(self, t_s, x, progress, state):  # type: ignore[no-untyped-def]
            starts.append(np.asarray(x, dtype=float))

    monkeypatch.setattr(bench, "ChartMonitor", Recorder)
    # The same perturbations the bench draws, to know some of them are rank-valid saddles.
    rng = np.random.default_rng(0)
    saddles = 0
    count = 8
    for _ in range(count):
        rng.integers(0, 1)
        tau = np.clip(saddle.tau + rng.normal(size=3) * np.array([1.0, 1.0, 1e-3]),
                      model.robot.tau_lower, model.robot.tau_upper)
        eq = model.solve(tau, saddle.lam)
        saddles += bool(eq.rank_valid and not Check(explain=False)(model, eq).ok)
    assert saddles > 0
    bench.replan_times_ms(count=count, seed=0)
    for x in starts:
        assert Check(explain=False)(model, model.solve(x[6:], x[:6])).ok


def test_plant_rests_where_its_check_says(scenario1, branches) -> None:  # type: ignore[no-untyped-def]
    from firmware_interface.plant import Plant

    model, saddle, minimum = branches
    start = scenario1.start
    kwargs = dict(tensions_n=np.array([start.tau[0], 0, 0, 0]), length_m=start.tau[2],
                  lambda_guess=np.array(start.lambda_guess), n_steps=scenario1.n_steps)
    fell = Plant(scenario1.robot, scenario1.world, **kwargs)
    assert [e.kind for e in fell.events] == ["snap"]
    assert not _is_saddle(model, fell.state.lam, saddle)
    assert Check()(model, model.solve(fell.state.tau, fell.state.lam)).ok
    # The paper's rod (a rank check) stays on the full-rank saddle.
    paper = Plant(scenario1.robot, scenario1.world, check=Check(StabilityMode.RANK), **kwargs)
    assert paper.events == [] and _is_saddle(model, paper.state.lam, saddle)
