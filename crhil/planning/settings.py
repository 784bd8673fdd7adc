"""Planner settings: one frozen value, validated once, with the paper's and our defaults.

The paper (Wang & Chen, section V) used R = 10, epsilon = 5, beta = 5,
M = diag(1e2, 1e2, 1e2, 0.8, 0.8, 0.8, 1, 1, 1e4) and tree extension
distances 20 (RRT*-(lambda,tau)) and 7 (RRT*-tau, no lambda component);
AtlasRRT* solved psi straight from the random sample at delta*beta*R.
``PAPER`` holds those (from ``crhil.planning.registry``); ``PlannerConfig``'s defaults are ours, tuned on scenarios 1 and 2
(see plans/README.md for the measurements behind each change).
``crhil plan --paper-settings`` plans with ``PAPER``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from crhil.errors import ConfigError
from crhil.input_limits import PLANNER_INT_RANGES
from crhil.model.stability import Check, StabilityMode
from crhil.planning.atlas import PAPER_METRIC_DIAGONAL
from crhil.planning.registry import DEFAULT_PLANNER, PLANNERS, REGISTRY
from crhil.planning.tension_box import TENSION_BOXES

STABILITY_MODES = ("energy", "rank")
MAX_SWEEP_HALVINGS = PLANNER_INT_RANGES["sweep_halvings"][1]


@dataclass(frozen=True, slots=True, kw_only=True)
class PlannerConfig:
    """Settings of one planner run. Distances are in the metric M.

    Attributes
    ----------
    planner
        A name of ``crhil.planning.registry`` (``atlas-birrt-star``, the
        default; ``atlas-rrt-star``, ``rrt-star-tau``, ``rrt-star-lambda-tau``).
    max_nodes
        Stop when the tree holds this many nodes (the paper: 300).
    time_limit_s
        Stop after this much wall time [s]; None for no limit.
    max_samples
        Stop after this many samples (guards against a region where every
        extension fails); 0 means 20 * max_nodes.
    stop_at_first_path
        Return as soon as a goal is reached (local replanning).
    metric
        (9,) diagonal of M.
    chart_radius
        R: validity radius of a chart.
    chart_epsilon
        epsilon: largest distance between a chart and the manifold.
    exploration
        beta: AtlasRRT* samples at delta*beta*R from a chart origin, delta in [0.5, 1].
    extension
        Longest extension of the tree towards a sample (0: the paper's
        AtlasRRT*, which solves psi at the sample itself).
    continuation_step
        Longest predicted step between two checked configurations on an edge.
    neighbour_radius
        RRT* choose-parent and rewiring radius.
    max_rewire_checks
        Most rewiring continuations tried per new node (cheapest first).
    max_halvings
        Times a failing extension step may be halved.
    connect_halvings
        The same for optional edges (choose-parent, rewire, goal links).
    sweep_halvings
        Further halvings of a step whose only fault is the swept-backbone
        test (it moved farther than its clearance proves safe), for every
        edge (0: none, the paper's planner).
    max_iterations
        Newton iterations per continuation step.
    connect_iterations
        The same for optional edges.
    connect_mismatch
        An optional edge is tried only if the tangent at its first node
        predicts the far node's lambda to within this fraction of their distance.
    goal_bias
        Probability of sampling a goal instead of a random point (the
        two-tree planner: the other tree's newest node).
    goal_radius
        A node this close to a goal tries to connect to it (the two-tree
        planner: to the other tree's nodes this close).
    stability
        ``"energy"``: every node and continuation point is a minimum of the
        energy (Morse index 0) and an edge must not change the index;
        ``"rank"``: the paper's set A-bar, rank F_lambda = 6 (for Table I).
    keep_det_sign
        Reject edges on which sign(det F_lambda) changes (stricter than the
        paper; see ``crhil.planning.continuation``). Energy mode always does.
    min_node_distance
        A new node closer than this to an existing one is dropped.
    tension_box
        Where the atlas planners may steer the tensions
        (``crhil.planning.tension_box``): ``"limits"`` (the robot's whole
        range, +-max_tension_n: the default and the paper's) or
        ``"margin"`` (the ends' tensions widened by ``tension_margin_n``: a
        user's explicit choice). The length always keeps its whole range.
    tension_margin_n
        The ``"margin"`` box's widening on each side [N]; only with it.
    lambda_margin
        RRT*-(lambda,tau): half-widths (6,) [N m, N] added around the free-space
        lambda range to make the sampling box.
    """

    planner: str = DEFAULT_PLANNER
    max_nodes: int = 300
    time_limit_s: float | None = None
    max_samples: int = 0
    stop_at_first_path: bool = False
    metric: tuple[float, ...] = PAPER_METRIC_DIAGONAL
    chart_radius: float = 6.0
    chart_epsilon: float = 5.0
    exploration: float = 2.0
    extension: float = 8.0
    continuation_step: float = 8.0
    neighbour_radius: float = 12.0
    max_rewire_checks: int = 2
    max_halvings: int = 1
    connect_halvings: int = 0
    sweep_halvings: int = 0
    max_iterations: int = 6
    connect_iterations: int = 4
    connect_mismatch: float = 0.4
    goal_bias: float = 0.05
    goal_radius: float = 14.0
    min_node_distance: float = 0.5
    stability: str = "energy"
    keep_det_sign: bool = False
    tension_box: str = "limits"
    tension_margin_n: float | None = None
    lambda_margin: tuple[float, ...] = (0.3, 0.3, 0.02, 10.0, 10.0, 10.0)

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ConfigError(f"planner must be one of {', '.join(PLANNERS)}, got {self.planner!r}")
        if self.stability not in STABILITY_MODES:
            raise ConfigError(f"planner.stability must be one of {', '.join(STABILITY_MODES)}, "
                              f"got {self.stability!r}")
        if self.max_nodes < 2:
            raise ConfigError(f"planner.max_nodes must be at least 2, got {self.max_nodes}")
        if self.time_limit_s is not None and not (self.time_limit_s > 0 and math.isfinite(self.time_limit_s)):
            raise ConfigError(f"planner.time_limit_s must be positive, got {self.time_limit_s}")
        if self.max_samples < 0:
            raise ConfigError("planner.max_samples must not be negative")
        if len(self.metric) != 9 or any(not (m > 0 and math.isfinite(m)) for m in self.metric):
            raise ConfigError(f"planner.metric must be 9 positive numbers, got {list(self.metric)}")
        for name in ("min_node_distance", "connect_mismatch", "chart_radius", "chart_epsilon", "exploration", "continuation_step",
                     "neighbour_radius", "goal_radius"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"planner.{name} must be a positive number, got {value!r}")
        if not (self.extension >= 0 and math.isfinite(self.extension)):
            raise ConfigError(f"planner.extension must be a non-negative number, got {self.extension!r}")
        if not 0.0 <= self.goal_bias < 1.0:
            raise ConfigError(f"planner.goal_bias must be in [0, 1), got {self.goal_bias}")
        for name in ("max_rewire_checks", "max_halvings", "connect_halvings", "sweep_halvings"):
            if getattr(self, name) < 0:
                raise ConfigError(f"planner.{name} must not be negative")
        if self.sweep_halvings > MAX_SWEEP_HALVINGS:
            raise ConfigError(f"planner.sweep_halvings must be at most {MAX_SWEEP_HALVINGS}, got {self.sweep_halvings}")
        if self.max_iterations < 1 or self.connect_iterations < 1:
            raise ConfigError("planner.max_iterations and connect_iterations must be at least 1")
        if self.tension_box not in TENSION_BOXES:
            raise ConfigError(f"planner.tension_box must be one of {', '.join(TENSION_BOXES)}, "
                              f"got {self.tension_box!r}")
        if (self.tension_box == "margin") != (self.tension_margin_n is not None):
            raise ConfigError('planner.tension_margin_n goes with tension_box = "margin", and only with it '
                              f'(tension_box {self.tension_box!r}, tension_margin_n {self.tension_margin_n!r})')
        if self.tension_margin_n is not None and not (
                self.tension_margin_n > 0 and math.isfinite(self.tension_margin_n)):
            raise ConfigError(f"planner.tension_margin_n must be a positive number, got {self.tension_margin_n!r}")
        if len(self.lambda_margin) != 6 or any(not (m >= 0 and math.isfinite(m)) for m in self.lambda_margin):
            raise ConfigError("planner.lambda_margin must be 6 non-negative numbers")

    @property
    def check(self) -> Check:
        """The validity check of this run's stability mode (modes not named: the inner loops' form)."""
        return Check(StabilityMode(self.stability), explain=False)

    @property
    def sample_budget(self) -> int:
        return self.max_samples or 20 * self.max_nodes

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            d[f.name] = list(v) if isinstance(v, tuple) else v
        return d


# The paper's values per planner (from the registry): R, epsilon, beta, the
# delta beta R extension, the whole tension range, the baselines' extensions.
PAPER: dict[str, dict[str, Any]] = {name: dict(spec.paper) for name, spec in REGISTRY.items()}


def default_config(planner: str = DEFAULT_PLANNER, *, paper: bool = False, **overrides: Any) -> PlannerConfig:
    """Our defaults for ``planner`` (the paper's with ``paper``), with ``overrides`` applied."""
    if planner not in REGISTRY:
        raise ConfigError(f"planner must be one of {', '.join(PLANNERS)}, got {planner!r}")
    spec = REGISTRY[planner]
    values = {**spec.defaults, **(spec.paper if paper else {}), **overrides}
    return PlannerConfig(planner=planner, **values)


def config_from_mapping(table: Mapping[str, Any], source: str = "<memory>", *, paper: bool = False,
                        **overrides: Any) -> PlannerConfig:
    """A PlannerConfig from a problem's ``[planner]`` table; unknown keys are errors.

    ``overrides`` (e.g. from the command line) win over the table; None values are ignored.
    ``paper`` (``--paper-settings``): the paper's values of the chosen planner win over
    the table too (a problem tuned for our planner plans with the paper's), the overrides still win.
    """
    known = {f.name: f for f in fields(PlannerConfig)}
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"{source}: planner.{key} is not a known key (known: {', '.join(sorted(known))})")
        values[key] = _coerce(key, value, known[key].type, source)
    given = {k: v for k, v in overrides.items() if v is not None}
    planner = given.get("planner", values.get("planner", DEFAULT_PLANNER))
    if paper and planner in REGISTRY:
        values.update(REGISTRY[planner].paper)
    values.update(given)
    values.pop("planner", None)
    try:
        return default_config(planner, **values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _coerce(key: str, value: Any, type_name: Any, source: str) -> Any:
    where = f"{source}: planner.{key}"
    text = str(type_name)
    if "tuple" in text:
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise ConfigError(f"{where} must be a list of numbers")
        return tuple(float(v) for v in value)
    if text == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false")
        return value
    if text == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string")
        return value
    if text == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} must be a number")
    return float(value)


__all__ = ["DEFAULT_PLANNER", "PAPER", "PLANNERS", "STABILITY_MODES", "PlannerConfig", "config_from_mapping", "default_config", "replace"]
