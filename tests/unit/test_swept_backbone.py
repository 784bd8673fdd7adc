"""The swept-backbone test: its quick accept never changes a verdict of the pointwise test."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.model import StaticsModel
from crhil.planning import continuation as cont


def _pointwise(model, a, b) -> bool:  # type: ignore[no-untyped-def]
    """The test written out: rods paired by arc length, each pair's move below the sum of its clearances."""
    la, lb = float(a.tau[2]), float(b.tau[2])
    n = a.positions_m.shape[0] - 1
    s = np.union1d(np.linspace(0.0, la, n + 1), np.linspace(0.0, lb, n + 1))
    pa, pb = cont._resample(a.positions_m, la, s), cont._resample(b.positions_m, lb, s)
    c_a, c_b = cont.point_clearances(model, pa), cont.point_clearances(model, pb)
    return bool(np.all(np.linalg.norm(pb - pa, axis=1) < c_a + c_b))


@pytest.fixture(scope="module")
def states(scenario2):
    model = StaticsModel(scenario2.robot, scenario2.world, n_steps=scenario2.n_steps)
    rng = np.random.default_rng(2)
    start = model.solve(np.array(scenario2.start.tau), None)
    out = []
    for _ in range(60):
        tau = np.clip(start.tau + rng.normal(size=3) * np.array([6.0, 6.0, 0.01]),
                      model.robot.tau_lower, model.robot.tau_upper)
        eq = model.solve(tau, start.lam)
        if eq.converged and eq.clearance_m > 0.0:
            out.append(cont.State.of(eq, model))
    assert len(out) >= 30
    return model, out


def test_quick_accept_gives_the_pointwise_verdict(states):
    model, ss = states
    rng = np.random.default_rng(0)
    verdicts = []
    for _ in range(600):
        i, j = rng.integers(len(ss), size=2)
        verdict = cont.swept_clear(model, ss[i], ss[j])
        assert verdict == _pointwise(model, ss[i], ss[j])
        verdicts.append(verdict)
    assert any(verdicts) and not all(verdicts)  # both outcomes exercised


def test_point_clearances_match_each_solid_alone(states):
    model, ss = states
    pts = ss[0].positions_m
    expected = np.full(len(pts), np.inf)
    for ob in model.world.obstacles:
        a, b = np.asarray(ob.start_m), np.asarray(ob.end_m)
        seg = b - a
        for k, p in enumerate(pts):
            t = 0.0 if seg @ seg == 0.0 else float(np.clip((p - a) @ seg / (seg @ seg), 0.0, 1.0))
            expected[k] = min(expected[k], np.linalg.norm(p - (a + t * seg)) - ob.radius_m)
    np.testing.assert_allclose(cont.point_clearances(model, pts), expected, rtol=0, atol=1e-15)
