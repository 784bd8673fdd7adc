"""Bidirectional AtlasRRT*: a start tree and a goal tree on one atlas, joined by a continuation.

The paper's closing remark, and OMPL's RRTConnect/BiTRRT idea, on the
equilibrium manifold. Both ends are known equilibria, so both grow:

- the trees alternate; each grows as AtlasRRT* does (chart sampling,
  steering in the nearest node's chart, partial continuation edges that
  keep the progress their solves paid for, lazy choose-parent and rewiring
  as in ``crhil.planning.rrt_star``);
- goal-biased chart expansion: with probability ``goal_bias`` the sample is
  the other tree's newest node, so the trees steer at each other;
- after every new node the other tree tries to join it: the new node is
  continued onto each of the other tree's ``JOIN_CANDIDATES`` nearest nodes
  within ``goal_radius`` (an edge that must arrive at that very
  equilibrium) until one holds; with none that near, the other tree takes
  one greedy step towards it (RRTConnect's connect, one step per iteration);
- informed sampling once a path exists: a chart whose origin's tip cannot
  lie on a path shorter than the best (straight tip distance from the start
  plus to the goal, a lower bound of the tip path length) is not sampled.

Edges are reversible. A goal-tree edge runs parent -> child in the file,
and the path walks it child -> parent: the same configurations in the other
order. Continuation on F = 0 holds both ways: every point is the same
checked equilibrium, the swept-backbone test is symmetric in its two ends,
and the det F_lambda sign rule (energy mode: the sign never changes along
an edge, every point a minimum) asks only that all points share one sign,
which the goal root's sign fixes for the whole goal tree. In energy mode a
join therefore needs the two trees' signs equal and is refused otherwise,
before any solve; rank mode (the paper's) lets the sign change, both ways.

The written tree numbers the start tree's nodes first and the goal tree's
after them (``TreeNode.tree_id`` 1; a goal-tree node's cost is its cost to
the goal); the join is a ``PlanResult.links`` pair (start-tree node,
goal-tree node), checked by the plan file like a tree edge.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from crhil.model import StaticsModel
from crhil.planning import path_charts
from crhil.planning.atlas import Metric, einsum
from crhil.planning.atlas_rrt_star import AtlasExtender
from crhil.planning.continuation import Edge, State
from crhil.planning.result import PlanResult, PlanStats, PlanStatus, TreeNode
from crhil.planning.rrt_star import PROGRESS_PERIOD_S, PlanProgress, Proposal, Tree, _is_ancestor, path_points
from crhil.planning.run_context import Clock, open_run
from crhil.planning.settings import PlannerConfig

JOIN_CANDIDATES = 3  # the other tree's nearest nodes within goal_radius a new node tries to join
INFORMED_DRAWS = 8  # charts drawn per sample before an informed draw gives up and keeps the last
START, GOAL = 0, 1


@dataclass(frozen=True, slots=True)
class _Join:
    """A continuation from start-tree node ``a`` to goal-tree node ``b``: its inner points, a to b."""

    a: int
    b: int
    states: tuple[State, ...]
    cost_mm: float


def run_bidirectional(
    model: StaticsModel,
    start: object,
    goals: Sequence[object],
    config: PlannerConfig,
    *,
    rng: np.random.Generator,
    seed: int | None = None,
    clock: Clock | None = None,
    progress: Callable[[PlanProgress], None] | None = None,
) -> PlanResult:
    """Plan from ``start`` to any of ``goals`` with two trees; the same contract as ``run_rrt_star``.

    ``config.max_nodes`` counts the nodes of both trees. Each goal is a
    root of the goal tree.
    """
    run = open_run(model, start, goals, config, clock, seed)
    if isinstance(run, PlanResult):
        return run
    budget, metric, counters = run.budget, run.metric, run.counters
    goal_states, goal_ids, root = run.goal_states, run.goal_ids, run.root
    tangent_at = run.tangent_at

    trees = (Tree(metric, config.max_nodes + 1, tangent_at), Tree(metric, config.max_nodes + 1, tangent_at))
    extender = AtlasExtender(model, root, config, counters)
    extender.bound([root, *goal_states])
    trees[START].add(root, -1, 0.0, ())
    trees[START].charts[0] = extender.added(trees[START], 0, -1)
    goal_root_of: dict[int, int] = {}  # goal-tree root node -> goal index
    for k, g in enumerate(goal_states):
        n = trees[GOAL].add(g, -1, 0.0, ())
        trees[GOAL].charts[n] = extender.added(trees[GOAL], n, -1)
        goal_root_of[n] = k
    # chart -> lower bound [mm] of a path through the tip of the node that
    # opened it: straight from the start plus to the nearest goal (informed sampling)
    chart_bounds_mm: dict[int, float] = {}
    start_tip = root.tip_position_m
    goal_tips = np.array([g.tip_position_m for g in goal_states])
    # the charts each tree's nodes are filed in, in filing order: ids in an array each
    # (``Atlas.choose`` takes them as they are), its first side_count[side] entries
    side_charts = [np.empty(64, dtype=np.intp) for _ in (START, GOAL)]
    side_count = [0, 0]
    side_chart_set: tuple[set[int], set[int]] = (set(), set())

    def filed(side: int, node: int) -> None:
        cid = trees[side].charts[node]
        if cid not in chart_bounds_mm:
            tip = trees[side].states[node].tip_position_m
            d, g = tip - start_tip, goal_tips - tip
            # np.linalg.norm's own arithmetic (sqrt of the dot; of the row sums of squares) without its wrapper
            chart_bounds_mm[cid] = (math.sqrt(d.dot(d)) + float(np.sqrt(np.add.reduce(g * g, axis=1)).min())) * 1e3
        if cid not in side_chart_set[side]:
            side_chart_set[side].add(cid)
            if side_count[side] == len(side_charts[side]):
                side_charts[side] = np.concatenate([side_charts[side], np.empty_like(side_charts[side])])
            side_charts[side][side_count[side]] = cid
            side_count[side] += 1

    for side in (START, GOAL):
        for n in range(len(trees[side])):
            filed(side, n)
    joins: list[_Join] = []
    first_path_nodes: int | None = None
    first_path_time: float | None = None

    def total_nodes() -> int:
        return len(trees[START]) + len(trees[GOAL])

    edge = run.edge

    # Joins and better parents must arrive at a known node (``RunContext.connect``).
    def connect(tree: Tree, a: int, b_state: State, optional: bool = True) -> Edge | None:
        return run.connect(tree.states[a], tree.tangent(a), b_state, optional)

    # The best join changes only with a new join or a rewire (which moves
    # costs); the loop asks for it several times an iteration.
    best_known: list[tuple[float, _Join | None]] = []

    def best_join() -> tuple[float, _Join | None]:
        if best_known:
            return best_known[0]
        best, which = math.inf, None
        for j in joins:
            c = trees[START].costs[j.a] + j.cost_mm + trees[GOAL].costs[j.b]
            if c < best:
                best, which = c, j
        best_known.append((best, which))
        return best, which

    def record_join(side: int, n: int, m: int, e: Edge) -> None:
        """A valid edge from ``trees[side]`` node ``n`` onto the other tree's node ``m``."""
        nonlocal first_path_nodes, first_path_time
        inner = e.states[:-1]
        if side == START:
            joins.append(_Join(n, m, inner, e.cost_mm))
        else:
            joins.append(_Join(m, n, tuple(reversed(inner)), e.cost_mm))
        best_known.clear()
        if first_path_nodes is None:
            first_path_nodes = total_nodes()
            first_path_time = budget.elapsed()

    def try_join(side: int, n: int) -> None:
        """Join node ``n`` of ``trees[side]`` to the other tree, or step the other tree towards it."""
        other = trees[1 - side]
        s = trees[side].states[n]
        nearest, candidates = other.nearest_within(s.x, config.goal_radius)
        if len(candidates):
            # Once a path exists, only a join whose lower bound beats it (informed).
            best_mm = best_join()[0]
            if math.isfinite(best_mm):
                bound = (trees[side].costs[n] + other.tip_distances_mm(candidates, s.tip_position_m)
                         + other.costs_of(candidates))
                candidates = candidates[bound < best_mm]
            # Nearest first; the tangent test drops cross-branch pairs before any solve.
            for m in candidates[:JOIN_CANDIDATES].tolist():
                e = connect(trees[side], n, other.states[m], optional=False)
                if e is not None and e.valid:
                    record_join(side, n, m, e)
                    return
            return
        # One greedy step of the other tree towards n (RRTConnect's connect).
        grown = grow(1 - side, _steer(other, nearest, s, config, metric, extender))
        if grown is not None and metric.norm(other.states[grown].x - s.x) <= config.goal_radius:
            e = connect(other, grown, s, optional=False)
            if e is not None and e.valid:
                record_join(1 - side, grown, n, e)

    def grow(side: int, proposal: Proposal | None) -> int | None:
        """Extend ``trees[side]`` by ``proposal`` with RRT*'s choose-parent and rewiring; the new node or None."""
        if proposal is None:
            counters.failed += 1
            return None
        if total_nodes() >= config.max_nodes:
            return None
        tree = trees[side]
        near = proposal.near
        near_state = tree.states[near]
        ext = edge(near_state, proposal.tau, tree.tangent(near) @ (proposal.tau - near_state.tau), None)
        if not ext.valid:
            counters.failed += 1
            return None
        new_state = ext.end
        closest, neighbours = tree.nearest_within(new_state.x, config.neighbour_radius)
        if metric.norm(tree.states[closest].x - new_state.x) < config.min_node_distance:
            counters.failed += 1
            return None
        best_parent, best_cost, best_edge = near, tree.costs[near] + ext.cost_mm, ext.states[:-1]
        tip = new_state.tip_position_m
        # Once a path exists, an optional edge that cannot lead to a shorter
        # one is not checked (informed): its cost so far plus the straight
        # tip distance to the tree's far end must beat the best path.
        best_mm = best_join()[0]
        informed = math.isfinite(best_mm)
        h_new = to_go_mm(side, tip) if informed else 0.0
        others = neighbours[neighbours != near]
        costs, tips_mm = tree.costs_of(others), tree.tip_distances_mm(others, tip)
        bounds = sorted(zip((costs + tips_mm).tolist(), others.tolist(), strict=True))
        for bound, j in bounds[: config.max_rewire_checks]:
            if bound >= best_cost or bound + h_new >= best_mm:
                break
            e = connect(tree, j, new_state)
            if e is not None and e.valid and tree.costs[j] + e.cost_mm < best_cost:
                best_parent, best_cost, best_edge = j, tree.costs[j] + e.cost_mm, e.states[:-1]
                break
        new = tree.add(new_state, best_parent, best_cost, best_edge)
        tree.charts[new] = extender.added(tree, new, proposal.chart)
        filed(side, new)
        if best_parent != near:  # else the same nodes, whose costs and tips have not changed
            others = neighbours[neighbours != best_parent]
            costs, tips_mm = tree.costs_of(others), tree.tip_distances_mm(others, tip)
        via_new = best_cost + tips_mm
        gain = via_new - costs
        keep = gain < 0.0
        if informed:
            keep &= via_new + to_go_mm_many(side, tree.tips[others]) < best_mm
        gains = sorted(zip(gain[keep].tolist(), others[keep].tolist(), strict=True))
        for _, j in gains[: config.max_rewire_checks]:
            e = connect(tree, new, tree.states[j])
            if e is not None and e.valid and best_cost + e.cost_mm < tree.costs[j] and not _is_ancestor(tree, j, new):
                tree.reparent(j, new, best_cost + e.cost_mm, e.states[:-1])
                best_known.clear()
                counters.rewires += 1
        return new

    def to_go_mm(side: int, tip: np.ndarray) -> float:
        """A lower bound of the tip path [mm] from ``tip`` to the far end of ``trees[side]``'s search (a goal, or the start)."""
        if side == START:
            d = goal_tips - tip
            return float(np.sqrt(np.add.reduce(d * d, axis=1)).min()) * 1e3  # np.linalg.norm(d, axis=1)'s sums
        d = tip - start_tip
        return math.sqrt(d.dot(d)) * 1e3  # np.linalg.norm(d)'s sum

    def to_go_mm_many(side: int, tips: np.ndarray) -> np.ndarray:
        """``to_go_mm`` of each row of ``tips`` (k, 3) [m], (k,) [mm]."""
        if side == START:
            d = tips[:, None, :] - goal_tips[None, :, :]
            return np.sqrt(einsum("kgj,kgj->kg", d, d)).min(axis=1) * 1e3  # type: ignore[no-any-return]
        d = tips - start_tip
        return np.sqrt(einsum("kj,kj->k", d, d)) * 1e3  # type: ignore[no-any-return]

    def informed_chart_ok(cid: int, best_mm: float) -> bool:
        bound_mm = chart_bounds_mm.get(cid)
        if bound_mm is None or not math.isfinite(best_mm):
            return True
        return bound_mm < best_mm

    for n in range(len(trees[GOAL])):
        e = connect(trees[START], 0, trees[GOAL].states[n], optional=False) \
            if metric.norm(trees[GOAL].states[n].x - root.x) <= config.goal_radius else None
        if e is not None and e.valid:
            record_join(START, 0, n, e)

    status = PlanStatus.NO_PATH
    deadline_hit = False
    next_report_s = 0.0
    side = START
    while total_nodes() < config.max_nodes:
        if joins and config.stop_at_first_path:
            break
        if budget.expired():
            status = PlanStatus.TIMEOUT
            deadline_hit = True
            break
        if counters.samples >= config.sample_budget:
            break
        counters.samples += 1
        tree, other = trees[side], trees[1 - side]
        target = None
        if config.goal_bias > 0.0 and rng.random() < config.goal_bias:
            target = other.states[len(other) - 1]
        best_mm = best_join()[0]
        proposal = _informed_propose(extender, tree, rng, target, side_charts[side][: side_count[side]], best_mm,
                                     informed_chart_ok)
        new = grow(side, proposal)
        if new is not None:
            try_join(side, new)
        side = 1 - side
        if progress is not None and clock is not None and budget.elapsed() >= next_report_s:
            next_report_s = budget.elapsed() + PROGRESS_PERIOD_S
            progress(PlanProgress(total_nodes(), len(extender.atlas), float(best_join()[0]) if joins else math.nan,
                                  budget.elapsed()))

    best_cost, join = best_join()
    if join is not None:
        status = PlanStatus.EXACT
    offset = len(trees[START])
    path: tuple = ()  # type: ignore[type-arg]
    links: tuple[tuple[int, int], ...] = ()
    goal_index = -1
    cost = math.nan
    if join is not None:
        a_nodes = trees[START].path_to(join.a)
        b_nodes = trees[GOAL].path_to(join.b)
        points = path_points(trees[START], a_nodes)
        b_basis, b_x = (lambda: trees[GOAL].basis(join.b)), trees[GOAL].states[join.b].x
        points.extend(path_charts.PathPoint(s, -1, -1, b_basis, b_x) for s in join.states)
        points.extend(path_points(trees[GOAL], b_nodes, offset=offset, reverse=True))
        path = path_charts.assign(extender.atlas, points)
        links = ((join.a, join.b + offset),)
        goal_index = goal_ids[goal_root_of[b_nodes[0]]]
        cost = best_cost
    charts = extender.atlas.charts()
    nodes = tuple(
        TreeNode(i + (offset if side_ == GOAL else 0),
                 (p + offset if side_ == GOAL and p >= 0 else p), s.lam, s.tau, s.tip_position_m,
                 trees[side_].costs[i], trees[side_].charts[i], tree_id=side_)
        for side_ in (START, GOAL)
        for i, (s, p) in enumerate(zip(trees[side_].states, trees[side_].parents, strict=True))
    )
    stats = PlanStats(
        samples=counters.samples, nodes=total_nodes(), charts=len(charts), projections=counters.projections,
        tangent_evaluations=counters.tangents, samples_to_first_path=first_path_nodes, time_s=budget.elapsed(),
        time_to_first_path_s=first_path_time, edge_checks=counters.edge_checks, rewires=counters.rewires,
        failed_extensions=counters.failed, deadline_hit=deadline_hit,
    )
    return PlanResult(status, config.planner, seed, path, cost, charts, nodes, stats,
                      goal_index=goal_index, config=config.as_dict(), links=links)


def _steer(tree: Tree, near: int, target: State, config: PlannerConfig, metric: Metric,
           extender: AtlasExtender) -> Proposal | None:
    """A step from ``tree``'s node ``near`` towards ``target`` in the node's chart, cut to ``extension``."""
    atlas = extender.atlas
    c_near = tree.charts[near]
    near_state = tree.states[near]
    dy = atlas.coordinates(c_near, target.x) - extender.node_coordinates(tree, near)
    span = metric.norm(atlas.basis(c_near) @ dy)
    if span < 1e-9:
        return None
    reach = min(config.extension or config.exploration * config.chart_radius, span)
    tau = extender.box.clip(near_state.tau + dy * (reach / span))
    if metric.tau_norm(tau - near_state.tau) < 1e-9:
        return None
    return Proposal(near, tau, None, c_near)


def _informed_propose(extender: AtlasExtender, tree: Tree, rng: np.random.Generator, target: State | None,
                      among: np.ndarray, best_mm: float, chart_ok: Callable[[int, float], bool]) -> Proposal | None:
    """AtlasRRT*'s SAMPLE among this tree's charts and STEER; once a path exists, charts that cannot shorten it are redrawn.

    Each tree samples its own charts: on the shared atlas the other tree's
    charts, far away, would steer this tree's nodes always the same way
    (excursion: the start tree never left its root in 6 of 10 seeds).
    """
    if target is not None:
        return extender.propose(tree, rng, target)
    delta = rng.uniform(0.5, 1.0)
    cid, z = extender.draw_direction(rng, among)  # ``sample_direction``, scaled below once kept
    if math.isfinite(best_mm):
        for _ in range(INFORMED_DRAWS - 1):
            if chart_ok(cid, best_mm):
                break
            # A refused chart keeps its count, so the paper's rule draws it less.
            cid, z = extender.draw_direction(rng, among)
    return extender.steer(tree, extender.sample_point(cid, extender.scale_direction(z, delta)), cid, delta)


__all__ = ["run_bidirectional"]
