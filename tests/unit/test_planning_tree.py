"""The tree's batch bounds (choose-parent, rewiring, joins) equal the one-node ones they replace."""

from __future__ import annotations

import numpy as np

from crhil.planning import Metric
from crhil.planning.atlas import PAPER_METRIC_DIAGONAL
from crhil.planning.continuation import State
from crhil.planning.rrt_star import Tree


def _state(rng: np.random.Generator) -> State:
    return State(rng.normal(size=6), np.r_[rng.normal(size=2), 0.06], rng.normal(size=3) * 0.05, 0.01, 1.0,
                 np.zeros((3, 3)))


def test_batch_tip_distances_and_costs_match_each_node():
    rng = np.random.default_rng(0)
    tree = Tree(Metric.of(PAPER_METRIC_DIAGONAL), 4, lambda s: np.zeros((6, 3)))  # grows past its capacity
    for k in range(12):
        tree.add(_state(rng), k - 1, float(rng.uniform(0.0, 100.0)), ())
    tip = rng.normal(size=3) * 0.05
    nodes = np.array([11, 0, 5, 5, 3])
    np.testing.assert_allclose(tree.tip_distances_mm(nodes, tip),
                               [tree.tip_distance_mm(int(j), tip) for j in nodes], rtol=1e-14)
    np.testing.assert_array_equal(tree.costs_of(nodes), [tree.costs[int(j)] for j in nodes])
    assert tree.costs_of(np.array([], dtype=int)).shape == (0,)
    # within() is nearest first and matches a direct computation.
    x = tree.states[4].x
    got = tree.within(x, 3.0)
    d = Metric.of(PAPER_METRIC_DIAGONAL).norms(np.array([s.x for s in tree.states]) - x)
    assert set(got.tolist()) == set(np.flatnonzero(d <= 3.0).tolist()) and got[0] == 4
    assert np.all(np.diff(d[got]) >= 0.0)


def test_nearest_and_neighbours_in_one_pass_match_each_query():
    rng = np.random.default_rng(1)
    tree = Tree(Metric.of(PAPER_METRIC_DIAGONAL), 4, lambda s: np.zeros((6, 3)))
    for k in range(20):
        tree.add(_state(rng), k - 1, float(rng.uniform(0.0, 100.0)), ())
    for radius in (0.0, 2.0, 5.0, 50.0):
        for x in (tree.states[7].x, _state(rng).x):
            nearest, near = tree.nearest_within(x, radius)
            assert nearest == tree.nearest(x)
            np.testing.assert_array_equal(near, tree.within(x, radius))


def test_a_nodes_basis_is_its_tangent_over_the_identity_built_once():
    rng = np.random.default_rng(2)
    calls = []

    def tangent_at(s: State) -> np.ndarray:
        calls.append(s)
        return s.lam[:, None] * np.arange(1.0, 4.0)

    tree = Tree(Metric.of(PAPER_METRIC_DIAGONAL), 4, tangent_at)
    for k in range(3):
        tree.add(_state(rng), k - 1, 0.0, ())
    phi = tree.basis(1)
    np.testing.assert_array_equal(phi, np.vstack([tree.tangent(1), np.eye(3)]))
    assert tree.basis(1) is phi and len(calls) == 1
    assert not phi.flags.writeable  # shared by every chart opened at the node
