"""AtlasRRT* (the paper's section IV): sample the charts, steer in the nearest node's chart.

SAMPLE picks chart c with p_c proportional to (max N - N_c)^2 and draws a
random direction y with ||Phi_c y||_M = delta beta R, delta in [0.5, 1],
uniformly distributed in the metric M.
STEER (Algorithm 1) moves to the chart c' of the nearest node: the sample
is projected onto c' (M-orthogonally, see ``crhil.planning.atlas``) and the
step from the nearest node is cut to ``extension`` (the paper: delta beta R
when c' differs from c, the sample itself otherwise -- ``extension = 0``).
Because Phi's bottom block is the identity, a chart step dy is a tau step
dy with the lambda prediction A dy (A the top block): psi fixes tau and
Newton solves lambda from that prediction, the paper's parameterization.
The new node is then filed into an existing chart or opens a new one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from crhil.model import StaticsModel
from crhil.planning.atlas import Atlas, Metric
from crhil.planning.continuation import State
from crhil.planning.rrt_star import Counters, Proposal, Tree
from crhil.planning.settings import PlannerConfig
from crhil.planning.tension_box import TensionBox


class AtlasExtender:
    """AtlasRRT*'s SAMPLE and STEER over a growing atlas."""

    def __init__(self, model: StaticsModel, root: State, config: PlannerConfig, counters: Counters) -> None:
        self.model = model
        self.config = config
        self.counters = counters
        self.metric = Metric.of(config.metric)
        self.atlas = Atlas(self.metric, radius=config.chart_radius, epsilon=config.chart_epsilon)
        self._last_delta = 1.0
        self.bound([root])

    def bound(self, ends: list[State]) -> None:
        """The tension box of ``config.tension_box`` for these ends (``crhil.planning.tension_box``)."""
        self.box = TensionBox(self.model.robot, self.config.tension_box, [e.tau for e in ends],
                              self.config.tension_margin_n)

    @property
    def lo(self) -> np.ndarray:
        return self.box.lo

    @property
    def hi(self) -> np.ndarray:
        return self.box.hi

    def added(self, tree: Tree, node: int, proposal_chart: int) -> int:
        x = tree.states[node].x
        cid = self.atlas.assign(proposal_chart, x) if proposal_chart >= 0 else None
        return self.atlas.add(x, tree.basis(node)) if cid is None else cid

    def node_coordinates(self, tree: Tree, node: int) -> np.ndarray:
        """y (3,) of ``tree``'s node in the chart it is filed in (computed once: neither ever changes)."""
        y = tree.chart_y.get(node)
        if y is None:
            y = tree.chart_y[node] = self.atlas.coordinates(tree.charts[node], tree.states[node].x)
        return y

    def propose(self, tree: Tree, rng: np.random.Generator, goal: State | None,
                among: Sequence[int] | np.ndarray | None = None) -> Proposal | None:
        """SAMPLE (a chart, ``among`` these ids when given; or ``goal``) and STEER from the nearest node."""
        delta = rng.uniform(0.5, 1.0)
        if goal is None:
            c, x_rand = self.sample(rng, delta, among)
        else:
            c, x_rand = -1, goal.x
        return self.steer(tree, x_rand, c, delta)

    def sample(self, rng: np.random.Generator, delta: float,
               among: Sequence[int] | np.ndarray | None = None) -> tuple[int, np.ndarray]:
        """A chart by the paper's rule and a point at delta beta R from its origin: (chart id, x (9,))."""
        c, z = self.sample_direction(rng, delta, among)
        return c, self.sample_point(c, z)

    def sample_direction(self, rng: np.random.Generator, delta: float,
                         among: Sequence[int] | np.ndarray | None = None) -> tuple[int, np.ndarray]:
        """``sample``'s draws: (chart id, z (3,) with |z| = delta beta R); ``sample_point`` makes the point.

        A caller that may refuse the chart draws the same stream without the point.
        """
        c, z = self.draw_direction(rng, among)
        return c, self.scale_direction(z, delta)

    def draw_direction(self, rng: np.random.Generator,
                       among: Sequence[int] | np.ndarray | None = None) -> tuple[int, np.ndarray]:
        """``sample_direction``'s draws without its scaling: (chart id, z (3,) standard normal).

        A caller that may refuse the chart scales only the one it keeps
        (``scale_direction``): the same stream, the same z.
        """
        # Uniform direction in the metric: y = L^-T z with G = L L^T, so
        # ||Phi y||_M = |z|. A plain normal y would point almost only
        # along the length, which M weighs 100 per metre-unit.
        return self.atlas.choose(rng, among), rng.normal(size=3)

    def scale_direction(self, z: np.ndarray, delta: float) -> np.ndarray:
        """``z`` (3,) of ``draw_direction`` scaled in place to |z| = delta beta R."""
        z *= delta * self.config.exploration * self.config.chart_radius / math.sqrt(z.dot(z))  # np.linalg.norm(z)
        return z

    def sample_point(self, c: int, z: np.ndarray) -> np.ndarray:
        """x (9,): the point of chart ``c`` in direction ``z`` (``sample_direction``'s), y = L^-T z."""
        atlas = self.atlas
        return atlas.origin(c) + atlas.basis(c) @ atlas.whiten(c, z)

    def steer(self, tree: Tree, x_rand: np.ndarray, c: int, delta: float) -> Proposal | None:
        """Algorithm 1's step from ``x_rand``'s nearest node, in that node's chart (``c``: the sample's chart)."""
        atlas, metric = self.atlas, self.metric
        near = tree.nearest(x_rand)
        near_state = tree.states[near]
        c_near = tree.charts[near]
        dy = atlas.coordinates(c_near, x_rand) - self.node_coordinates(tree, near)
        basis = atlas.basis(c_near)
        span = metric.norm(basis @ dy)
        if span < 1e-9:
            return None
        if self.config.extension > 0.0:
            reach = min(self.config.extension, span)
        else:
            # The paper: solve at the sample when it came from the nearest
            # node's chart, else step delta beta R towards its projection.
            reach = span if c == c_near else min(span, delta * self.config.exploration * self.config.chart_radius)
        tau = self.box.clip(near_state.tau + dy * (reach / span))
        dtau = tau - near_state.tau
        if metric.tau_norm(dtau) < 1e-9:
            return None
        return Proposal(near, tau, None, c_near)

