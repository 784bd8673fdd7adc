"""What a planner returns: a status value, the path, the atlas and the tree."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.model.configuration import Configuration
from crhil.planning.atlas import Chart


class PlanStatus(enum.Enum):
    """How planning ended. Only EXACT carries a path."""

    EXACT = "exact"
    NO_PATH = "no_path"
    TIMEOUT = "timeout"
    INVALID_START = "invalid_start"
    INVALID_GOAL = "invalid_goal"


@dataclass(frozen=True, slots=True)
class Waypoint:
    """One configuration on the path.

    Attributes
    ----------
    lam
        (6,) [N m, N].
    tau
        (3,) [N, N, m].
    chart_id
        The chart (of ``PlanResult.charts``) that covers this configuration.
    tip_position_m
        (3,) [m].
    node_id
        The tree node this is, or -1 for a continuation point inside an edge.
    """

    lam: np.ndarray
    tau: np.ndarray
    chart_id: int
    tip_position_m: np.ndarray
    node_id: int

    @property
    def x(self) -> np.ndarray:
        """(9,) (lambda, tau) stacked (``Configuration.x``)."""
        return Configuration(self.lam, self.tau).x


@dataclass(frozen=True, slots=True)
class TreeNode:
    """One node of the RRT* tree.

    Attributes
    ----------
    node_id
        Index in the tree; 0 is the start.
    parent_id
        Parent index, -1 for the root.
    lam, tau, tip_position_m
        (6,), (3,), (3,) as in ``Waypoint``.
    cost_mm
        Tip path length from the start [mm].
    chart_id
        Chart covering the node, -1 for planners without an atlas.
    tree_id
        0 for the start tree; 1 for a bidirectional planner's goal tree,
        whose roots are the goals and whose costs are costs to the goal.
    """

    node_id: int
    parent_id: int
    lam: np.ndarray
    tau: np.ndarray
    tip_position_m: np.ndarray
    cost_mm: float
    chart_id: int
    tree_id: int = 0


@dataclass(frozen=True, slots=True)
class PlanStats:
    """Counters of one planning run.

    Attributes
    ----------
    samples
        Random samples drawn (successful or not).
    nodes
        Tree nodes, start and reached goals included.
    charts
        Charts in the atlas (AtlasRRT*) or built along the path (baselines).
    projections
        Newton solves spent (the paper's psi and every continuation step).
    tangent_evaluations
        [F_lambda F_tau] evaluations (one per chart).
    samples_to_first_path
        Nodes in the tree when the first path appeared (the paper's
        "samples before a path"), None without a path.
    time_s
        Wall time of the run [s] (a measurement; it decides nothing unless
        ``deadline_hit``).
    time_to_first_path_s
        Wall time until the first path [s], None without a path.
    edge_checks
        Continuations run (extensions, parent choices, rewires, goal links).
    rewires
        Nodes that changed parent.
    failed_extensions
        Samples whose extension failed.
    deadline_hit
        The wall-time cap (``PlannerConfig.time_limit_s``) ended the run
        before its work budget did: the outcome then depends on the
        machine's speed. Without a path the status is also ``TIMEOUT``.
    """

    samples: int
    nodes: int
    charts: int
    projections: int
    tangent_evaluations: int
    samples_to_first_path: int | None
    time_s: float
    time_to_first_path_s: float | None
    edge_checks: int
    rewires: int
    failed_extensions: int
    deadline_hit: bool = False

    WALL_TIMES = ("time_s", "time_to_first_path_s")

    def as_dict(self, *, wall_times: bool = True) -> dict[str, Any]:
        """The counters by name; ``wall_times=False`` leaves out the wall-clock measurements."""
        return {name: getattr(self, name) for name in self.__slots__  # type: ignore[attr-defined]
                if wall_times or name not in self.WALL_TIMES}


@dataclass(frozen=True, slots=True)
class PlanResult:
    """The outcome of one planner run.

    Attributes
    ----------
    status
        How it ended.
    planner
        Planner name.
    seed
        Seed of the generator, when the caller gave one.
    path
        Waypoints start to goal (empty without a path).
    cost_mm
        Tip path length of ``path`` [mm] (nan without a path).
    charts
        The atlas (AtlasRRT*), or charts built along the path (baselines).
    tree
        Every tree node.
    stats
        Counters.
    message
        Why the run failed early (invalid start or goal), else "".
    goal_index
        Which of the goals the path reaches, -1 without a path.
    config
        The resolved planner settings.
    links
        (start-tree node, goal-tree node) pairs joined by a continuation
        that the path crosses (bidirectional planners; empty otherwise).
    """

    status: PlanStatus
    planner: str
    seed: int | None
    path: tuple[Waypoint, ...]
    cost_mm: float
    charts: tuple[Chart, ...]
    tree: tuple[TreeNode, ...]
    stats: PlanStats
    message: str = ""
    goal_index: int = -1
    config: dict[str, Any] = field(default_factory=dict)
    links: tuple[tuple[int, int], ...] = ()

    @property
    def success(self) -> bool:
        return self.status is PlanStatus.EXACT

    def path_chart_ids(self) -> tuple[int, ...]:
        """Chart ids the path passes through, in order of first visit."""
        seen: dict[int, None] = {}
        for w in self.path:
            seen.setdefault(w.chart_id, None)
        return tuple(seen)
