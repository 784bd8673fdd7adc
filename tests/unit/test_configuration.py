"""The configuration values and the quantities their owners derive: tensions, tau, the robot match."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from crhil.execution.plan_view import ExecutionPlan
from crhil.model import Configuration, Endpoint, RobotParameters, World
from crhil.model.parameters import ROBOT_MATCH_REL_TOL

ROBOT = RobotParameters()


def test_tensions_and_net_actuation_are_inverse_on_the_single_tendon_tensions() -> None:
    rng = np.random.default_rng(0)
    taus = np.column_stack([rng.uniform(-70, 70, (50, 2)), rng.uniform(0.025, 0.1, 50)])
    tensions = ROBOT.tendon_tensions(taus)
    assert tensions.shape == (50, 4) and np.all(tensions >= 0.0)
    # At most one tendon of each pair pulls.
    assert np.all(tensions[:, 0] * tensions[:, 2] == 0.0) and np.all(tensions[:, 1] * tensions[:, 3] == 0.0)
    for tau, t in zip(taus, tensions, strict=True):
        np.testing.assert_array_equal(ROBOT.tendon_tensions(tau), t)
        np.testing.assert_allclose(ROBOT.net_actuation(t, tau[2]), tau, rtol=0.0, atol=1e-12)


def test_a_zero_tension_keeps_the_sign_max_gives_it() -> None:
    for t1 in (0.0, -0.0):
        expected = [max(t1, 0.0), max(-t1, 0.0)]
        got = ROBOT.tendon_tensions(np.array([t1, 1.0, 0.05]))[[0, 2]]
        assert [np.signbit(v) for v in got] == [np.signbit(v) for v in expected]


def test_net_actuation_within_limits_clips_a_noisy_reading() -> None:
    tensions = np.array([ROBOT.max_tension_n + 1.0, 0.0, 0.0, 0.0])
    assert ROBOT.net_actuation(tensions, 0.2)[0] == ROBOT.max_tension_n + 1.0
    np.testing.assert_array_equal(ROBOT.net_actuation(tensions, 0.2, within_limits=True),
                                  [ROBOT.max_tension_n, 0.0, ROBOT.max_length_m])


def test_one_robot_comparison_for_robots_and_stored_fingerprints() -> None:
    assert ROBOT.matches(RobotParameters()) and ROBOT.differing(ROBOT.fingerprint()) == ()
    near = replace(ROBOT, youngs_modulus_pa=ROBOT.youngs_modulus_pa * (1 + 0.1 * ROBOT_MATCH_REL_TOL))
    assert ROBOT.matches(near)
    off = replace(ROBOT, tendon_offset_m=0.012, max_tension_n=60.0)
    assert ROBOT.differing(off) == ("tendon_offset_m", "max_tension_n")
    stored = {**ROBOT.fingerprint(), "colour": 1.0, "max_tension_n": True}
    del stored["min_length_m"]
    assert ROBOT.differing(stored) == ("max_tension_n", "min_length_m", "colour")


def test_one_endpoint_for_problem_files_and_planners() -> None:
    eq = SimpleNamespace(tau=np.array([1.0, 2.0, 0.05]), lam=np.arange(6.0))
    end = Endpoint.of(eq)
    assert end == Endpoint((1.0, 2.0, 0.05), (0.0, 1.0, 2.0, 3.0, 4.0, 5.0))
    assert Endpoint.of(end) is end
    assert Endpoint.of(SimpleNamespace(tau=[0.0, 0.0, 0.05], lambda_guess=None)).lambda_guess is None
    assert end.as_dict() == {"tau": [1.0, 2.0, 0.05], "lambda_guess": [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]}


def test_a_configuration_stacks_and_splits_the_manifold_coordinates() -> None:
    c = Configuration(np.arange(6.0), np.array([1.0, -1.0, 0.05]))
    np.testing.assert_array_equal(c.x, [0, 1, 2, 3, 4, 5, 1, -1, 0.05])
    back = Configuration.from_x(c.x)
    np.testing.assert_array_equal(back.lam, c.lam)
    np.testing.assert_array_equal(back.tau, c.tau)
    np.testing.assert_array_equal(Configuration.of(SimpleNamespace(lam=c.lam, tau=c.tau)).x, c.x)


def test_a_hand_made_plan_reads_chart_ids_where_its_states_have_them() -> None:
    tip = np.zeros(3)
    states = [SimpleNamespace(lam=np.zeros(6), tau=np.array([0.0, 0.0, 0.05]), tip_position_m=tip, chart_id=3),
              SimpleNamespace(lam=np.ones(6), tau=np.array([1.0, 0.0, 0.05]), tip_position_m=tip)]
    plan = ExecutionPlan.through(states, robot=ROBOT, world=World(), source="hand")
    assert plan.lams.shape == (2, 6) and plan.taus.shape == (2, 3) and plan.tips.shape == (2, 3)
    assert plan.chart_ids.tolist() == [3, -1] and plan.charts == {} and plan.n_steps is None


@pytest.mark.parametrize("name", ["bar", "scenario2"])
def test_a_shipped_plan_file_reads_as_before(name: str) -> None:
    from crhil.records.plan_file import read_plan

    path = f"plans/{name}.mcap"
    plan, stored = ExecutionPlan.from_plan_file(path), read_plan(path)
    np.testing.assert_array_equal(plan.lams, [w.lam for w in stored.waypoints])
    np.testing.assert_array_equal(plan.taus, [w.tau for w in stored.waypoints])
    assert plan.chart_ids.tolist() == [w.chart_id for w in stored.waypoints]
    assert plan.source == path and plan.config["seed"] == stored.seed
