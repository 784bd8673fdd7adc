"""The swept-backbone test: its quick accept never changes a verdict of the pointwise test, and the
compiled routine gives its numpy twin's verdicts."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.model import StaticsModel
from crhil.planning import continuation as cont
from crhil.planning import edge_loop, sweep


def _pointwise(model, a, b) -> bool:  # type: ignore[no-untyped-def]
    """The test written out: rods paired by arc length, each pair's move below the sum of its clearances."""
    la, lb = float(a.tau[2]), float(b.tau[2])
    n = a.positions_m.shape[0] - 1
    s = np.union1d(np.linspace(0.0, la, n + 1), np.linspace(0.0, lb, n + 1))
    pa, pb = sweep.resample(a.positions_m, la, s), sweep.resample(b.positions_m, lb, s)
    c_a, c_b = sweep.point_clearances(model.world, pa), sweep.point_clearances(model.world, pb)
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


def _pairs(ss, count=600):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    return [(ss[i], ss[j]) for i, j in rng.integers(len(ss), size=(count, 2))]


def test_quick_accept_gives_the_pointwise_verdict(states):
    model, ss = states
    verdicts = []
    for a, b in _pairs(ss):
        verdict = cont.swept_clear(model, a, b)
        assert verdict == _pointwise(model, a, b)
        assert sweep.swept_clear_numpy(model.world, a.backbone, b.backbone) == verdict
        verdicts.append(verdict)
    assert any(verdicts) and not all(verdicts)  # both outcomes exercised


def test_the_compiled_routine_serves_the_planner_with_its_twins_verdicts(states):
    """On a machine with a compiler the C routine answers (every state has its address), with the
    numpy twin's verdict and chord, including the cases its quick accept does not decide."""
    model, ss = states
    assert sweep.compiled()
    assert all(s.backbone._address for s in ss)
    undecided = 0
    for a, b in _pairs(ss):
        quick = a.clearance_m - 0.5 * a.chord_m + b.clearance_m - 0.5 * b.chord_m
        d = b.positions_m - a.positions_m
        undecided += bool(np.max(np.linalg.norm(d, axis=1)) >= quick)
        assert sweep.swept_clear(model.world, a.backbone, b.backbone) == \
            sweep.swept_clear_numpy(model.world, a.backbone, b.backbone)
    assert undecided > 100
    for s in ss:
        d = np.diff(s.positions_m, axis=0)
        assert s.chord_m == pytest.approx(float(np.max(np.linalg.norm(d, axis=1))), rel=1e-15, abs=0.0)


def test_a_backbone_too_long_for_the_routine_takes_the_numpy_twin(states):
    model, ss = states
    a, b = ss[0], ss[1]
    n = sweep.MAX_STEPS + 1
    s = np.linspace(0.0, 1.0, n + 1)
    fine = [sweep.Backbone(sweep.resample(x.positions_m, 1.0, s), x.backbone.length_m, x.clearance_m)
            for x in (a, b)]
    assert not fine[0]._address and fine[0].positions_m.shape == (n + 1, 3)
    assert sweep.swept_clear(model.world, *fine) == sweep.swept_clear_numpy(model.world, *fine)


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
    np.testing.assert_allclose(sweep.point_clearances(model.world, pts), expected, rtol=0, atol=1e-15)


def test_the_backbone_is_the_shapes_nodes(states):
    """``StaticsModel.backbone_m`` (the solver's own Lambda(0)) is ``shape``'s positions to rounding."""
    model, _ = states
    eq = model.solve(np.array([3.0, -2.0, 0.06]), None)
    np.testing.assert_allclose(model.backbone_m(eq), model.shape(eq.lam, eq.tau).positions_m, rtol=0, atol=1e-15)


def test_without_a_compiler_the_planners_edges_are_the_same(monkeypatch):
    """A machine without a C compiler checks every step with the numpy twin, and gets the same edges:
    near the bar, where the swept test cuts steps short (the compiled continuation too)."""
    from crhil.bench.statics import bundled_problem
    from crhil.planning.atlas import Metric
    from crhil.planning.settings import default_config

    bar = bundled_problem("bar")
    model = StaticsModel(bar.robot, bar.world, n_steps=bar.n_steps)
    # A node of the default planner's bar tree (seed 0), pressed against the bar's field.
    lam = np.array([-0.12017577225231282, -0.21190878486696738, 0.020138078673629857, -3.39791844470128,
                    -7.341147526250903e-08, -8.695769177881289])
    eq = model.solve(np.array([-0.08252312516905302, 8.0, 0.07649134303985983]), lam)
    tau = np.array([-0.3512438426321065, 5.839855725419579, 0.06354217253997961])
    slope = np.array([0.029351564419713122, 0.010596412007951188, -0.007189584805406181, 0.23592289826057863,
                      2.0871738738748907e-07, 1.5248276575751092])
    metric = Metric.of(default_config().metric)
    verdicts: list[bool] = []
    test = sweep.swept_clear

    def counted(world, a, b):  # type: ignore[no-untyped-def]
        verdicts.append(test(world, a, b))
        return verdicts[-1]

    monkeypatch.setattr(sweep, "swept_clear", counted)

    def edges() -> list[tuple[bool, str, bool, list[float]]]:
        out = []
        for halvings in (0, 3):
            settings = cont.ContinuationSettings(step=8.0, max_halvings=1, sweep_halvings=halvings)
            e = cont.continue_edge(model, cont.State.of(eq, model), tau, slope, metric, settings, partial=True)
            out.append((e.valid, e.reason, e.truncated, [float(x.tau[2]) for x in e.states]))
        return out

    looped = edges()  # the compiled continuation calls the C routine itself
    assert not verdicts
    monkeypatch.setattr(edge_loop, "follow_edge", lambda *a, **k: None)  # the Python continuation
    compiled, compiled_verdicts = edges(), list(verdicts)
    assert compiled == looped
    verdicts.clear()
    monkeypatch.setattr(sweep, "_library", lambda: None)
    assert not cont.State.of(eq, model).backbone._address
    assert edges() == compiled and verdicts == compiled_verdicts
    assert compiled[0][1] == cont._SWEPT and compiled[1][0] and True in verdicts and False in verdicts
