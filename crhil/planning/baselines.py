"""The paper's baselines: RRT*-tau and RRT*-(lambda, tau).

RRT*-tau samples tau in the actuation box, grows the tree in tau (nearest
node and extension measured on the tau block of M) and solves the BVP from
the start's lambda, as the paper does. RRT*-(lambda, tau) samples the
ambient box of R^9 and solves from the sample's own lambda. Both then
require the continuation edge from the nearest node to arrive at the
equilibrium the solve found -- the same edge rule as AtlasRRT*, so a node
that Newton reached by jumping branches is rejected, not joined.
"""

from __future__ import annotations

import itertools

import numpy as np

from crhil.model import StaticsModel
from crhil.planning.atlas import Metric
from crhil.planning.continuation import State
from crhil.planning.rrt_star import Counters, Proposal, Tree
from crhil.planning.settings import PlannerConfig


def lambda_box(model: StaticsModel, margin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The free-space lambda range over the actuation box, widened by ``margin`` (6,).

    In free space Lambda(0) = 0, so lambda = -Lambda_ad(tau); contact adds
    to it, which the margin covers.
    """
    lo, hi = model.robot.tau_lower, model.robot.tau_upper
    corners = [np.array(c) for c in itertools.product(*zip(lo, hi, strict=True))]
    corners += [np.array([t1, t2, lo[2]]) for t1 in (lo[0], 0.0, hi[0]) for t2 in (lo[1], 0.0, hi[1])]
    lams = np.array([-model.lambda_ad(t) for t in corners])
    return lams.min(axis=0) - margin, lams.max(axis=0) + margin


class _Solving:
    def __init__(self, model: StaticsModel, config: PlannerConfig, counters: Counters) -> None:
        self.model = model
        self.config = config
        self.counters = counters
        self.metric = Metric.of(config.metric)
        self.check = config.check
        self.lo = model.robot.tau_lower
        self.hi = model.robot.tau_upper

    def _solve(self, tau: np.ndarray, guess: np.ndarray) -> State | None:
        self.counters.projections += 1
        eq = self.model.solve(tau, guess, quasi_newton=False)
        return State.of(eq, self.model) if self.check(self.model, eq).ok else None

    def added(self, tree: Tree, node: int, proposal_chart: int) -> int:
        return -1


class TauExtender(_Solving):
    """RRT*-tau: sample tau, guess the start's lambda."""

    def __init__(self, model: StaticsModel, root: State, config: PlannerConfig, counters: Counters) -> None:
        super().__init__(model, config, counters)
        self.guess = root.lam

    def propose(self, tree: Tree, rng: np.random.Generator, goal: State | None) -> Proposal | None:
        tau_rand = goal.tau if goal is not None else rng.uniform(self.lo, self.hi)
        near = tree.nearest_tau(tau_rand)
        near_state = tree.states[near]
        d = tau_rand - near_state.tau
        span = self.metric.tau_norm(d)
        if span < 1e-9:
            return None
        tau = np.clip(near_state.tau + d * (min(self.config.extension, span) / span), self.lo, self.hi)
        new = self._solve(tau, self.guess)
        if new is None:
            return None
        return Proposal(near, new.tau, new.lam)


class LambdaTauExtender(_Solving):
    """RRT*-(lambda, tau): sample the ambient box, solve from the sample."""

    def __init__(self, model: StaticsModel, root: State, config: PlannerConfig, counters: Counters) -> None:
        super().__init__(model, config, counters)
        self.lam_lo, self.lam_hi = lambda_box(model, np.asarray(config.lambda_margin))
        self.box_lo = np.concatenate([self.lam_lo, self.lo])
        self.box_hi = np.concatenate([self.lam_hi, self.hi])

    def propose(self, tree: Tree, rng: np.random.Generator, goal: State | None) -> Proposal | None:
        x_rand = goal.x if goal is not None else rng.uniform(self.box_lo, self.box_hi)
        near = tree.nearest(x_rand)
        near_state = tree.states[near]
        d = x_rand - near_state.x
        span = self.metric.norm(d)
        if span < 1e-9:
            return None
        x = near_state.x + d * (min(self.config.extension, span) / span)
        tau = np.clip(x[6:], self.lo, self.hi)
        new = self._solve(tau, x[:6])
        if new is None:
            return None
        return Proposal(near, new.tau, new.lam)
