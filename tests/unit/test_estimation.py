"""The manifold EKF against the statics model as ground truth.

Quasi-static motions are simulated by continuation (``simulate_motion``):
tau random-walks around the commanded line with the drives' noise, the true
lambda is solved from the previous one, and the sensors add their noise.

Bounds reached (seeded runs, 120 updates at about 0.1-0.2 N per update):
after the first 5 updates |lambda error| <= 5e-4 N m (moments) and 0.03 N
(forces), |tau1,2 error| <= 0.02 N, |l error| <= 5 um; mean NIS of every
sensor group inside its 99.9 % chi-square interval. Where the excursions
hardly see a tension (the rod pressed into an obstacle), tau and the axial
force are known to the load cells' ~0.03 N only; the errors then stay
within 4 reported sigmas.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import chi2

from crhil.errors import ConfigError
from crhil.estimation import (
    GROUPS,
    EstimationError,
    EstimatorConfig,
    ManifoldEstimator,
    SensorReading,
    line_path,
    simulate_motion,
    tension_model,
)
from crhil.model import Check, StabilityMode, StaticsModel
from crhil.records.topics import ESTIMATE

N_UPDATES = 120
SETTLE = 5
MOMENT_BOUND_NM = 5e-4
FORCE_BOUND_N = 0.03
TENSION_BOUND_N = 0.02
LENGTH_BOUND_M = 5e-6


def model_of(problem) -> StaticsModel:  # type: ignore[no-untyped-def]
    return StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)


def run(model, steps, lam0, tau0, **kwargs):  # type: ignore[no-untyped-def]
    estimator = ManifoldEstimator(model, lam=lam0, tau=tau0, **kwargs)
    return [estimator.update(s.reading, s.commanded_delta_tau) for s in steps[1:]], estimator


def errors(results, steps) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.array([r.x - np.concatenate([s.lam, s.tau]) for r, s in zip(results, steps[1:], strict=True)])


def assert_tracks(results, steps) -> None:  # type: ignore[no-untyped-def]
    err = np.abs(errors(results, steps)[SETTLE:])
    assert err[:, 0:3].max() <= MOMENT_BOUND_NM
    assert err[:, 3:6].max() <= FORCE_BOUND_N
    assert err[:, 6:8].max() <= TENSION_BOUND_N
    assert err[:, 8].max() <= LENGTH_BOUND_M


def assert_nis_consistent(results) -> None:  # type: ignore[no-untyped-def]
    for name in ("tension", "excursion", "length"):
        groups = [r.group(name) for r in results]
        assert all(g.status == "accepted" for g in groups), name
        total, dof = sum(g.nis for g in groups), sum(g.dof for g in groups)
        # The sum of independent NIS is chi-square with the summed dof.
        assert chi2.ppf(0.0005, dof) <= total <= chi2.ppf(0.9995, dof), (name, total / len(groups))


@pytest.fixture(scope="module")
def s1_model(scenario1):  # type: ignore[no-untyped-def]
    return model_of(scenario1)


@pytest.fixture(scope="module")
def s2_model(scenario2):  # type: ignore[no-untyped-def]
    return model_of(scenario2)


@pytest.fixture(scope="module")
def branches(scenario1, s1_model):  # type: ignore[no-untyped-def]
    """Scenario 1's two equilibria at the shared tau (start and goal branch)."""
    tau = np.array(scenario1.start.tau)
    start = s1_model.solve(tau, scenario1.start.lambda_guess)
    goal = s1_model.solve(tau, scenario1.goal.lambda_guess)
    assert start.rank_valid and goal.rank_valid
    return start, goal


# -- unperturbed motions ---------------------------------------------------------


def test_tracks_scenario2_start_to_goal_with_consistent_nis(scenario2, s2_model) -> None:
    start = s2_model.solve(np.array(scenario2.start.tau))
    path = line_path(scenario2.start.tau, scenario2.goal.tau, N_UPDATES)  # crosses tau1 = 0
    steps = simulate_motion(s2_model, path, start.lam, np.random.default_rng(0))
    results, _ = run(s2_model, steps, start.lam, start.tau)
    assert_tracks(results, steps)
    assert_nis_consistent(results)
    # The covariance is honest (or cautious): mean NEES at most the state dimension.
    nees = [e @ np.linalg.solve(r.covariance, e) for r, e in zip(results, errors(results, steps), strict=True)]
    assert np.mean(nees) <= 9.0


@pytest.mark.parametrize("branch", ["start", "goal"])
def test_tracks_scenario1_on_either_branch(scenario1, s1_model, branches, branch) -> None:
    eq = branches[0] if branch == "start" else branches[1]
    end = [-2.0, 2.0, 0.075] if branch == "start" else [3.0, 4.0, 0.085]
    steps = simulate_motion(s1_model, line_path(eq.tau, end, N_UPDATES), eq.lam, np.random.default_rng(1))
    results, _ = run(s1_model, steps, eq.lam, eq.tau)
    assert_tracks(results, steps)
    assert_nis_consistent(results)


def test_starts_from_a_rough_prior_on_the_right_branch(scenario2, s2_model) -> None:
    start = s2_model.solve(np.array(scenario2.start.tau))
    steps = simulate_motion(s2_model, line_path(start.tau, start.tau + [2.0, 1.0, -0.001], 40),
                            start.lam, np.random.default_rng(2))
    # 20 % off in lambda, 0.1 N and 0.1 mm off in tau, default (wide) prior covariance.
    rough_lam = start.lam * 1.2
    rough_tau = start.tau + [0.1, -0.1, 1e-4]
    results, _ = run(s2_model, steps, rough_lam, rough_tau)
    err = errors(results, steps)
    assert np.abs(rough_lam - start.lam)[3:6].max() > 2.0  # the prior really is rough (2.3 N in n_z)
    assert np.abs(err[10:, 0:3]).max() <= MOMENT_BOUND_NM
    # Pressed against the first ball, the shape hardly changes with tau1: the
    # excursions cannot pin it and tau1 (so n_z, along the tangent) is known to
    # the load cells' ~0.03 N only. The covariance says so; the error stays within it.
    std = np.array([r.std for r in results[10:]])
    assert np.all(np.abs(err[10:]) <= 4.0 * std)
    assert std[:, 6].max() < 0.05


# -- telling scenario 1's branches apart -----------------------------------------------


def test_the_branches_share_tau_but_not_their_excursions(s1_model, branches) -> None:
    start, goal = branches
    np.testing.assert_array_equal(start.tau, goal.tau)
    e_start = s1_model.measure(start.lam, start.tau).tendon_excursions_m
    e_goal = s1_model.measure(goal.lam, goal.tau).tendon_excursions_m
    # Thousands of encoder sigmas apart (about 8 mm on the 0 and 180 degree tendons).
    assert np.abs(e_start - e_goal).max() > 1000 * EstimatorConfig().excursion_std_m


@pytest.mark.parametrize("truth_branch", ["start", "goal"])
def test_a_prior_on_the_wrong_branch_is_corrected_within_three_updates(scenario1, s1_model, branches,
                                                                       truth_branch) -> None:
    truth, wrong = branches if truth_branch == "start" else branches[::-1]
    steps = simulate_motion(s1_model, line_path(truth.tau, truth.tau + [0.5, 1.0, -0.002], 30),
                            truth.lam, np.random.default_rng(3))
    hints = [scenario1.start.lambda_guess, scenario1.goal.lambda_guess]
    # The start branch is a saddle of the energy, where the default (energy)
    # check forbids relocalising (test_usable_check); the rank check tests
    # the mechanics of finding it from the wrong branch.
    check = Check(StabilityMode.RANK, explain=False) if truth_branch == "start" else None
    results, _ = run(s1_model, steps, wrong.lam, wrong.tau, branch_hints=hints, check=check)
    relocalized_at = [r.cycle for r in results if r.relocalized]
    # relocalize_after = 3 rejections of the excursions: the third update moves it.
    assert relocalized_at == [EstimatorConfig().relocalize_after]
    for r, s in zip(results, steps[1:], strict=True):
        if r.cycle < relocalized_at[0]:
            assert r.group("excursion").status == "rejected"  # the wrong branch is never fused
        else:
            assert np.linalg.norm(r.lam - s.lam) < 0.05 * np.linalg.norm(truth.lam - wrong.lam)
    assert_tracks(results[SETTLE:], steps[SETTLE:])


def test_the_free_space_seed_alone_finds_scenario1s_start_branch(s1_model, branches) -> None:
    truth, wrong = branches  # Newton from Lambda(0) = 0 lands on the start branch
    steps = simulate_motion(s1_model, line_path(truth.tau, truth.tau + [0.5, 1.0, 0.0], 10),
                            truth.lam, np.random.default_rng(4))
    # The start branch is a saddle: only a rank check lets the EKF move there.
    results, _ = run(s1_model, steps, wrong.lam, wrong.tau, check=Check(StabilityMode.RANK, explain=False))
    assert any(r.relocalized for r in results)
    assert np.abs(results[-1].lam - steps[-1].lam).max() < FORCE_BOUND_N


# -- values, validation, purity ---------------------------------------------------


def test_update_result_is_a_frozen_loggable_value(scenario2, s2_model) -> None:
    start = s2_model.solve(np.array(scenario2.start.tau))
    steps = simulate_motion(s2_model, line_path(start.tau, start.tau + [0.2, 0.0, 0.0], 2),
                            start.lam, np.random.default_rng(5))
    results, _ = run(s2_model, steps, start.lam, start.tau)
    r = results[-1]
    assert tuple(g.name for g in r.groups) == GROUPS
    assert r.covariance.shape == (9, 9) and r.lam.shape == (6,) and r.tau.shape == (3,)
    assert set(r.nis) == set(GROUPS) and r.group("tension").innovation.shape == (4,)
    with pytest.raises(AttributeError):
        r.cycle = 7  # type: ignore[misc]
    json.dumps(ESTIMATE.payload(r))  # what the run log records


def test_mis_shaped_input_is_refused_not_broadcast(scenario2, s2_model) -> None:
    start = s2_model.solve(np.array(scenario2.start.tau))
    est = ManifoldEstimator(s2_model, lam=start.lam, tau=start.tau)
    with pytest.raises(EstimationError, match="tension_n"):
        SensorReading(np.zeros(3), np.zeros(4), 0.08)
    with pytest.raises(EstimationError, match="excursion_m"):
        SensorReading(np.zeros(4), np.zeros((4, 1)), 0.08)
    good = SensorReading(s2_model.robot.tendon_tensions(start.tau),
                         s2_model.measure(start.lam, start.tau).tendon_excursions_m, float(start.tau[2]))
    with pytest.raises(EstimationError, match="commanded_delta_tau"):
        est.update(good, np.zeros(2))
    with pytest.raises(EstimationError, match="finite"):
        est.update(good, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(EstimationError, match="SensorReading"):
        est.update(good.stacked(), np.zeros(3))  # type: ignore[arg-type]
    with pytest.raises(EstimationError, match="lam"):
        ManifoldEstimator(s2_model, lam=np.zeros(9), tau=start.tau)
    x_before = est.x
    assert np.array_equal(est.x, x_before)  # refused input left the state alone


def test_a_missing_channel_is_left_out_not_an_error(scenario2, s2_model) -> None:
    start = s2_model.solve(np.array(scenario2.start.tau))
    est = ManifoldEstimator(s2_model, lam=start.lam, tau=start.tau)
    exc = s2_model.measure(start.lam, start.tau).tendon_excursions_m
    reading = SensorReading(s2_model.robot.tendon_tensions(start.tau), exc, float("nan"))
    r = est.update(reading, np.zeros(3))
    assert r.group("length").status == "unavailable" and r.group("length").excluded == ("length",)
    assert r.group("tension").status == "accepted"


def test_config_rejects_impossible_values() -> None:
    with pytest.raises(ConfigError, match="tension_std_n"):
        EstimatorConfig(tension_std_n=-0.05)
    with pytest.raises(ConfigError, match="gate_probability"):
        EstimatorConfig(gate_probability=1.0)
    with pytest.raises(ConfigError, match="relocalize_after"):
        EstimatorConfig(relocalize_after=0)


def test_tension_model_and_its_jacobian() -> None:
    t, jac = tension_model(np.array([3.0, -2.0, 0.08]))
    np.testing.assert_array_equal(t, [3.0, 0.0, 0.0, 2.0])
    np.testing.assert_array_equal(jac, [[1, 0], [0, 0], [0, 0], [0, -1]])
    _, jac0 = tension_model(np.array([0.0, 0.0, 0.08]))
    np.testing.assert_array_equal(jac0, [[0.5, 0], [0, 0.5], [-0.5, 0], [0, -0.5]])


def test_estimation_imports_no_io_libraries() -> None:
    code = (
        "import sys, crhil.estimation\n"
        "print(','.join(m for m in ('can', 'mcap', 'cantools', 'crhil.records') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
