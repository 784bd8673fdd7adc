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
        assert eq.stable, tau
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
