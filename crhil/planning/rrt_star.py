"""RRT* (Karaman & Frazzoli) on the equilibrium manifold, with pluggable sampling.

The three planners share this loop and differ only in how a sample becomes
an extension target (``Extender``): AtlasRRT* samples its charts, RRT*-tau
samples tau, RRT*-(lambda,tau) samples the ambient box. Every edge is a
continuation (``crhil.planning.continuation``), so every configuration a
path passes is a checked equilibrium.

Edges cost solves, so RRT*'s extra edges are checked lazily: choose-parent
tries candidates in order of a lower bound on their cost (straight-line tip
distance) and stops at the first valid one; rewiring tries only neighbours
whose bound promises a gain, cheapest bound first, at most
``max_rewire_checks`` per node.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from crhil.model import StaticsModel
from crhil.planning import path_charts
from crhil.planning.atlas import Atlas, Metric, einsum
from crhil.planning.continuation import Edge, State
from crhil.planning.result import PlanResult, PlanStats, PlanStatus, TreeNode, Waypoint
from crhil.planning.run_context import Clock, Counters, open_run
from crhil.planning.settings import PlannerConfig


@dataclass(frozen=True, slots=True)
class Proposal:
    """Where to extend the tree.

    Attributes
    ----------
    near
        Node to extend from.
    tau
        (3,) [N, N, m] target actuation.
    lam_target
        (6,) when the target equilibrium is already solved (baselines), else None.
    chart
        Chart the extension was planned in (AtlasRRT*), else -1.
    """

    near: int
    tau: np.ndarray
    lam_target: np.ndarray | None = None
    chart: int = -1


class Extender(Protocol):
    """A planner's sampling and steering."""

    def propose(self, tree: Tree, rng: np.random.Generator, goal: State | None) -> Proposal | None: ...

    def added(self, tree: Tree, node: int, proposal_chart: int) -> int:
        """Chart bookkeeping for a new node; returns its chart id (-1 without an atlas)."""
        ...


_EYE3 = np.eye(3)


class Tree:
    """Nodes, parents, costs, lazily computed tangents and metric-scaled coordinates.

    ``tangent(i)`` is d lambda / d tau (6, 3) at node i, the top block of
    Phi = [-F_lambda^-1 F_tau; I]: every edge leaving a node predicts from
    it, and a chart opened at the node takes it as its basis.
    """

    def __init__(self, metric: Metric, capacity: int, tangent_at: Callable[[State], np.ndarray]) -> None:
        self.metric = metric
        self._tangent_at = tangent_at
        self._tangents: dict[int, np.ndarray] = {}
        self._bases: dict[int, np.ndarray] = {}
        self._scale = metric.sqrt
        self._tau_scale = self._scale[6:]
        self.scaled = np.empty((capacity, 9))
        self.tau_scaled = self.scaled[:, 6:]
        self.tips = np.empty((capacity, 3))
        self._costs = np.empty(capacity)  # ``costs`` as an array, for the batch bounds
        self.states: list[State] = []
        self.parents: list[int] = []
        self.costs: list[float] = []
        self.edges: list[tuple[State, ...]] = []  # continuation points from the parent, end excluded
        self.children: list[set[int]] = []
        self.charts: list[int] = []
        # node -> y (3,): its coordinates in chart ``charts[node]``, kept by the extender that steers there
        self.chart_y: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.states)

    def add(self, state: State, parent: int, cost_mm: float, edge: tuple[State, ...]) -> int:
        i = len(self.states)
        if i == self.scaled.shape[0]:
            grow = self.scaled.shape[0]
            self.scaled = np.vstack([self.scaled, np.empty((grow, 9))])
            self.tau_scaled = self.scaled[:, 6:]
            self.tips = np.vstack([self.tips, np.empty((grow, 3))])
            self._costs = np.concatenate([self._costs, np.empty(grow)])
        self.scaled[i] = state.x * self._scale
        self.tips[i] = state.tip_position_m
        self._costs[i] = cost_mm
        self.states.append(state)
        self.parents.append(parent)
        self.costs.append(cost_mm)
        self.edges.append(edge)
        self.children.append(set())
        self.charts.append(-1)
        if parent >= 0:
            self.children[parent].add(i)
        return i

    def tangent(self, i: int) -> np.ndarray:
        top = self._tangents.get(i)
        if top is None:
            top = self._tangents[i] = self._tangent_at(self.states[i])
        return top

    def basis(self, i: int) -> np.ndarray:
        """Phi (9, 3) at node i, read-only (one array for every chart opened at the node)."""
        phi = self._bases.get(i)
        if phi is None:
            phi = np.empty((9, 3))
            phi[:6] = self.tangent(i)
            phi[6:] = _EYE3
            phi.setflags(write=False)
            self._bases[i] = phi
        return phi

    def nearest(self, x: np.ndarray) -> int:
        d = self.scaled[: len(self)] - x * self._scale
        return int(einsum("ij,ij->i", d, d).argmin())

    def nearest_tau(self, tau: np.ndarray) -> int:
        d = self.tau_scaled[: len(self)] - tau * self._tau_scale
        return int(einsum("ij,ij->i", d, d).argmin())

    def within(self, x: np.ndarray, radius: float) -> np.ndarray:
        """Indices of nodes within ``radius`` (M) of ``x``, nearest first."""
        d = self.scaled[: len(self)] - x * self._scale
        return _within(einsum("ij,ij->i", d, d), radius)

    def nearest_within(self, x: np.ndarray, radius: float) -> tuple[int, np.ndarray]:
        """``nearest(x)`` and ``within(x, radius)`` from one pass over the nodes."""
        d = self.scaled[: len(self)] - x * self._scale
        d2 = einsum("ij,ij->i", d, d)
        return int(d2.argmin()), _within(d2, radius)

    def tip_distance_mm(self, i: int, tip: np.ndarray) -> float:
        """Straight distance [mm] from node ``i``'s tip to ``tip`` (3,) [m]: a lower bound of the tip path."""
        d = self.tips[i] - tip
        return math.sqrt(d.dot(d)) * 1e3  # np.linalg.norm(d)'s sum

    def tip_distances_mm(self, nodes: np.ndarray, tip: np.ndarray) -> np.ndarray:
        """``tip_distance_mm`` of each of ``nodes`` (k,), (k,) [mm]."""
        d = self.tips[nodes] - tip
        return np.sqrt(einsum("ij,ij->i", d, d)) * 1e3  # type: ignore[no-any-return]

    def costs_of(self, nodes: np.ndarray) -> np.ndarray:
        """Costs [mm] of ``nodes`` (k,)."""
        return self._costs[nodes]

    def reparent(self, node: int, parent: int, cost_mm: float, edge: tuple[State, ...]) -> None:
        old = self.parents[node]
        self.children[old].discard(node)
        self.children[parent].add(node)
        self.parents[node] = parent
        self.edges[node] = edge
        delta = cost_mm - self.costs[node]
        stack = [node]
        while stack:
            k = stack.pop()
            self.costs[k] += delta
            self._costs[k] = self.costs[k]
            stack.extend(self.children[k])

    def path_to(self, node: int) -> list[int]:
        out = [node]
        while self.parents[out[-1]] >= 0:
            out.append(self.parents[out[-1]])
        return out[::-1]


PROGRESS_PERIOD_S = 0.2  # at most this often, by the injected clock


@dataclass(frozen=True, slots=True)
class PlanProgress:
    """A running planner's state, for a progress line (``plan(progress=...)``).

    ``best_cost_mm`` is NaN until a path is found; ``elapsed_s`` is by the
    injected clock.
    """

    nodes: int
    charts: int
    best_cost_mm: float
    elapsed_s: float


def run_rrt_star(
    model: StaticsModel,
    start: object,
    goals: Sequence[object],
    config: PlannerConfig,
    make_extender: Callable[[StaticsModel, State, PlannerConfig, Counters], Extender],
    *,
    rng: np.random.Generator,
    seed: int | None = None,
    clock: Clock | None = None,
    progress: Callable[[PlanProgress], None] | None = None,
) -> PlanResult:
    """Plan from ``start`` to any of ``goals`` (each with ``tau`` and ``lambda_guess`` or ``lam``).

    Never raises for an expected outcome: invalid endpoints, no path and
    timeouts are statuses of the returned ``PlanResult``. ``progress`` (with
    a ``clock``) is called every ``PROGRESS_PERIOD_S`` while sampling; it
    observes and decides nothing.
    """
    run = open_run(model, start, goals, config, clock, seed)
    if isinstance(run, PlanResult):
        return run
    budget, metric, counters = run.budget, run.metric, run.counters
    goal_states, goal_ids, root = run.goal_states, run.goal_ids, run.root

    tree = Tree(metric, config.max_nodes + len(goal_states) + 1, run.tangent_at)
    tree.add(root, -1, 0.0, ())
    extender = make_extender(model, root, config, counters)
    if hasattr(extender, "bound"):
        extender.bound([root, *goal_states])
    tree.charts[0] = extender.added(tree, 0, -1)
    goal_nodes: dict[int, int] = {}  # goal index -> node
    first_path_nodes: int | None = None
    first_path_time: float | None = None
    edge = run.edge

    # Optional edges (a better parent, a rewire) get ``connect_halvings``;
    # goal links are not optional: they get the extension's step budget.
    def connect(a: int, b_state: State, optional: bool = True) -> Edge | None:
        return run.connect(tree.states[a], tree.tangent(a), b_state, optional)

    # A goal may be reachable from the start directly (a replan's short hop).
    def try_goals(node: int) -> None:
        nonlocal first_path_nodes, first_path_time
        x = tree.states[node].x
        for k, g in enumerate(goal_states):
            if k in goal_nodes or metric.norm(x - g.x) > config.goal_radius:
                continue
            e = connect(node, g, optional=False)
            if e is None or not e.valid:
                continue
            gid = tree.add(e.end, node, tree.costs[node] + e.cost_mm, e.states[:-1])
            tree.charts[gid] = extender.added(tree, gid, tree.charts[node])
            goal_nodes[k] = gid
            if first_path_nodes is None:
                first_path_nodes = len(tree)
                first_path_time = budget.elapsed()

    try_goals(0)
    status = PlanStatus.NO_PATH
    deadline_hit = False
    next_report_s = 0.0
    while len(tree) < config.max_nodes:
        if goal_nodes and config.stop_at_first_path:
            break
        if budget.expired():
            status = PlanStatus.TIMEOUT
            deadline_hit = True
            break
        if counters.samples >= config.sample_budget:
            break
        counters.samples += 1
        goal = None
        if config.goal_bias > 0.0 and rng.random() < config.goal_bias:
            goal = goal_states[int(rng.integers(len(goal_states)))]
        proposal = extender.propose(tree, rng, goal)
        if proposal is None:
            counters.failed += 1
            continue
        near = proposal.near
        near_state = tree.states[near]
        ext = edge(near_state, proposal.tau, tree.tangent(near) @ (proposal.tau - near_state.tau),
                   proposal.lam_target)
        if not ext.valid:
            counters.failed += 1
            continue
        new_state = ext.end
        # A goal-biased sample steers the same nearest node the same way
        # every time; without this the tree fills with copies of one node.
        closest, neighbours = tree.nearest_within(new_state.x, config.neighbour_radius)
        if metric.norm(tree.states[closest].x - new_state.x) < config.min_node_distance:
            counters.failed += 1
            continue
        best_parent, best_cost, best_edge = near, tree.costs[near] + ext.cost_mm, ext.states[:-1]
        tip = new_state.tip_position_m
        # Choose parent: cheapest lower bound first, stop at the first valid edge.
        others = neighbours[neighbours != near]
        costs, tips_mm = tree.costs_of(others), tree.tip_distances_mm(others, tip)
        bounds = sorted(zip((costs + tips_mm).tolist(), others.tolist(), strict=True))
        for bound, j in bounds[: config.max_rewire_checks]:
            if bound >= best_cost:
                break
            e = connect(j, new_state)
            if e is not None and e.valid and tree.costs[j] + e.cost_mm < best_cost:
                best_parent, best_cost, best_edge = j, tree.costs[j] + e.cost_mm, e.states[:-1]
                break
        new = tree.add(new_state, best_parent, best_cost, best_edge)
        tree.charts[new] = extender.added(tree, new, proposal.chart)
        # Rewire: neighbours the new node might shorten, most promising first.
        if best_parent != near:  # else the same nodes, whose costs and tips have not changed
            others = neighbours[neighbours != best_parent]
            costs, tips_mm = tree.costs_of(others), tree.tip_distances_mm(others, tip)
        gain = best_cost + tips_mm - costs
        gains = sorted((g, j) for g, j in zip(gain.tolist(), others.tolist(), strict=True) if g < 0.0)
        for _, j in gains[: config.max_rewire_checks]:
            e = connect(new, tree.states[j])
            if e is not None and e.valid and best_cost + e.cost_mm < tree.costs[j] and not _is_ancestor(tree, j, new):
                tree.reparent(j, new, best_cost + e.cost_mm, e.states[:-1])
                counters.rewires += 1
        try_goals(new)
        if progress is not None and clock is not None and budget.elapsed() >= next_report_s:
            next_report_s = budget.elapsed() + PROGRESS_PERIOD_S
            best = min((tree.costs[g] for g in goal_nodes.values()), default=math.nan)
            progress(PlanProgress(len(tree), len(extender_charts(extender)), float(best), budget.elapsed()))

    if goal_nodes:
        status = PlanStatus.EXACT
    best_goal = min(goal_nodes, key=lambda k: tree.costs[goal_nodes[k]]) if goal_nodes else -1
    charts = extender_charts(extender)
    path: tuple[Waypoint, ...] = ()
    cost = math.nan
    if best_goal >= 0:
        node = goal_nodes[best_goal]
        cost = tree.costs[node]
        path, charts = _waypoints(tree, tree.path_to(node), extender, config)
    nodes = tuple(
        TreeNode(i, tree.parents[i], s.lam, s.tau, s.tip_position_m, tree.costs[i], tree.charts[i])
        for i, s in enumerate(tree.states)
    )
    stats = PlanStats(
        samples=counters.samples,
        nodes=len(tree),
        charts=len(charts),
        projections=counters.projections,
        tangent_evaluations=counters.tangents,
        samples_to_first_path=first_path_nodes,
        time_s=budget.elapsed(),
        time_to_first_path_s=first_path_time,
        edge_checks=counters.edge_checks,
        rewires=counters.rewires,
        failed_extensions=counters.failed,
        deadline_hit=deadline_hit,
    )
    return PlanResult(status, config.planner, seed, path, cost, charts, nodes, stats,
                      goal_index=goal_ids[best_goal] if best_goal >= 0 else -1, config=config.as_dict())


def _within(d2: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the squared distances ``d2`` (n,) within ``radius``, nearest first."""
    idx = (d2 <= radius * radius).nonzero()[0]
    return idx[d2[idx].argsort()]


def _is_ancestor(tree: Tree, a: int, b: int) -> bool:
    """True when ``a`` is ``b`` or on ``b``'s path to the root."""
    k = b
    while k >= 0:
        if k == a:
            return True
        k = tree.parents[k]
    return False


def extender_charts(extender: Extender) -> tuple:  # type: ignore[type-arg]
    atlas: Atlas | None = getattr(extender, "atlas", None)
    return atlas.charts() if atlas is not None else ()


def _waypoints(tree: Tree, nodes: list[int], extender: Extender,
               config: PlannerConfig) -> tuple[tuple[Waypoint, ...], tuple]:  # type: ignore[type-arg]
    """The path's configurations with the chart covering each (``crhil.planning.path_charts``).

    Planners without an atlas get one built along the path, so the executor
    can monitor chart membership whatever planned the path.
    """
    atlas: Atlas | None = getattr(extender, "atlas", None)
    if atlas is None:
        atlas = Atlas(Metric.of(config.metric), radius=config.chart_radius, epsilon=config.chart_epsilon)
    return path_charts.assign(atlas, path_points(tree, nodes)), atlas.charts()


def path_points(tree: Tree, nodes: list[int], *, offset: int = 0,
                reverse: bool = False) -> list[path_charts.PathPoint]:
    """The configurations of ``tree``'s path through ``nodes`` (root first) as path points.

    ``reverse`` walks it the other way (a goal tree's path, goal root last):
    each edge's continuation points in reverse order. A continuation point
    is owned by the node whose incoming edge holds it. ``offset`` is added
    to node ids (the second tree's nodes follow the first's in the file).
    """
    def owner(k: int) -> tuple:  # type: ignore[type-arg]
        return (lambda: tree.basis(k)), tree.states[k].x

    points: list[path_charts.PathPoint] = []
    if not reverse:
        for n in nodes:
            basis, x = owner(n)
            points.extend(path_charts.PathPoint(s, -1, -1, basis, x) for s in tree.edges[n])
            points.append(path_charts.PathPoint(tree.states[n], n + offset, tree.charts[n], basis, x))
        return points
    for n in reversed(nodes):
        basis, x = owner(n)
        points.append(path_charts.PathPoint(tree.states[n], n + offset, tree.charts[n], basis, x))
        points.extend(path_charts.PathPoint(s, -1, -1, basis, x) for s in reversed(tree.edges[n]))
    return points
