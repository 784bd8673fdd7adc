"""Free space against the closed form of DESIGN.md (constant strain)."""

from __future__ import annotations

import itertools

import numpy as np

from crhil.model import RobotParameters, StaticsModel, World
from crhil.model.reference import free_space_tip


def test_free_space_matches_closed_form_over_the_grid() -> None:
    robot = RobotParameters()
    model = StaticsModel(robot, World())
    tensions = np.linspace(-70.0, 70.0, 7)
    lengths = np.linspace(0.025, 0.100, 4)
    worst = 0.0
    for t1, t2, length in itertools.product(tensions, tensions, lengths):
        tau = np.array([t1, t2, length])
        eq = model.solve(tau)  # from Lambda(0) = 0, no continuation
        assert eq.converged, tau
        assert eq.rank_stable, tau
        worst = max(worst, float(np.linalg.norm(eq.tip_position_m - free_space_tip(robot, tau))))
    assert worst <= 1e-6, f"worst tip error {worst * 1e6:.3f} um"


def test_free_space_lambda_is_minus_the_actuation_wrench() -> None:
    robot = RobotParameters()
    model = StaticsModel(robot, World())
    tau = np.array([12.0, -30.0, 0.07])
    eq = model.solve(tau)
    r_t = robot.tendon_offset_m
    # tendon 1 (0 deg) carries 12 N, tendon 4 (270 deg) 30 N; lambda = -Lambda_ad.
    expected = np.array([30.0 * r_t, 12.0 * r_t, 0.0, 0.0, 0.0, -42.0])
    np.testing.assert_allclose(eq.lam, expected, atol=1e-12)
    assert eq.iterations == 0


def test_excursions_of_a_circular_arc() -> None:
    # Tendon i at offset r_i sits on an arc of radius 1/kappa -/+ r_t: its length
    # changes by -kappa r_t l (pulled side) and +kappa r_t l (opposite), times (1 - sum T/EA).
    robot = RobotParameters()
    model = StaticsModel(robot, World())
    tau = np.array([20.0, 0.0, 0.09])
    eq = model.solve(tau)
    shape = model.shape(eq.lam, eq.tau)
    c = robot.stiffness_diag
    kappa = 20.0 * robot.tendon_offset_m / c[0]
    strain = 1.0 - 20.0 / c[5]
    length = tau[2]
    expected = np.array([
        (strain - kappa * robot.tendon_offset_m) * length - length,
        strain * length - length,
        (strain + kappa * robot.tendon_offset_m) * length - length,
        strain * length - length,
    ])
    # At 90/270 degrees the tendon also rides the arc at zero offset in the bending plane.
    np.testing.assert_allclose(shape.tendon_excursions_m, expected, atol=1e-9)


def test_solve_at_rest_is_the_rk4_map_in_closed_form() -> None:
    # A free-space solve from Lambda(0) = 0 evaluates F_lambda by the closed
    # form of the RK4 map at rest (rod._fj_at_rest); it must agree with the
    # N variational steps of fj to rounding, on the compiled solver and on
    # its Python twin.
    from crhil.model import compiled

    robot = RobotParameters()
    model = StaticsModel(robot, World())
    backend = model._backend
    assert backend.at_rest_closed_form
    if backend.compiled:
        assert hasattr(backend._lib, "crhil_call_fj_rest")  # newton.c takes the closed form
    rng = np.random.default_rng(3)
    for _ in range(20):
        tau = np.array([rng.uniform(-70, 70), rng.uniform(-70, 70), rng.uniform(0.025, 0.1)])
        eq = model.solve(tau)
        res, jac, tip, clear = backend.fj(np.zeros(6), tau, model.params)
        assert eq.converged and eq.iterations == 0 and eq.jacobian_evaluations == 1
        scale = np.max(np.abs(jac))
        np.testing.assert_allclose(eq.jacobian_lambda, jac, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(eq.tip_position_m, tip[0:3], rtol=0, atol=1e-15)
        np.testing.assert_allclose(eq.tip_rotation, tip[3:12].reshape(3, 3, order="F"), rtol=0, atol=1e-13)
        assert eq.clearance_m == clear[0] == 1.0
        twin = compiled._newton_python(backend, np.zeros(6), True, tau, model.params, 30, 1e-9, 10,
                                       None, True)
        np.testing.assert_allclose(twin, eq.block, rtol=1e-12, atol=1e-12 * scale)
    # Away from rest the solve takes the general path and still converges to 0.
    eq = model.solve(np.array([10.0, 5.0, 0.06]), guess_is_lambda0=True, guess=np.full(6, 1e-4))
    assert eq.converged and eq.jacobian_evaluations >= 1
    np.testing.assert_allclose(eq.lambda0, 0.0, atol=1e-9)
