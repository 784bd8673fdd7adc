"""Energy stability: Morse index against analytic cases and an independent discretisation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from crhil.model import (
    Check,
    Obstacle,
    RobotParameters,
    StabilityMode,
    StaticsModel,
    World,
    energy_j,
    stability,
)
from crhil.model.stability import morse_index
from tests.conftest import PLANS
from tests.unit.test_stability_oracle import oracle_index

ROBOT = RobotParameters()
LENGTH_M = 0.08
# Clamped-free Euler column: F_cr = pi^2 EI / (4 l^2); the next critical load is 9 F_cr.
F_CR_N = math.pi**2 * ROBOT.stiffness_diag[0] / (4 * LENGTH_M**2)


def _column(factor: float, n_steps: int | None = None):
    """The straight column under a dead compressive tip force factor * F_cr."""
    force = factor * F_CR_N
    model = StaticsModel(ROBOT, World(tip_wrench_world=(0, 0, 0, 0, 0, -force)), n_steps=n_steps)
    # Lambda(0) = (0, 0, 0, 0, 0, -F) is the straight column exactly.
    eq = model.solve(np.array([0.0, 0.0, LENGTH_M]), np.array([0, 0, 0, 0, 0, -force]), guess_is_lambda0=True)
    assert eq.converged and eq.rank_stable  # the paper's rank test calls it stable at any load
    assert np.allclose(eq.tip_position_m[0:2], 0.0, atol=1e-12)
    return model, eq


def _endpoint(problem, which: str, n_steps: int | None = None):
    model = StaticsModel(problem.robot, problem.world, n_steps=n_steps or problem.n_steps)
    ep = getattr(problem, which)
    eq = model.solve(np.array(ep.tau), ep.lambda_guess)
    assert eq.converged and eq.rank_stable and eq.collision_free
    return model, eq


def test_free_space_is_always_a_minimum() -> None:
    rng = np.random.default_rng(3)
    for n_steps in (None, 40):
        model = StaticsModel(ROBOT, World(), n_steps=n_steps)
        for _ in range(5):
            tau = ROBOT.tau_lower + (ROBOT.tau_upper - ROBOT.tau_lower) * rng.random(3)
            eq = model.solve(tau)
            st = stability(model, eq, with_mode=True)
            assert st.morse_index == 0, tau
            assert st.lowest_eigenvalue > 0.0
            assert not st.at_field_boundary
            assert Check()(model, eq).ok


@pytest.mark.parametrize(("factor", "index"), [(0.5, 0), (0.95, 0), (1.05, 2), (2.0, 2), (8.5, 2), (9.5, 4)])
def test_euler_column_index_counts_the_double_modes(factor: float, index: int) -> None:
    model, eq = _column(factor)
    st = stability(model, eq, with_mode=True)
    assert st.morse_index == index
    assert eq.det_sign > 0  # which is why a det-sign test cannot see it
    assert (st.lowest_eigenvalue < 0) == (index > 0)
    assert st.mode == "bending"  # straight: no bending plane to name it by


def test_scenario1_start_is_a_saddle_and_its_goal_a_minimum(scenario1) -> None:
    model, start = _endpoint(scenario1, "start")
    assert start.tip_position_m[0] == pytest.approx(-0.0139, abs=2e-4)
    st = stability(model, start)
    assert st.morse_index == 1
    assert st.mode == "out-of-plane bending"
    assert st.mode_shape is not None and st.mode_shape.shape == (model.layout.n_steps + 1, 6)
    assert np.all(st.mode_shape[0] == 0.0)
    # The mode rolls the rod round the ball: out of the x-z plane, so its
    # body-frame rotation is mostly about the local x axis... and never the in-plane y.
    assert np.abs(st.mode_shape[:, 0]).max() > 10 * np.abs(st.mode_shape[:, 1]).max()
    _, goal = _endpoint(scenario1, "goal")
    assert goal.tip_position_m[0] == pytest.approx(0.0185, abs=2e-4)
    assert stability(model, goal).morse_index == 0
    # The goal is the lower of the two branches at the same tau.
    assert energy_j(model, start) == pytest.approx(0.0861, abs=2e-4)
    assert energy_j(model, goal) == pytest.approx(0.0613, abs=2e-4)


def test_check_verdicts(scenario1) -> None:
    model, start = _endpoint(scenario1, "start")
    verdict = Check()(model, start)
    assert not verdict.ok and verdict.reason == "unstable: Morse index 1 (out-of-plane bending)"
    assert Check(StabilityMode.RANK)(model, start).ok
    quick = Check(explain=False)(model, start)
    assert not quick.ok and quick.reason == "unstable: Morse index 1"
    bad = model.solve(start.tau, np.array([50, -50, 20, 4000, -4000, 10000]), max_iterations=2)
    assert not bad.converged
    assert Check()(model, bad).reason == "not converged"
    assert Check(StabilityMode.RANK)(model, bad).reason == "not converged"


def test_scenario2_endpoints_are_minima(scenario2) -> None:
    for which in ("start", "goal"):
        model, eq = _endpoint(scenario2, which)
        assert stability(model, eq).morse_index == 0
        assert Check()(model, eq).ok


def _cases(scenario1, scenario2):
    yield "scenario1 start", _endpoint(scenario1, "start"), 1
    yield "scenario1 goal", _endpoint(scenario1, "goal"), 0
    yield "scenario2 start", _endpoint(scenario2, "start"), 0
    yield "scenario2 goal", _endpoint(scenario2, "goal"), 0
    yield "column 0.5 F_cr", _column(0.5), 0
    yield "column 2 F_cr", _column(2.0), 2


@pytest.mark.slow
def test_independent_discretisation_agrees(scenario1, scenario2) -> None:
    """Strain coordinates, exact SE(3) exponentials, dense eigvalsh, own critical point."""
    for name, (model, eq), expected in _cases(scenario1, scenario2):
        index, _, energy = oracle_index(model, eq, n=24)
        assert index == expected == stability(model, eq).morse_index, name
        assert energy_j(model, eq) == pytest.approx(energy, rel=2e-3, abs=1e-5), name


@pytest.mark.slow
def test_index_unchanged_when_the_steps_double(scenario1, scenario2) -> None:
    for name, (model, eq), expected in _cases(scenario1, scenario2):
        fine = StaticsModel(model.robot, model.world, n_steps=2 * model.layout.n_steps)
        eq_fine = fine.solve(eq.tau, eq.lam)
        assert eq_fine.converged
        assert np.linalg.norm(eq_fine.tip_position_m - eq.tip_position_m) < 1e-6, name
        assert stability(fine, eq_fine).morse_index == expected, name


def test_field_boundary_node_uses_the_outside_curvature() -> None:
    # A straight free rod with one node exactly on a field boundary: the field
    # force there is zero, so the rod stays straight, and the node is flagged.
    n_steps = 32
    h = LENGTH_M / n_steps
    ball = Obstacle.sphere(center_m=(0.02, 0.0, 16 * h), radius_m=0.01, field_radius_m=0.02,
                           stiffness_n_per_m2=2e4)
    model = StaticsModel(ROBOT, World(obstacles=(ball,)), n_steps=n_steps)
    eq = model.solve(np.array([0.0, 0.0, LENGTH_M]))
    assert eq.converged and np.allclose(eq.tip_position_m, [0, 0, LENGTH_M], atol=1e-12)
    st = stability(model, eq)
    assert st.at_field_boundary and st.morse_index == 0
    # Moving the ball off the boundary clears the flag.
    ball2 = Obstacle.sphere(center_m=(0.0201, 0.0, 16 * h), radius_m=0.01, field_radius_m=0.02,
                            stiffness_n_per_m2=2e4)
    model2 = StaticsModel(ROBOT, World(obstacles=(ball2,)), n_steps=n_steps)
    assert not stability(model2, model2.solve(np.array([0.0, 0.0, LENGTH_M]))).at_field_boundary


def test_statics_cli_reports_the_index(run_crhil, tmp_path) -> None:
    out = run_crhil("statics", PLANS / "scenario1.toml", "--tau", 3, 0, 0.08,
                    "--guess", 0.0, -0.34, 0.0, -6.4, 0.0, -4.5, "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["morse_index"] == 1 and result["mode"] == "out-of-plane bending"
    assert result["rank_stable"] is True and result["stable"] is False
    out = run_crhil("statics", PLANS / "scenario1.toml", "--tau", 3, 0, 0.08,
                    "--guess", 0.0, 0.38, 0.0, 5.6, 0.0, -4.8)
    assert out.returncode == 0, out.stderr
    assert "stable: yes: an energy minimum" in out.stdout
    column = tmp_path / "column.toml"
    column.write_text(f"[world]\ntip_wrench_world = [0, 0, 0, 0, 0, {-2 * float(F_CR_N)!r}]\n")
    out = run_crhil("statics", column, "--tau", 0, 0, 0.08, "--guess", 0, 0, 0, 0, 0, -2 * F_CR_N, "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    # --guess is lambda = Lambda(0) here (no actuation): the straight column.
    assert result["converged"] and result["morse_index"] == 2 and result["rank_stable"] is True
    assert result["stable"] is False


def test_scalar_pivots_count_what_the_block_eigenvalues_count(scenario1, scenario2) -> None:
    # The fast path (each Riccati pivot D_k's scalar LDL^T signs) against the
    # eigenvalues of every D_k, on saddles and minima alike.
    for name, (model, eq), expected in _cases(scenario1, scenario2):
        pivots = model._backend.stability(eq.lambda0, eq.tau, model.params)[0]
        blocks = pivots.reshape(6, -1, 6).transpose(1, 0, 2)
        assert int(np.count_nonzero(np.linalg.eigvalsh(blocks) < 0)) == expected == stability(model, eq).morse_index, name


def test_the_index_from_the_swept_tests_shape_is_the_index(scenario1, scenario2) -> None:
    # A continuation point's Morse index reads the poses its swept test has
    # just integrated (``backbone_m``) instead of integrating them again: the
    # same Hessian to rounding, the same index, also at saddles and buckled columns.
    for name, (model, eq), expected in _cases(scenario1, scenario2):
        assert model.poses_of(eq) is None, name
        again = model._backend.stability(eq.lambda0, eq.tau, model.params)
        model.backbone_m(eq)
        poses = model.poses_of(eq)
        assert poses is not None and poses.shape == (12, model.layout.n_steps + 1), name
        kept = model._backend.stability_at_nodes(poses, eq.tau, model.params)
        for a, b in zip(again, kept, strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-8, atol=1e-12 * float(np.max(np.abs(a))), err_msg=name)
        assert stability(model, eq).morse_index == expected == morse_index(model, eq), name
        other = model.solve(eq.tau, eq.lam)  # another result: its own integration again
        assert model.poses_of(other) is None, name


def test_the_quick_minimum_test_in_c_is_the_first_test_of_the_index(scenario1, scenario2) -> None:
    # ``morse_index``'s one compiled call (``_QUICK_SOURCE``) says "surely a
    # minimum" exactly where ``_index``'s first test does, from the solve's
    # own shape; a saddle or a buckled column goes to the full test.
    from crhil.model.stability import PIVOT_RTOL, _surely_minimum

    for name, (model, eq), expected in _cases(scenario1, scenario2):
        shaped = model.solve(eq.tau, eq.lam, with_shape=True)
        assert shaped.node_states is not None, name
        poses = model.poses_of(shaped)
        pivots, _, _, _, _, scalar = model._backend.stability_at_nodes(poses, shaped.tau, model.params)
        first = bool(np.min(scalar) > PIVOT_RTOL * np.max(np.abs(pivots)))
        assert _surely_minimum(model, shaped) == first, name
        assert morse_index(model, shaped) == expected, name
        assert not (first and expected), name
        model.backbone_m(eq)  # no shape of its own: the poses ``backbone_m`` kept
        assert _surely_minimum(model, eq) == first, name


def test_bench_statics_reports_the_stability_cost() -> None:
    from crhil.bench.statics import run_statics_bench

    values = run_statics_bench(samples=20, oracle=False).as_json()
    assert values["stability_us_median"] > 0.0 and values["stability_with_mode_us_median"] > 0.0
    assert "Morse index" in run_statics_bench(samples=10, oracle=False).as_text()
