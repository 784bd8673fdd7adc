"""What both RRT* loops set up before sampling: the ends, the tangent, the trees' edges.

``open_run`` resolves and checks the start and goals (a ``PlanResult``
with the refusal when one is unusable) and returns a ``RunContext``: the
metric, the continuation settings, the counters and the work budget, the
tangent predictor every edge leaving a node uses, and the three kinds of
edge the loops check (an extension, an optional edge, a join onto a known
node). The one-tree loop (``crhil.planning.rrt_star``) and the two-tree
loop (``crhil.planning.bidirectional``) differ only in what they do with
them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from crhil.model import Check, StabilityMode, StaticsModel, branches
from crhil.planning.atlas import Metric
from crhil.planning.continuation import ContinuationSettings, Edge, State, continue_edge
from crhil.planning.endpoints import resolve_ends
from crhil.planning.result import PlanResult, PlanStats, PlanStatus
from crhil.planning.settings import PlannerConfig

Clock = Callable[[], float]


class Budget:
    """The wall-time cap: only a safety cap, off unless ``time_limit_s`` is set.

    Work (``max_nodes``, ``sample_budget``) is the budget that decides; a
    clock without a limit only measures.
    """

    def __init__(self, clock: Clock | None, time_limit_s: float | None) -> None:
        self.clock = clock
        self.t0 = clock() if clock is not None else 0.0
        self.limit = time_limit_s

    def elapsed(self) -> float:
        return self.clock() - self.t0 if self.clock is not None else 0.0

    def expired(self) -> bool:
        return self.limit is not None and self.clock is not None and self.elapsed() >= self.limit


@dataclass
class Counters:
    samples: int = 0
    projections: int = 0
    tangents: int = 0
    edge_checks: int = 0
    rewires: int = 0
    failed: int = 0


@dataclass
class RunContext:
    """One planner run's resolved ends and edge checks.

    Attributes
    ----------
    root
        The start equilibrium.
    goal_states
        The goal equilibria that passed the checks, in the order given.
    goal_ids
        Each one's index among the goals the caller passed.
    """

    model: StaticsModel
    config: PlannerConfig
    budget: Budget
    root: State
    goal_states: list[State]
    goal_ids: list[int]
    metric: Metric = field(init=False)
    settings: ContinuationSettings = field(init=False)
    counters: Counters = field(default_factory=Counters)

    def __post_init__(self) -> None:
        c = self.config
        self.metric = Metric.of(c.metric)
        self.settings = ContinuationSettings(
            step=c.continuation_step, max_halvings=c.max_halvings, sweep_halvings=c.sweep_halvings,
            max_iterations=c.max_iterations,
            keep_det_sign=c.keep_det_sign, check=c.check,
        )
        # Optional edges only shorten the tree: they take no sweep halvings.
        self.optional_settings = replace(self.settings, sweep_halvings=0)
        self._mismatch = np.zeros(9)

    def tangent_at(self, state: State) -> np.ndarray:
        """d lambda / d tau (6, 3) at ``state``: the top block of Phi = [-F_lambda^-1 F_tau; I]."""
        self.counters.tangents += 1
        return branches.tangent_at(self.model, state.lam, state.tau)

    def edge(self, a: State, tau: np.ndarray, slope: np.ndarray, lam_target: np.ndarray | None,
             optional: bool = False) -> Edge:
        """A continuation from ``a`` to ``tau`` predicted by ``slope`` (6,).

        ``lam_target`` None: an extension, partial (it keeps the progress its
        solves paid for). Otherwise it must arrive at that known node:
        ``optional`` (a better parent, a rewire) with ``connect_halvings``
        and ``connect_iterations``, else (a join, a goal link) with the
        extension's step budget.
        """
        c = self.config
        self.counters.edge_checks += 1
        if optional:
            e = continue_edge(self.model, a, tau, slope, self.metric, self.optional_settings, lam_target=lam_target,
                              max_halvings=c.connect_halvings, max_iterations=c.connect_iterations)
        else:
            e = continue_edge(self.model, a, tau, slope, self.metric, self.settings, lam_target=lam_target,
                              partial=lam_target is None)
        self.counters.projections += e.solves
        return e

    # Every edge predicts from the tangent at its first node, never from
    # the far end's lambda: a chord predictor would make a one-step edge
    # between two known equilibria pass by construction, whatever branch
    # each end is on.
    #
    # Before any solve, the tangent at ``a`` must predict lambda at ``b``
    # to within ``connect_mismatch`` of their distance: on one branch the
    # prediction error is second order, across branches it is O(1). On
    # scenario 1 a ratio of 0.4 dropped 98% of the joins that continuation
    # would have rejected (at ~11 evaluations each) and kept 88% of the
    # ones it would have accepted. Where the edge must keep sign(det
    # F_lambda) (energy mode), ends of two signs are refused outright:
    # continuation would refuse the edge at its first step that lands.
    def connect(self, a: State, tangent: np.ndarray, b: State, optional: bool = True) -> Edge | None:
        """An edge from ``a`` (with its ``tangent`` (6, 3)) that must arrive at the known ``b``; None: not tried."""
        if self.settings.det_sign_fixed and a.det_sign != b.det_sign:
            return None
        slope = tangent @ (b.tau - a.tau)
        miss = self._mismatch  # (lambda error, 0): a buffer, its tau part stays zero
        np.subtract(b.lam - a.lam, slope, out=miss[:6])
        mismatch = self.metric.norm(miss)
        if mismatch > self.config.connect_mismatch * self.metric.norm(b.x - a.x):
            return None
        return self.edge(a, b.tau, slope, b.lam, optional)


def open_run(model: StaticsModel, start: object, goals: Sequence[object], config: PlannerConfig,
             clock: Clock | None, seed: int | None) -> RunContext | PlanResult:
    """The run's context, or the ``PlanResult`` refusing an unusable start or goal (no sampling done)."""
    budget = Budget(clock, config.time_limit_s)
    ends = resolve_ends(model, start, goals, Check(StabilityMode(config.stability)))
    if ends.failed or ends.start is None:
        status = PlanStatus.INVALID_START if ends.failed == "start" else PlanStatus.INVALID_GOAL
        stats = PlanStats(0, 0, 0, ends.solves, 0, None, budget.elapsed(), None, 0, 0, 0)
        return PlanResult(status, config.planner, seed, (), math.nan, (), (), stats, ends.why,
                          config=config.as_dict())
    run = RunContext(model, config, budget, State.of(ends.start, model),
                     [State.of(eq, model) for eq in ends.goals], list(ends.goal_ids))
    run.counters.projections += ends.solves
    return run


__all__ = ["Budget", "Counters", "RunContext", "open_run"]
