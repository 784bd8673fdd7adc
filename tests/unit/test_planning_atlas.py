"""Chart math: Phi spans ker [F_lambda F_tau], psi lands on F = 0, the membership tests behave."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.model import StaticsModel
from crhil.planning import Atlas, Metric
from crhil.planning import atlas as at
from crhil.planning.atlas import PAPER_METRIC_DIAGONAL


@pytest.fixture(scope="module")
def model1(scenario1):
    return StaticsModel(scenario1.robot, scenario1.world, n_steps=scenario1.n_steps)


@pytest.fixture(scope="module")
def start1(model1, scenario1):
    eq = model1.solve(np.array(scenario1.start.tau), np.array(scenario1.start.lambda_guess))
    assert eq.rank_valid
    return eq


METRIC = Metric.of(PAPER_METRIC_DIAGONAL)


def test_basis_spans_the_kernel_of_the_jacobian(model1, start1):
    _, f_lam, f_tau = model1.residual_jacobian(start1.lam, start1.tau)
    phi = model1.tangent_basis(start1.lam, start1.tau)
    jac = np.hstack([f_lam, f_tau])
    assert phi.shape == (9, 3)
    assert np.linalg.norm(jac @ phi) < 1e-9 * np.linalg.norm(jac)
    assert np.linalg.matrix_rank(phi) == 3
    np.testing.assert_array_equal(phi[6:], np.eye(3))


def test_psi_projects_chart_points_onto_the_manifold(model1, start1):
    phi = model1.tangent_basis(start1.lam, start1.tau)
    rng = np.random.default_rng(3)
    for _ in range(8):
        y = rng.normal(size=3) * np.array([0.5, 0.5, 5e-4])
        guess = start1.x + phi @ y
        eq = model1.solve(guess[6:], guess[:6])  # psi_c: tau fixed, lambda solved
        assert eq.converged
        assert np.max(np.abs(model1.residual(eq.lam, eq.tau))) < 1e-8
        np.testing.assert_allclose(eq.tau, start1.tau + y)
        # Within the chart radius the tangent plane stays within epsilon
        # (scenario 1's start is close to a bifurcation in tau2, so the
        # manifold bends hard there: up to 1.4 for a 3.4 step).
        assert METRIC.norm(phi @ y) <= 6.0
        assert METRIC.norm(eq.x - guess) < 5.0


def _chart(origin, basis, radius=6.0, epsilon=5.0, neighbours=()):  # type: ignore[no-untyped-def]
    ids = tuple(j for j, _ in neighbours)
    ys = np.array([y for _, y in neighbours]).reshape(len(ids), 3)
    return at.Chart(0, origin, basis, radius, epsilon, ids, ys)


def test_coordinates_invert_the_chart_map():
    rng = np.random.default_rng(0)
    basis = np.vstack([rng.normal(size=(6, 3)), np.eye(3)])
    c = _chart(rng.normal(size=9), basis)
    y = rng.normal(size=3)
    np.testing.assert_allclose(at.coordinates(c, at.ambient(c, y), METRIC), y, atol=1e-12)
    # Adding an M-normal offset leaves the coordinates unchanged.
    p, gram = at.projector(basis, METRIC)
    normal = rng.normal(size=9)
    normal -= basis @ (p @ normal)
    np.testing.assert_allclose(at.coordinates(c, at.ambient(c, y) + normal, METRIC), y, atol=1e-10)
    np.testing.assert_allclose(gram, basis.T @ np.diag(METRIC.diagonal) @ basis)


def test_radius_and_epsilon_criteria():
    basis = np.vstack([np.zeros((6, 3)), np.eye(3)])
    c = _chart(np.zeros(9), basis, radius=6.0, epsilon=2.0)
    inside = np.zeros(9)
    inside[6] = 5.0  # 5 N of tau1: ||Phi y||_M = 5
    assert at.within_radius(c, at.coordinates(c, inside, METRIC), METRIC)
    assert at.contains(c, inside, METRIC)
    far = inside.copy()
    far[6] = 7.0
    assert not at.within_radius(c, at.coordinates(c, far, METRIC), METRIC)
    assert not at.contains(c, far, METRIC)
    off = inside.copy()
    off[3] = 3.0  # 3 N of n_x off the tangent plane: 0.89 * 3 = 2.7 > epsilon
    y = at.coordinates(c, off, METRIC)
    assert at.within_radius(c, y, METRIC)
    assert not at.within_epsilon(c, y, off, METRIC)
    assert not at.contains(c, off, METRIC)


def test_half_space_inequalities_split_two_neighbours_at_the_bisector():
    basis = np.vstack([np.zeros((6, 3)), np.eye(3)])
    yj = np.array([4.0, 0.0, 0.0])
    c = _chart(np.zeros(9), basis, radius=10.0, neighbours=[(7, yj)])
    assert at.violated_neighbours(c, np.array([1.9, 3.0, 0.0]), METRIC) == ()
    assert at.violated_neighbours(c, np.array([2.1, -3.0, 0.0]), METRIC) == (7,)


def test_atlas_links_neighbours_within_2r_and_assigns_points(model1, start1):
    atlas = Atlas(METRIC, radius=6.0, epsilon=5.0)
    phi = model1.tangent_basis(start1.lam, start1.tau)
    c0 = atlas.add(start1.x, phi)
    step = np.array([5.0, 0.0, 0.0])
    eq = model1.solve(start1.tau - step, start1.lam - phi[:6] @ step)
    assert eq.rank_valid
    c1 = atlas.add(eq.x, model1.tangent_basis(eq.lam, eq.tau))
    assert atlas.neighbour_ids(c0) == (c1,) and atlas.neighbour_ids(c1) == (c0,)
    chart0 = atlas.chart(c0)
    assert chart0.neighbour_y.shape == (1, 3)
    # The midpoint sits on the bisector; points near each origin go to that chart.
    assert atlas.assign(c0, start1.x) == c0
    assert atlas.assign(c0, eq.x) == c1
    far = start1.x + phi @ np.array([0.0, 8.0, 0.0])  # 8 N of tau2: beyond R = 6 of both
    assert atlas.assign(c0, far) is None
    rng = np.random.default_rng(0)
    counts_before = list(atlas.samples)
    picks = [atlas.choose(rng) for _ in range(20)]
    assert sum(atlas.samples) - sum(counts_before) == 20
    assert set(picks) <= {c0, c1}
    z = np.array([1.0, 2.0, 2.0])
    assert np.isclose(METRIC.norm(atlas.basis(c0) @ atlas.whiten(c0, z)), 3.0)


def test_the_growing_atlas_and_its_frozen_charts_give_one_membership():
    """The planner's Atlas and the executor's frozen charts answer from the same tests."""
    rng = np.random.default_rng(5)
    atlas = Atlas(METRIC, radius=6.0, epsilon=5.0)
    for _ in range(12):
        basis = np.vstack([0.3 * rng.normal(size=(6, 3)), np.eye(3)])
        atlas.add(np.concatenate([0.2 * rng.normal(size=6), rng.uniform(-8.0, 8.0, size=2), [0.06]]), basis)
    charts = atlas.charts()
    assert any(c.neighbour_ids for c in charts)
    seen_inside = seen_violated = 0
    for _ in range(200):
        x = np.concatenate([0.2 * rng.normal(size=6), rng.uniform(-10.0, 10.0, size=2), [0.06]])
        for cid, chart in enumerate(charts):
            live, frozen = atlas.membership(cid, x), at.membership(chart, x, METRIC)
            np.testing.assert_allclose(live.y, frozen.y, rtol=1e-12, atol=1e-12)
            assert (live.within_radius, live.within_epsilon) == (frozen.within_radius, frozen.within_epsilon)
            assert set(live.violated) == set(frozen.violated) <= set(chart.neighbour_ids)
            assert atlas.contains(cid, x) == at.contains(chart, x, METRIC) == frozen.inside
            seen_inside += frozen.inside
            seen_violated += bool(frozen.violated)
    assert seen_inside and seen_violated  # both outcomes were exercised


def test_membership_stays_one_answer_while_the_atlas_grows():
    """Charts added between queries (each one a new neighbour, past the rows first kept) change no answer.

    The atlas keeps each chart's neighbour rows and half-spaces between
    queries; a frozen chart built afresh after each addition is the reference.
    """
    rng = np.random.default_rng(8)
    atlas = Atlas(METRIC, radius=9.0, epsilon=5.0)
    points = [np.concatenate([0.2 * rng.normal(size=6), rng.uniform(-10.0, 10.0, size=2), [0.06]])
              for _ in range(60)]
    answers = {True: 0, False: 0}
    for k in range(24):
        atlas.add(np.concatenate([0.2 * rng.normal(size=6), rng.uniform(-6.0, 6.0, size=2), [0.06]]),
                  np.vstack([0.3 * rng.normal(size=(6, 3)), np.eye(3)]))
        np.testing.assert_array_equal(atlas.origins(), [atlas.origin(i) for i in range(len(atlas))])
        for x in points[k::6]:
            for cid in range(len(atlas)):
                chart = atlas.chart(cid)
                live, frozen = atlas.membership(cid, x), at.membership(chart, x, METRIC)
                np.testing.assert_array_equal(live.y, frozen.y)
                assert (live.reach, live.within_radius, live.within_epsilon) == \
                    (frozen.reach, frozen.within_radius, frozen.within_epsilon)
                assert set(live.violated) == set(frozen.violated)
                assert atlas.contains(cid, x) == frozen.inside
                answers[frozen.inside] += 1
                # assign: the chart itself when no half-space excludes x, else the first violated one that holds it
                held = [j for j in live.violated if at.membership(atlas.chart(j), x, METRIC).inside]
                expected = (cid if live.valid else None) if not live.violated else (held[0] if held else None)
                assert atlas.assign(cid, x) == expected
    assert max(len(c.neighbour_ids) for c in atlas.charts()) > 8  # rows grew past their first room
    assert answers[True] and answers[False]
    with pytest.raises(ValueError):
        atlas.origins()[0, 0] = 1.0  # a view of the atlas's own array, not to be written


def test_locating_on_a_path_keys_charts_by_generation_and_falls_back_to_a_valid_chart():
    from dataclasses import replace

    from crhil.planning import path_charts

    basis = np.vstack([np.zeros((6, 3)), np.eye(3)])
    # Two charts 4 N apart in tau1, each with the other as neighbour.
    a = _chart(np.zeros(9), basis, neighbours=[(1, np.array([4.0, 0.0, 0.0]))])
    b = replace(_chart(np.r_[np.zeros(6), 4.0, 0.0, 0.0], basis, neighbours=[(0, np.array([-4.0, 0.0, 0.0]))]),
                chart_id=1)
    plan = {a.key: a, b.key: b}
    x = np.r_[np.zeros(6), 3.0, 0.0, 0.0]  # past a's bisector with b: b's
    assert path_charts.locate(plan, [(0, 0), (0, 1)], x, METRIC) == (0, 1)
    # b not on the path ahead: a is still valid there and keeps it (b's half-space counts only if b is held).
    assert path_charts.locate({a.key: a}, [(0, 0)], x, METRIC) == (0, 0)
    # a replan's chart 0 is another chart than the plan's chart 0.
    moved = replace(_chart(np.r_[np.zeros(6), 20.0, 0.0, 0.0], basis), generation=1)
    both = {**plan, moved.key: moved}
    assert moved.key == (1, 0) and len(both) == 3
    far = np.r_[np.zeros(6), 21.0, 0.0, 0.0]
    assert path_charts.locate(both, [(0, 0), (0, 1), (1, 0)], far, METRIC) == (1, 0)
    assert path_charts.locate(both, [(0, 0), (0, 1)], far, METRIC) is None
    # A key the mapping does not hold is skipped, not an error.
    assert path_charts.locate(both, [(7, 7), (1, 0)], far, METRIC) == (1, 0)


def test_chart_choice_is_the_papers_rule_drawn_as_rng_choice_draws_it():
    """``Atlas.choose``: p_i proportional to (max N - N_i)^2, the same draws (and stream) as ``rng.choice``."""
    rng = np.random.default_rng(3)
    atlas = Atlas(METRIC, radius=6.0, epsilon=5.0)
    for _ in range(30):
        atlas.add(np.concatenate([0.2 * rng.normal(size=6), rng.uniform(-8.0, 8.0, size=2), [0.06]]),
                  np.vstack([0.3 * rng.normal(size=(6, 3)), np.eye(3)]))
    atlas.samples = rng.integers(0, 6, size=30).tolist()
    among = list(range(0, 30, 2))
    mine, reference = np.random.default_rng(11), np.random.default_rng(11)
    for _ in range(200):
        ids = np.asarray(among)
        counts = np.asarray(atlas.samples, dtype=float)[ids]
        weights = (counts.max() - counts) ** 2
        expected = int(ids[reference.choice(len(ids), p=weights / weights.sum())]) if weights.sum() > 0 else None
        got = atlas.choose(mine, among)
        if expected is None:
            reference.integers(len(ids))
        else:
            assert got == expected
    assert mine.random() == reference.random()


def test_a_sample_is_its_direction_then_its_point_on_one_stream(model1, scenario1, start1):
    """``sample`` = ``sample_direction`` + ``sample_point``: the same charts, points and random stream."""
    from crhil.planning import config_from_mapping
    from crhil.planning.atlas_rrt_star import AtlasExtender
    from crhil.planning.continuation import State
    from crhil.planning.rrt_star import Counters

    config = config_from_mapping(scenario1.planner, "scenario1")
    root = State.of(start1, model1)
    mine, theirs = AtlasExtender(model1, root, config, Counters()), AtlasExtender(model1, root, config, Counters())
    rng = np.random.default_rng(4)
    for _ in range(6):
        origin = np.concatenate([root.x[:6] + 0.01 * rng.normal(size=6), root.x[6:8] + rng.normal(size=2),
                                 root.x[8:]])
        basis = np.vstack([0.3 * rng.normal(size=(6, 3)), np.eye(3)])
        mine.atlas.add(origin, basis)
        theirs.atlas.add(origin, basis)
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    among = np.array([0, 2, 3, 5])
    for _ in range(40):
        c, x = mine.sample(a, 0.75, among)
        d, z = theirs.sample_direction(b, 0.75, among)
        assert c == d and c in among
        np.testing.assert_array_equal(x, theirs.sample_point(d, z))
        y = theirs.atlas.coordinates(c, x)
        reach = theirs.metric.norm(theirs.atlas.basis(c) @ y)
        assert reach == pytest.approx(0.75 * config.exploration * config.chart_radius, rel=1e-9)
    assert mine.atlas.samples == theirs.atlas.samples
    assert a.random() == b.random()


def test_chart_choice_in_c_is_its_numpy_twin():
    """The compiled weights and draw (``_CHOOSE_SOURCE``) pick the numpy twin's charts, stream and counts."""
    rng = np.random.default_rng(5)
    atlases = [Atlas(METRIC, radius=6.0, epsilon=5.0) for _ in range(2)]
    for _ in range(70):  # past the buffers' first size
        origin = np.concatenate([0.2 * rng.normal(size=6), rng.uniform(-8.0, 8.0, size=2), [0.06]])
        basis = np.vstack([0.3 * rng.normal(size=(6, 3)), np.eye(3)])
        for atlas in atlases:
            atlas.add(origin, basis)
    atlases[1]._choice = None  # the numpy twin
    streams = [np.random.default_rng(2), np.random.default_rng(2)]
    among = np.arange(0, 70, 3, dtype=np.intp)
    for k in range(300):
        ids = None if k % 3 == 0 else among[: 1 + k % len(among)]
        assert atlases[0].choose(streams[0], ids) == atlases[1].choose(streams[1], ids)
    assert atlases[0].samples == atlases[1].samples
    assert streams[0].random() == streams[1].random()
