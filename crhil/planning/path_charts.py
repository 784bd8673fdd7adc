"""Which chart of a path covers a configuration: when a plan is made, and while it runs.

``assign``: one implementation for every planner (the one-tree loop, the
two-tree loop and the baselines, which have no atlas: one is built along
the path, so the executor can monitor chart membership whatever planned
the path). ``locate``: the executor's chart monitor asks which of the
plan's frozen charts holds a state estimate. Both decide with
``crhil.planning.atlas``'s membership tests, the only implementation.

A path is a sequence of ``PathPoint``: a configuration, the tree node it
is (or -1 for a continuation point inside an edge), the chart the tree
filed that node in, and the basis of the node that owns the point (the
node whose edge holds it), used to open a chart where none covers it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from crhil.planning.atlas import Atlas, Chart, ChartKey, Metric, membership
from crhil.planning.continuation import State
from crhil.planning.result import Waypoint

NEAREST_ORIGINS_TRIED = 8  # charts tried, nearest origin first, when neither the current chart nor its neighbours cover


@dataclass(frozen=True, slots=True)
class PathPoint:
    """One configuration of a path, as the chart assignment needs it.

    Attributes
    ----------
    state
        The configuration.
    node_id
        Its id in the written tree, -1 for a continuation point.
    node_chart
        The chart the tree filed the node in (-1: none, or a continuation point).
    owner_basis
        Returns Phi (9, 3) at the tree node that owns this point (its own
        node, or the node whose edge holds it).
    owner_x
        (9,) that owner's configuration (where a chart is opened first).
    """

    state: State
    node_id: int
    node_chart: int
    owner_basis: Callable[[], np.ndarray]
    owner_x: np.ndarray


def assign(atlas: Atlas, points: Sequence[PathPoint]) -> tuple[Waypoint, ...]:
    """Waypoints for ``points`` with the chart covering each; charts are opened in ``atlas`` where needed.

    Tries the current chart, then the node's own chart, then the current
    chart's neighbours, then the charts with the nearest origins; a point
    no chart covers gets a chart at its owner node (or at itself when the
    owner's chart does not reach it).
    """
    out: list[Waypoint] = []
    current: int | None = points[0].node_chart if points and points[0].node_chart >= 0 else None
    previous: np.ndarray | None = None
    previous_basis: Callable[[], np.ndarray] = points[0].owner_basis if points else (lambda: np.empty((9, 3)))
    for p in points:
        x = p.state.x
        cid = covering(atlas, x, current, p.node_chart)
        if cid is None:
            basis = p.owner_basis()
            cid = atlas.add(p.owner_x, basis)
            if not atlas.contains(cid, x):
                cid = atlas.add(x, basis)
        elif cid != current and previous is not None and not atlas.contains(cid, previous):
            # Two charts that each hold one end of a step can leave a gap
            # between them, where the chart monitor would see an estimate
            # that follows the path in none. Charts at both ends overlap
            # over the whole step when it is shorter than 2R.
            cid = atlas.add(x, p.owner_basis())
            if not atlas.contains(cid, previous) and not np.array_equal(atlas.origin(out[-1].chart_id), previous):
                out[-1] = replace(out[-1], chart_id=atlas.add(previous, previous_basis()))
        current = cid
        previous, previous_basis = x, p.owner_basis
        out.append(Waypoint(p.state.lam, p.state.tau, cid, p.state.tip_position_m, p.node_id))
    # A chart opened for a later point puts a half-space into its neighbours,
    # which can cut an earlier point out of the chart it was given: give
    # such a point a chart that covers it in the final atlas (opening one
    # at it where none does, which can cut again: a few passes settle it).
    for _ in range(4):
        moved = False
        for i, (w, p) in enumerate(zip(out, points, strict=True)):
            x = p.state.x
            if atlas.contains(w.chart_id, x):
                continue
            cid = covering(atlas, x, w.chart_id)
            out[i] = replace(w, chart_id=atlas.add(x, p.owner_basis()) if cid is None else cid)
            moved = True
        if not moved:
            break
    return tuple(out)


def covering(atlas: Atlas, x: np.ndarray, current: int | None, hint: int = -1) -> int | None:
    """The chart covering ``x`` (9,): ``current``, ``hint``, ``current``'s neighbours, then nearest origins."""
    if current is not None and atlas.contains(current, x):
        return current
    if hint >= 0 and atlas.contains(hint, x):
        return hint
    for j in ([] if current is None else atlas.neighbour_ids(current)):
        if atlas.contains(j, x):
            return j
    if not len(atlas):
        return None
    order = np.argsort(atlas.metric.norms(atlas.origins() - x))
    for i in order[:NEAREST_ORIGINS_TRIED].tolist():
        if atlas.contains(i, x):
            return i
    return None


def locate(charts: Mapping[ChartKey, Chart], order: Iterable[ChartKey], x: np.ndarray,
           metric: Metric) -> ChartKey | None:
    """The chart of ``charts`` holding ``x`` (9,), tried in ``order`` (the current chart, then the path's ahead).

    The first chart that owns ``x`` wins: both criteria, and the half-spaces
    of those of its neighbours that ``charts`` holds. Each half-space is
    drawn in its own chart's tangent plane, so two neighbours' bisectors can
    leave a sliver neither claims; a point there, or past the bisector of a
    chart not in ``charts``, is still where a chart in ``order`` is valid
    (R and epsilon), and goes to the valid one it is nearest the origin of
    (least ||Phi_c y||_M). None: no chart in ``order`` is valid at ``x``.
    """
    x = np.asarray(x, dtype=float)
    seen: set[ChartKey] = set()
    fallback: tuple[float, ChartKey] | None = None
    for key in order:
        if key in seen or key not in charts:
            continue
        seen.add(key)
        chart = charts[key]
        m = membership(chart, x, metric)
        if not m.valid:
            continue
        if not any(chart.neighbour_key(j) in charts for j in m.violated):
            return key
        if fallback is None or m.reach < fallback[0]:
            fallback = (m.reach, key)
    return None if fallback is None else fallback[1]


__all__ = ["PathPoint", "assign", "covering", "locate"]
