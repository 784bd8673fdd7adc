"""The world filter: it learns a world off its file from the excursions, and drops only single outliers."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.estimation.world import WorldFilter, WorldParameters, WorldUncertainty
from crhil.execution.plan_view import ExecutionPlan
from crhil.model import StaticsModel

PLAN = "plans/bar.mcap"
TAU_COV = np.diag([2 * 0.05**2, 2 * 0.05**2, 1e-12])


@pytest.fixture(scope="module")
def setting():  # type: ignore[no-untyped-def]
    plan = ExecutionPlan.from_plan_file(PLAN)
    nominal = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
    layout = WorldParameters(plan.robot, plan.world, WorldUncertainty())
    # The bar 3 mm further along +x and 1 mm lower, 1.6 times as stiff, its field as the file's;
    # the backbone 5 % stiffer.
    theta = np.array([3e-3, 0.0, -1e-3, np.log(1.6), 0.0, np.log(1.05)])
    robot, world = layout.world_at(theta)
    truth = StaticsModel(robot, world, n_steps=plan.n_steps)
    taus = np.vstack([a + s * (b - a) for a, b in zip(plan.taus[:-1], plan.taus[1:], strict=True)
                      for s in np.linspace(0.0, 1.0, 4, endpoint=False)] + [plan.taus[-1]])
    return plan, nominal, truth, theta, taus


def _readings(truth: StaticsModel, lam0: np.ndarray, taus: np.ndarray, seed: int = 0):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    lam = lam0
    out = []
    for tau in taus:
        eq = truth.solve(tau, lam)
        assert eq.converged
        lam = eq.lam
        out.append((tau, eq, truth.measure(lam, tau).tendon_excursions_m + rng.normal(0.0, 1e-6, 4)))
    return out


def test_the_excursions_move_the_world_towards_the_truth_and_its_sigma_covers_the_error(setting) -> None:  # type: ignore[no-untyped-def]
    plan, nominal, truth, theta, taus = setting
    wf = WorldFilter(nominal)
    lam = plan.lams[0]
    for tau, _, exc in _readings(truth, plan.lams[0], taus):
        u = wf.update(lam, tau, TAU_COV, exc, 0.1)
        lam = u.lam if u.lam is not None else lam
    excited = wf.excited()
    # The bar's offset across the motion (y) is never seen; x, z, stiffness, field radius and the
    # backbone are (the field radius and the offset along the contact normal together).
    assert excited.tolist() == [True, False, True, True, True, True]
    # The refits relinearise every reading: the truth lies within 3 sigma of the estimate.
    assert wf.refits >= 2
    z = (wf.theta - theta) / wf.std
    assert np.all(np.abs(z[excited]) < 3.0), z
    assert wf.std[1] == pytest.approx(WorldUncertainty().obstacle_position_std_m, rel=1e-3)
    # What matters: the goal's tip, predicted in the estimated world, against the truth.
    goal = plan.taus[-1]
    true_tip = truth.solve(goal, _readings(truth, plan.lams[0], taus)[-1][1].lam).tip_position_m
    file_tip = nominal.solve(goal, plan.lams[-1]).tip_position_m
    tip, cov = wf.tip(lam, goal, TAU_COV)
    assert np.linalg.norm(file_tip - true_tip) > 0.5e-3
    assert np.linalg.norm(tip - true_tip) < 0.1 * np.linalg.norm(file_tip - true_tip)
    assert np.linalg.norm(tip - true_tip) < 3.0 * np.sqrt(np.trace(cov)) + 1e-5


def test_a_single_outlier_is_dropped_but_a_persistent_disagreement_moves_the_world(setting) -> None:  # type: ignore[no-untyped-def]
    plan, nominal, truth, _, taus = setting
    # Settle on the file's world first: its own readings, many of them.
    readings = _readings(nominal, plan.lams[0], taus[:12])
    spiked = WorldFilter(nominal)
    for tau, eq, exc in readings:
        spiked.update(eq.lam, tau, TAU_COV, exc, 0.1)
    tau, eq, exc = readings[-1]
    before = spiked.theta.copy()
    # One frame 60 um off (a slipped encoder count burst): held back, nothing moves.
    out = spiked.update(eq.lam, tau, TAU_COV, exc + np.array([60e-6, 0, 0, 0]), 0.1)
    assert out.status == "held"
    assert np.array_equal(spiked.theta, before)
    out = spiked.update(eq.lam, tau, TAU_COV, exc, 0.1)
    assert out.status == "accepted"
    # The truth's readings, every frame off the settled world: taken, and the world moves.
    wrong = _readings(truth, plan.lams[0], taus[:12])[-1]
    statuses = [spiked.update(eq.lam, wrong[0], TAU_COV, wrong[2], 0.1).status for _ in range(3)]
    assert statuses[0] == "held" and statuses[1] in ("inflated", "accepted")
    assert np.linalg.norm((spiked.theta - before) / spiked.layout.prior_std) > 0.5


def test_the_uncertainty_table_is_read_from_a_problem_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from crhil.config import load_problem
    from crhil.errors import ConfigError

    text = (open("crhil/problems/bar.toml").read()
            + "\n[world.uncertainty]\nobstacle_position_std_m = 0.001\n")
    path = tmp_path / "bar.toml"
    path.write_text(text.replace("[[obstacle]]", "[world]\n\n[[obstacle]]", 0))
    problem = load_problem(path)
    assert problem.uncertainty.obstacle_position_std_m == 0.001
    assert problem.as_dict()["world"]["uncertainty"]["obstacle_position_std_m"] == 0.001
    path.write_text(text.replace("0.001", "-1"))
    with pytest.raises(ConfigError, match="obstacle_position_std_m must be a positive number"):
        load_problem(path)


def test_no_solid_core_is_left_where_the_robot_is_seen_to_be() -> None:
    from dataclasses import replace

    from crhil.config import load_problem
    from crhil.estimation.world import free_where_observed

    problem = load_problem("crhil/problems/excursion.toml")
    model = StaticsModel(problem.robot, problem.world)
    goal = model.solve(np.array(problem.goal.tau), problem.goal.lambda_guess)
    assert goal.converged and goal.clearance_m > 0.0
    # An estimate of the ball 0.6 mm nearer the leaning robot than the shape allows: its core
    # now takes in part of the measured shape, its field (the forces) the same as the estimate's.
    ball = problem.world.obstacles[0]
    grown = replace(ball, radius_m=ball.radius_m + goal.clearance_m + 6e-4)
    estimated = StaticsModel(problem.robot, replace(problem.world, obstacles=(grown,)))
    here = estimated.solve(goal.tau, goal.lam)
    assert here.clearance_m < -5e-4 and not here.collision_free
    free, shrunk_m = free_where_observed(estimated, here, 1e-4)
    there = free.solve(goal.tau, goal.lam)
    assert there.clearance_m == pytest.approx(1e-4, abs=2e-6)
    assert shrunk_m == pytest.approx(grown.radius_m - free.world.obstacles[0].radius_m)
    assert np.array_equal(there.lam, here.lam) and np.array_equal(there.tip_position_m, here.tip_position_m)
    assert free.world.obstacles[0].field_radius_m == grown.field_radius_m
    # A shape that clears every core by the margin changes nothing.
    same, none = free_where_observed(model, goal, 1e-4)
    assert same is model and none == 0.0


def test_a_tip_tracker_sharpens_the_world_and_learns_its_own_registration(setting) -> None:  # type: ignore[no-untyped-def]
    from crhil.estimation.sensors import TipTracker

    plan, nominal, truth, theta, taus = setting
    tracker = TipTracker(noise_std_m=2e-4, registration_std_m=5e-4, rate_hz=40.0)
    offset = np.array([4e-4, -3e-4, 2e-4])  # the registration's true error
    rng = np.random.default_rng(7)
    alone, tracked = WorldFilter(nominal), WorldFilter(nominal, tracker=tracker)
    lam_a = lam_t = plan.lams[0]
    readings = _readings(truth, plan.lams[0], taus)
    for tau, eq, exc in readings:
        u = alone.update(lam_a, tau, TAU_COV, exc, 0.1)
        lam_a = u.lam if u.lam is not None else lam_a
        tip = eq.tip_position_m + offset + rng.normal(0.0, tracker.noise_std_m, 3)
        u = tracked.update(lam_t, tau, TAU_COV, exc, 0.1, tip_m=tip)
        lam_t = u.lam if u.lam is not None else lam_t
    assert tracked.layout.names[-3:] == ("tracker.dx_m", "tracker.dy_m", "tracker.dz_m")
    # The registration is learnt (the excursions fix the rod, the tip the offset): all three excited.
    assert tracked.excited()[-3:].all()
    truth_theta = np.concatenate([theta, offset])
    z = (tracked.theta - truth_theta) / tracked.std
    assert np.all(np.abs(z[tracked.excited()]) < 3.0), z
    # The goal's tip, predicted in each estimated world: the tracker's is as right and surer.
    goal = plan.taus[-1]
    true_tip = truth.solve(goal, readings[-1][1].lam).tip_position_m
    tip_a, cov_a = alone.tip(lam_a, goal, TAU_COV)
    tip_t, cov_t = tracked.tip(lam_t, goal, TAU_COV)
    assert np.linalg.norm(tip_t - true_tip) < 3.0 * np.sqrt(np.trace(cov_t)) + 1e-5
    assert np.trace(cov_t) < np.trace(cov_a)
    # Without a tracker reading the update is the excursions' alone.
    assert tracked.update(lam_t, goal, TAU_COV, readings[-1][2], 0.1).status in ("accepted", "inflated")


def test_a_filter_surer_than_its_readings_refuses_them_until_reopened(setting) -> None:  # type: ignore[no-untyped-def]
    plan, nominal, truth, theta, taus = setting
    readings = _readings(truth, plan.lams[0], taus)
    wf = WorldFilter(nominal)
    # Sure of the file's world (as a filter is after a motion that left a direction unexcited).
    wf.p = np.diag((1e-3 * wf.layout.prior_std) ** 2)
    statuses = []
    for tau, eq, exc in readings[8:12]:
        statuses.append(wf.update(eq.lam, tau, TAU_COV, exc, 0.1).status)
    assert statuses.count("unexplained") >= 1 and "accepted" not in statuses
    before = wf.theta.copy()
    wf.reopen()
    assert wf.reopened == 1
    np.testing.assert_allclose(wf.std, wf.layout.prior_std)
    np.testing.assert_array_equal(wf.theta, before)
    tau, eq, exc = readings[12]
    out = wf.update(eq.lam, tau, TAU_COV, exc, 0.1)
    assert out.status in ("accepted", "inflated")
    assert np.linalg.norm(wf.theta - theta) < np.linalg.norm(before - theta)


def test_a_refit_no_world_explains_is_dropped_not_taken_as_a_sigma(setting) -> None:  # type: ignore[no-untyped-def]
    from crhil.estimation.world import _Reading

    plan, nominal, truth, theta, taus = setting
    wf = WorldFilter(nominal)
    # Kept readings of two worlds at once (as across a fold the estimate missed): the file's and
    # one 3 mm off; each reading's equilibrium on the branch it was read on.
    mixed = _readings(nominal, plan.lams[0], taus[:10]) + _readings(truth, plan.lams[0], taus)[10:20]
    mixed += [(tau, eq, exc + np.array([0.0, 80e-6, 0.0, -80e-6])) for tau, eq, exc in
              _readings(nominal, plan.lams[0], taus)[20:30]]
    wf._buffer = [_Reading(np.array(tau), exc, TAU_COV, eq.lam) for tau, eq, exc in mixed]
    before_theta, before_std = wf.theta.copy(), wf.std.copy()
    for _ in range(500):
        wf._advance_refit()
        if wf._refit is None and (wf.refits or wf.rejected_refits):
            break
    assert wf.rejected_refits == 1 and wf.refits == 0
    np.testing.assert_array_equal(wf.theta, before_theta)
    np.testing.assert_array_equal(wf.std, before_std)
    assert len(wf._buffer) == 1

