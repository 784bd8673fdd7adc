"""The planner's compiled continuation (``crhil.planning.edge_loop``) gives its Python twin's edges,
to the bit: the same verdicts, reasons, solves and points on random edges of scenarios 1, 2 and bar."""

from __future__ import annotations

import collections
from dataclasses import replace

import numpy as np
import pytest

from crhil.model import Check, StabilityMode, StaticsModel
from crhil.planning import config_from_mapping, continuation, edge_loop
from crhil.planning.run_context import open_run


def _python_edge(monkeypatch, *args, **kwargs):  # type: ignore[no-untyped-def]
    with monkeypatch.context() as m:
        m.setattr(edge_loop, "follow_edge", lambda *a, **k: None)
        return continuation.continue_edge(*args, **kwargs)


def _same_edges(a, b) -> None:  # type: ignore[no-untyped-def]
    assert (a.valid, a.reason, a.solves, a.truncated, len(a.states)) == \
        (b.valid, b.reason, b.solves, b.truncated, len(b.states))
    assert a.cost_mm.hex() == b.cost_mm.hex()
    for sa, sb in zip(a.states, b.states, strict=True):
        for name in ("lam", "tau", "tip_position_m", "positions_m", "jacobian_lambda"):
            assert np.array_equal(getattr(sa, name), getattr(sb, name)), name
        assert (sa.clearance_m, sa.det_sign) == (sb.clearance_m, sb.det_sign)


@pytest.mark.parametrize(("name", "stability", "edges"), [
    ("scenario1", "rank", "rank"), ("scenario2", "energy", "energy"), ("bar", "energy", "energy"),
    # From scenario 1's saddle start every energy edge meets points the Morse index's quick test
    # cannot call: there the compiled loop hands the edge back, and Python decides.
    ("scenario1", "rank", "energy"),
])
def test_the_compiled_continuation_gives_the_python_edges(request, monkeypatch, name, stability, edges) -> None:
    problem = request.getfixturevalue(name)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    config = config_from_mapping(problem.planner, name, stability=stability, max_nodes=300)
    run = open_run(model, problem.start, [problem.goal], config, None, 0)
    assert not hasattr(run, "status")
    if edges != stability:
        check = Check(StabilityMode(edges), explain=False)
        run.settings, run.optional_settings = (replace(run.settings, check=check),
                                               replace(run.optional_settings, check=check))
    rng = np.random.default_rng(7)
    pool = [run.root, *run.goal_states]
    lower, upper = model.robot.tau_lower, model.robot.tau_upper
    reasons: collections.Counter[str] = collections.Counter()
    served = 0
    for k in range(160):
        a = pool[int(rng.integers(len(pool)))]
        tangent = run.tangent_at(a)
        kind = k % 4
        settings, overrides = run.settings, {}
        if kind == 3:  # a join onto a known node, optional (connect_halvings, connect_iterations)
            b = pool[int(rng.integers(len(pool)))]
            tau, lam_target = b.tau, b.lam
            settings = run.optional_settings
            overrides = {"max_halvings": config.connect_halvings, "max_iterations": config.connect_iterations}
        else:
            spread = np.array([4.0, 4.0, 0.004]) * (1 + kind * 3)
            tau, lam_target = np.clip(a.tau + rng.normal(size=3) * spread, lower, upper), None
            overrides = {"partial": kind != 2}
        slope = tangent @ (tau - a.tau)
        served += edge_loop.follow_edge(model, a, tau, settings.check, settings.follow_settings(
            overrides.get("max_halvings"), overrides.get("max_iterations")), slope, run.metric.diagonal,
            lam_target) is not None
        compiled = continuation.continue_edge(model, a, tau, slope, run.metric, settings, lam_target=lam_target,
                                              **overrides)
        python = _python_edge(monkeypatch, model, a, tau, slope, run.metric, settings, lam_target=lam_target,
                              **overrides)
        _same_edges(compiled, python)
        reasons[compiled.reason.split(" (")[0] if compiled.reason else ("reached" if compiled.valid else "?")] += 1
        if compiled.valid and len(pool) < 40:
            pool.append(compiled.end)
    if edges == stability:
        assert served >= 150  # the compiled loop answered nearly every edge itself
    else:
        assert served < 160  # some handed back
    assert reasons["reached"] > 20 and len(reasons) >= 3, reasons  # successes and several kinds of failure


def test_a_state_made_by_hand_gives_the_same_edges(scenario2, monkeypatch) -> None:
    """A ``State`` built from its fields (a row-major F_lambda, no F_lambda at all) starts the same
    compiled edges as the Python loop's."""
    model = StaticsModel(scenario2.robot, scenario2.world, n_steps=scenario2.n_steps)
    config = config_from_mapping(scenario2.planner, "scenario2", max_nodes=300)
    run = open_run(model, scenario2.start, [scenario2.goal], config, None, 0)
    root = run.root
    fields = (root.lam.copy(), root.tau.copy(), root.tip_position_m.copy(), root.clearance_m, root.det_sign,
              root.positions_m.copy())
    tangent = run.tangent_at(root)
    tau = root.tau + np.array([6.0, -4.0, 0.003])
    for jacobian in (np.ascontiguousarray(root.jacobian_lambda), None):
        start = continuation.State(*fields, jacobian)
        args = (model, start, tau, tangent @ (tau - root.tau), run.metric, run.settings)
        assert edge_loop.follow_edge(model, start, tau, run.settings.check, run.settings.follow_settings(),
                                     args[3], run.metric.diagonal, None) is not None
        edge = continuation.continue_edge(*args, partial=True)
        assert edge.valid and len(edge.states) >= 2
        _same_edges(edge, _python_edge(monkeypatch, *args, partial=True))
