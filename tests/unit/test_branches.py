"""Branches of F(lambda, tau) = 0: the tangent, the equilibria at one tau, and following one.

The bundled ``branches`` problem has two minima at one tau (either flank of a
rail), and releasing tension at tau2 = 0 loses the flank (a fold near 12 N);
scenario 1's start is a saddle of the energy that passes the rank test.
"""

from __future__ import annotations

import numpy as np
import pytest

from crhil.bench.statics import bundled_problem
from crhil.model import Check, StabilityMode, StaticsModel, World, branches, stability
from crhil.model.branches import FollowSettings, Outcome


@pytest.fixture(scope="module")
def flanks():  # type: ignore[no-untyped-def]
    problem = bundled_problem("branches")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    return model, problem


def _central_differences(model: StaticsModel, eq, steps: tuple[float, ...]) -> np.ndarray:  # type: ignore[no-untyped-def]
    """d lambda / d tau (6, 3) by central differences of tightly converged solves."""
    cols = []
    for j, h in enumerate(steps):
        dtau = np.zeros(3)
        dtau[j] = h
        up = model.solve(eq.tau + dtau, eq.lam, tolerance_n=1e-12)
        down = model.solve(eq.tau - dtau, eq.lam, tolerance_n=1e-12)
        assert up.converged and down.converged
        cols.append((up.lam - down.lam) / (2.0 * h))
    return np.column_stack(cols)


def test_tangent_matches_central_differences(flanks) -> None:  # type: ignore[no-untyped-def]
    model, problem = flanks
    # Free space, both tendons pulling (no tendon switch at the point): every column.
    free = StaticsModel(problem.robot, World(), n_steps=problem.n_steps)
    eq = free.solve(np.array([10.0, 5.0, 0.08]))
    d_lambda_d_tau = branches.tangent_at(free, eq.lam, eq.tau)
    assert d_lambda_d_tau.shape == (6, 3)
    np.testing.assert_allclose(d_lambda_d_tau, _central_differences(free, eq, (1e-3, 1e-3, 1e-6)),
                               rtol=1e-7, atol=1e-9)
    # On the rail's flank: the tension columns (the contact force moves with the shape).
    eq = model.solve(problem.start.tau, problem.start.lambda_guess)
    d_lambda_d_tau = branches.tangent_at(model, eq.lam, eq.tau)
    fd = _central_differences(model, eq, (1e-3, 1e-3))
    np.testing.assert_allclose(d_lambda_d_tau[:, :2], fd, rtol=0.0, atol=1e-6 * np.max(np.abs(fd)))
    # Phi spans the kernel of [F_lambda F_tau]: motions along it keep F = 0 to first order.
    phi = branches.basis(d_lambda_d_tau)
    _, f_lam, f_tau = model.residual_jacobian(eq.lam, eq.tau)
    np.testing.assert_allclose(np.hstack([f_lam, f_tau]) @ phi, 0.0, atol=1e-9 * np.max(np.abs(f_tau)))
    np.testing.assert_array_equal(phi[6:], np.eye(3))
    np.testing.assert_array_equal(model.tangent_basis(eq.lam, eq.tau), phi)


def test_turned_seeds_keep_the_wrench_size() -> None:
    lam = np.array([0.1, -0.2, 0.03, 0.5, 1.0, -20.0])
    seeds = branches.turned_seeds(lam, 12)
    assert len(seeds) == 12
    for seed in seeds:
        assert np.linalg.norm(seed[:2]) == pytest.approx(np.linalg.norm(lam[:2]))
        assert seed[2] == lam[2] and seed[5] == lam[5]  # the axial components do not turn
        assert np.linalg.norm(seed[3:5]) == pytest.approx(np.linalg.norm(lam[3:5]))
    first = np.arctan2(seeds[0][1], seeds[0][0]) - np.arctan2(lam[1], lam[0])
    assert first == pytest.approx(np.pi / 6.0)  # 30 degrees first; none is the seed itself
    assert min(np.linalg.norm(seed - lam) for seed in seeds) > 1e-3

def test_equilibria_at_finds_both_flanks_once_each(flanks) -> None:  # type: ignore[no-untyped-def]
    model, problem = flanks
    tau = np.asarray(problem.start.tau)
    start, goal = np.asarray(problem.start.lambda_guess), np.asarray(problem.goal.lambda_guess)
    found = branches.equilibria_at(model, tau, [start, start * (1.0 + 1e-4), goal], Check())
    # The perturbed seed lands on the start's flank again: the same equilibrium, dropped.
    assert sorted(found) == [0, 2]
    plus, minus = found[0], found[2]
    assert plus.tip_position_m[1] > 1e-3 and minus.tip_position_m[1] < -1e-3  # either side of the rail
    assert np.linalg.norm(plus.lam - minus.lam) > 1.0
    for eq in (plus, minus):
        assert stability(model, eq).morse_index == 0


def test_equilibria_at_refuses_a_saddle_with_the_energy_check() -> None:
    problem = bundled_problem("scenario1")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    tau, seed = np.asarray(problem.start.tau), np.asarray(problem.start.lambda_guess)
    rank = branches.equilibria_at(model, tau, [seed], Check(StabilityMode.RANK))
    assert list(rank) == [0]
    assert stability(model, rank[0]).morse_index > 0
    assert branches.equilibria_at(model, tau, [seed], Check()) == {}


def _planner_style() -> FollowSettings:
    return FollowSettings(step=4.0, max_halvings=3, max_correction=1.0, keep_det_sign=True, max_iterations=6,
                          quasi_newton=False, newton_halvings=0, reuse_jacobian=True)


def test_follow_reaches_the_end_of_an_easy_segment(flanks) -> None:  # type: ignore[no-untyped-def]
    model, problem = flanks
    start = model.solve(problem.start.tau, problem.start.lambda_guess)
    tau_to = np.array([20.0, 3.0, 0.085])  # the detour's first leg: lean further to the start's side
    check = Check(explain=False)
    slope = branches.tangent_at(model, start.lam, start.tau) @ (tau_to - start.tau)
    done = branches.follow(model, start, tau_to, check, settings=_planner_style(), slope=slope)
    assert done.outcome is Outcome.REACHED and done.reason == ""
    assert len(done.states) >= 1 and done.solves >= len(done.states)
    np.testing.assert_array_equal(done.states[-1].tau, tau_to)  # exact_end: the last solve is at tau_to
    assert all(check(model, eq).ok for eq in done.states)
    # Fixed warm-started steps reach the same equilibrium.
    plain = branches.follow(model, start, tau_to, check,
                            settings=FollowSettings(steps=12, secant=False, max_lambda0_jump=0.3))
    assert plain.outcome is Outcome.REACHED and len(plain.states) == 12
    np.testing.assert_allclose(plain.states[-1].lam, done.states[-1].lam, atol=1e-7)


def test_follow_ends_at_the_fold_where_releasing_loses_the_flank(flanks) -> None:  # type: ignore[no-untyped-def]
    model, problem = flanks
    start = model.solve(problem.start.tau, problem.start.lambda_guess)
    tau_to = np.array([5.0, 0.0, 0.085])  # release at tau2 = 0: the flank ends near 12 N
    # Steps of 0.094 N with the problem suite's jump test: the fold is not stepped over.
    done = branches.follow(model, start, tau_to, Check(explain=False),
                           settings=FollowSettings(steps=160, secant=False, max_lambda0_jump=0.3))
    assert done.outcome is Outcome.FOLD, (done.outcome, done.reason)
    assert done.reason == "branch jump"
    assert done.last is not None and 11.0 < done.last.tau[0] < 13.0
    # Up to there the rod stayed on its flank, releasing step by step.
    t1 = [float(eq.tau[0]) for eq in done.states]
    assert len(t1) > 50 and all(a > b for a, b in zip(t1, t1[1:], strict=False))
    assert all(eq.tip_position_m[1] > 1e-3 for eq in done.states)


def test_follow_from_a_saddle_has_lost_stability_at_once() -> None:
    problem = bundled_problem("scenario1")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    saddle = model.solve(problem.start.tau, problem.start.lambda_guess)
    tau_to = np.asarray(problem.start.tau) + np.array([0.5, 0.0, 0.0])
    done = branches.follow(model, saddle, tau_to, Check(explain=False), settings=FollowSettings(steps=4))
    assert done.outcome is Outcome.STABILITY_LOST and done.states == ()
    assert done.reason.startswith("unstable: Morse index")
    rank = branches.follow(model, saddle, tau_to, Check(StabilityMode.RANK), settings=FollowSettings(steps=4))
    assert rank.outcome is Outcome.REACHED and len(rank.states) == 4


def test_follow_into_the_rail_is_a_collision(flanks) -> None:  # type: ignore[no-untyped-def]
    model, problem = flanks
    start = model.solve(problem.start.tau, problem.start.lambda_guess)
    done = branches.follow(model, start, np.array([20.0, -6.0, 0.085]), Check(explain=False),
                           settings=FollowSettings(steps=40))
    assert done.outcome is Outcome.COLLISION and done.reason == "collision"
    assert done.last is not None and done.last.clearance_m <= 0.0


def test_follow_without_a_check_is_one_warm_solve(flanks) -> None:  # type: ignore[no-untyped-def]
    model, problem = flanks
    tau = np.asarray(problem.start.tau)
    done = branches.follow(model, branches.Point(np.asarray(problem.start.lambda_guess), tau), tau)
    direct = model.solve(tau, problem.start.lambda_guess)
    assert done.outcome is Outcome.REACHED and done.solves == 1
    np.testing.assert_array_equal(done.states[-1].lam, direct.lam)


def test_follow_from_no_lambda_starts_at_the_free_space_solution(flanks) -> None:  # type: ignore[no-untyped-def]
    _, problem = flanks
    model = StaticsModel(problem.robot, World(), n_steps=problem.n_steps)
    tau = np.array([20.0, 0.0, 0.085])
    done = branches.follow(model, branches.Point(None, tau - np.array([1.0, 0.0, 0.0])), tau, Check(explain=False))
    assert done.outcome is Outcome.REACHED and done.solves == 1
    np.testing.assert_array_equal(done.states[-1].lam, model.solve(tau).lam)
