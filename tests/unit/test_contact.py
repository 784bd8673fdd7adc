"""Contact against the adaptive oracle; Jacobians against central differences."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.model import StaticsModel
from crhil.model import reference as ref


def _endpoints(problem):
    return [(problem.start.tau, problem.start.lambda_guess), (problem.goal.tau, problem.goal.lambda_guess)]


@pytest.mark.slow
@pytest.mark.parametrize("which", ["scenario1", "scenario2"])
def test_contact_tip_matches_adaptive_oracle(which, request) -> None:
    problem = request.getfixturevalue(which)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    for tau, guess in _endpoints(problem):
        eq = model.solve(np.array(tau), guess)
        assert eq.converged
        oracle = ref.solve(problem.robot, problem.world, np.array(tau), eq.lam)
        assert oracle["converged"]
        error = np.linalg.norm(eq.tip_position_m - oracle["tip_position_m"])
        assert error <= 1e-6, f"{which} tau={tau}: tip error {error * 1e6:.3f} um"
        excursions = model.shape(eq.lam, eq.tau).tendon_excursions_m
        np.testing.assert_allclose(excursions, oracle["tendon_excursions_m"], atol=1e-6)


def _central_differences(fun, x: np.ndarray, h: np.ndarray) -> np.ndarray:
    cols = []
    for j in range(x.size):
        dx = np.zeros_like(x)
        dx[j] = h[j]
        cols.append((fun(x + dx) - fun(x - dx)) / (2 * h[j]))
    return np.column_stack(cols)


@pytest.mark.parametrize("which", ["scenario1", "scenario2"])
def test_jacobians_match_central_differences(which, request) -> None:
    problem = request.getfixturevalue(which)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    for tau, guess in _endpoints(problem):
        eq = model.solve(np.array(tau), guess)
        x = eq.x
        # Step sizes: tensions must not cross zero (the max(.,0) kink).
        h = np.array([1e-6] * 3 + [1e-5] * 3 + [1e-5, 1e-5, 1e-8])
        res, f_lam, f_tau = model.residual_jacobian(eq.lam, eq.tau)
        fd = _central_differences(lambda z: model.residual(z[:6], z[6:]), x, h)
        scale = np.abs(fd).max()
        np.testing.assert_allclose(np.hstack([f_lam, f_tau[:, :2]]), fd[:, :8], atol=1e-6 * scale, rtol=1e-5)
        # The length column differs from the derivative of the discrete map
        # by the O(h^4) error of integrating the pose variations in Lie-algebra
        # form (3 rotation rows, not 9): a change of l moves the whole rod,
        # and the field's stiffness turns that into a wrench. Measured at the
        # default 24 contact steps: 4.1e-5 * scale on scenario 1 (64 uniform
        # steps: 1e-6); it is a column of small entries (|F_l| <= 0.02 scale).
        np.testing.assert_allclose(f_tau[:, 2], fd[:, 8], atol=1e-4 * scale, rtol=1e-5)
        meas = model.measure(eq.lam, eq.tau)
        fd_e = _central_differences(lambda z: model.measure(z[:6], z[6:]).tendon_excursions_m, x, h)
        np.testing.assert_allclose(meas.excursion_jacobian, fd_e, atol=1e-7, rtol=1e-5)
        np.testing.assert_allclose(meas.jacobian, np.hstack([f_lam, f_tau]), rtol=1e-12, atol=1e-12)
        # The Newton Jacobian (in Lambda(0)) is F_lambda too.
        np.testing.assert_allclose(eq.jacobian_lambda, f_lam, rtol=1e-9, atol=1e-9)


def test_tangent_basis_spans_the_kernel(scenario1) -> None:
    model = StaticsModel(scenario1.robot, scenario1.world)
    eq = model.solve(np.array(scenario1.goal.tau), scenario1.goal.lambda_guess)
    phi = model.tangent_basis(eq.lam, eq.tau)
    _, f_lam, f_tau = model.residual_jacobian(eq.lam, eq.tau)
    assert phi.shape == (9, 3)
    np.testing.assert_allclose(np.hstack([f_lam, f_tau]) @ phi, 0.0, atol=1e-9)
    assert np.linalg.matrix_rank(phi) == 3


def test_scenario1_branches_share_tau_and_differ(scenario1) -> None:
    model = StaticsModel(scenario1.robot, scenario1.world)
    start = model.solve(np.array(scenario1.start.tau), scenario1.start.lambda_guess)
    goal = model.solve(np.array(scenario1.goal.tau), scenario1.goal.lambda_guess)
    for eq in (start, goal):
        assert eq.converged and eq.rank_stable and eq.collision_free
    np.testing.assert_array_equal(start.tau, goal.tau)
    assert start.tip_position_m[0] < -0.010
    assert goal.tip_position_m[0] > 0.015
    assert np.linalg.norm(start.lam - goal.lam) > 1.0


def test_scenario2_endpoints_touch_their_objects(scenario2) -> None:
    model = StaticsModel(scenario2.robot, scenario2.world)
    start = model.solve(np.array(scenario2.start.tau))
    goal = model.solve(np.array(scenario2.goal.tau))
    assert start.rank_valid and goal.rank_valid
    free = StaticsModel(scenario2.robot, type(scenario2.world)())
    # Both are deflected: the contact moves the tip by millimetres.
    for eq in (start, goal):
        deflection = np.linalg.norm(eq.tip_position_m - free.solve(eq.tau).tip_position_m)
        assert deflection > 1e-3


def test_non_convergence_is_a_value(scenario1) -> None:
    model = StaticsModel(scenario1.robot, scenario1.world)
    eq = model.solve(np.array([3.0, 0.0, 0.08]), np.array([50.0, -50.0, 20.0, 4e3, -4e3, 1e4]), max_iterations=5)
    assert not eq.converged
    assert eq.status in {"max_iterations", "stalled", "singular", "non_finite"}
    assert not eq.rank_stable


def _field_gaps(problem, positions: np.ndarray) -> np.ndarray:
    """d - b at each node (rows) for each capsule field (columns) [m], by numpy."""
    gaps = []
    for ob in problem.world.obstacles:
        a, b = np.asarray(ob.start_m), np.asarray(ob.end_m)
        t = np.clip((positions - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        gaps.append(np.linalg.norm(positions - (a + t[:, None] * (b - a)), axis=1) - ob.field_radius_m)
    return np.column_stack(gaps)


def _double_crossing_steps(problem, model: StaticsModel, eq) -> list[int]:
    """Steps whose two nodes straddle the boundaries of both fields."""
    gaps = _field_gaps(problem, model.shape(eq.lam, eq.tau).positions_m)
    straddles = gaps[:-1] * gaps[1:] < 0
    return [int(i) for i in np.flatnonzero(straddles.all(axis=1))]


def test_the_slot_crosses_both_fields_in_one_step_and_converges() -> None:
    """Growing straight up the passage's slot, the rod enters and leaves both
    bars' fields in one step each, symmetrically (the crossings coincide);
    leaning it a little separates them. Every solve converges along the
    way, and the Jacobians stay the central differences' at both kinds of
    double crossing."""
    from crhil.bench.statics import bundled_problem

    problem = bundled_problem("passage")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    eq = model.solve(np.array([0.0, 0.0, 0.030]))
    for length_m in np.arange(0.0305, 0.0601, 0.0005):
        eq = model.solve(np.array([0.0, 0.0, length_m]), eq.lam)
        assert eq.converged, f"l = {length_m * 1e3:.1f} mm: {eq.status}"
        assert eq.residual_n <= 1e-9
    h = np.array([1e-6] * 3 + [1e-5] * 3 + [1e-5, 1e-5, 1e-8])
    for tau in ([0.0, 0.0, 0.053], [0.0, 0.0, 0.060], [0.7, 0.2, 0.056]):
        near = model.solve(np.array(tau), eq.lam)
        assert near.converged and near.iterations <= 6, f"tau={tau}: {near.status}"
        assert len(_double_crossing_steps(problem, model, near)) >= (1 if tau[2] < 0.055 else 2)
        res, f_lam, f_tau = model.residual_jacobian(near.lam, near.tau)
        fd = _central_differences(lambda z: model.residual(z[:6], z[6:]), near.x, h)
        scale = np.abs(fd).max()
        np.testing.assert_allclose(np.hstack([f_lam, f_tau[:, :2]]), fd[:, :8], atol=1e-8 * scale, rtol=0)
        # The length column: the Lie-algebra pose variations' O(h^4) (above).
        np.testing.assert_allclose(f_tau[:, 2], fd[:, 8], atol=1e-5 * scale, rtol=0)
