"""The run's estimator with a tip tracker: world corrections pair the tip with the tau of its instant."""

from __future__ import annotations

import numpy as np

from crhil.estimation import ManifoldEstimator
from crhil.estimation.joint import JointEstimator
from crhil.estimation.sensors import SensorReading, TipTracker
from crhil.estimation.simulation import line_path, simulate_motion
from crhil.estimation.world import WorldParameters, WorldUncertainty
from crhil.execution.plan_view import ExecutionPlan
from crhil.model import StaticsModel


def test_world_corrections_wait_for_a_tracker_reading_and_go_on_without_a_silent_tracker() -> None:
    plan = ExecutionPlan.from_plan_file("plans/bar.mcap")
    nominal = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
    layout = WorldParameters(plan.robot, plan.world, WorldUncertainty())
    robot, world = layout.world_at(np.array([2e-3, 0.0, -1e-3, np.log(1.5), 0.0, 0.0]))
    truth = StaticsModel(robot, world, n_steps=plan.n_steps)
    rng = np.random.default_rng(3)
    commanded = np.vstack([line_path(a, b, 6) for a, b in zip(plan.taus[:8], plan.taus[1:9], strict=True)])
    steps = simulate_motion(truth, commanded, plan.lams[0], rng)
    tracker = TipTracker(noise_std_m=2e-4, registration_std_m=3e-4, rate_hz=10.0)
    ekf = ManifoldEstimator(nominal, lam=plan.lams[0], tau=plan.taus[0], dt_s=0.02)
    joint = JointEstimator(nominal, ekf, uncertainty=plan.uncertainty, tracker=tracker)
    corrected_with, corrected_without = [], []
    for k, step in enumerate(steps[1:], start=1):
        # A reading every seventh update (out of step with the world's five), none after update 30.
        has_tip = k % 7 == 0 and k <= 30
        tip = None
        if has_tip:
            eq = truth.solve(step.tau, step.lam)
            tip = eq.tip_position_m + np.array([3e-4, 0.0, 0.0]) + rng.normal(0.0, 2e-4, 3)
        reading = SensorReading(step.reading.tension_n, step.reading.excursion_m, step.reading.length_m,
                                tip_position_m=tip)
        before = joint.world_estimate.updates if joint.world_estimate is not None else 0
        joint.update(reading, step.commanded_delta_tau)
        after = joint.world_estimate.updates if joint.world_estimate is not None else 0
        if after > before:
            (corrected_with if has_tip else corrected_without).append(k)
    # While the tracker reads, every correction is on an update that brought the tip.
    assert corrected_with and all(k <= 30 for k in corrected_with)
    assert joint.tip_readings == len(corrected_with)
    assert not [k for k in corrected_without if k <= 30]
    # Silent after update 30: the world goes on without it, every two world periods at most.
    late = [k for k in corrected_without if k > 30]
    assert late and np.max(np.diff([max(corrected_with), *late])) <= 2 * joint.world_every
    assert joint.world_estimate is not None and joint.world_estimate.names[-3:] == (
        "tracker.dx_m", "tracker.dy_m", "tracker.dz_m")


def test_opposite_encoders_flagged_within_half_a_second_are_the_models_error() -> None:
    from dataclasses import replace

    plan = ExecutionPlan.from_plan_file("plans/bar.mcap")
    nominal = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
    ekf = ManifoldEstimator(nominal, lam=plan.lams[0], tau=plan.taus[0], dt_s=0.02)
    joint = JointEstimator(nominal, ekf)
    base = ekf.update(SensorReading(nominal.robot.tendon_tensions(plan.taus[0]),
                                    nominal.measure(plan.lams[0], plan.taus[0]).tendon_excursions_m,
                                    float(plan.taus[0][2])), np.zeros(3))
    first = joint._model_not_sensors(replace(base, flagged=("encoder_0",), newly_flagged=("encoder_0",)))
    assert first.flagged == ("encoder_0",)  # one encoder: it may be stuck
    joint._count += 3
    second = joint._model_not_sensors(replace(base, flagged=("encoder_0", "encoder_2"),
                                              newly_flagged=("encoder_2",)))
    assert second.flagged == () and second.newly_flagged == ()
    assert joint.withdrawn_flags == 2
    # The first flag was logged when it came: its withdrawal is (the second was never flagged).
    assert second.withdrawn == ("encoder_0",)
    # Far apart, they are two sensors' faults.
    joint._model_not_sensors(replace(base, flagged=("encoder_1",), newly_flagged=("encoder_1",)))
    joint._count += 100
    late = joint._model_not_sensors(replace(base, flagged=("encoder_1", "encoder_3"), newly_flagged=("encoder_3",)))
    assert late.flagged == ("encoder_1", "encoder_3")
