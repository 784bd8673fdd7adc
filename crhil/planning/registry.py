"""The planners by name: what runs each, our defaults and the paper's.

One table, read by the settings (valid names), ``crhil plan`` (its
``--planner`` choices, ``--paper-settings``), ``crhil bench planners`` (its
rows, the ``default`` flag) and the plan file's reader. The runner is named
by module and function and imported when used, as python-can names its
backends (``can/interfaces/__init__.py``'s ``BACKENDS``): this module
imports no planner, so the planners may import the settings, which import
this table, without a circle.

The paper (Wang & Chen, section V) used R = 10, epsilon = 5, beta = 5 and
solved psi straight at the random sample (delta beta R steps, here
``extension = 0``) over the robot's whole tension range; its baselines
extended by 7 (RRT*-tau) and 20 (RRT*-(lambda,tau)) in M.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

# The paper's AtlasRRT* settings (the two-tree planner's paper settings are its charts').
_PAPER_ATLAS: Mapping[str, Any] = MappingProxyType({
    "chart_radius": 10.0, "chart_epsilon": 5.0, "exploration": 5.0, "extension": 0.0, "tension_box": "limits",
    "tension_margin_n": None,
})


@dataclass(frozen=True, slots=True)
class PlannerSpec:
    """One planner.

    Attributes
    ----------
    name
        What ``--planner`` and ``[planner] planner`` call it.
    summary
        One line for help texts and the bench.
    runner
        ``"module:function"`` taking ``(model, start, goals, config, *, rng, seed, clock, progress)``,
        with the extender's factory after ``config`` when ``extender`` is set.
    defaults
        Our settings where this planner differs from ``PlannerConfig``'s.
    paper
        The paper's settings (``--paper-settings``), applied over ``defaults``.
    extender
        ``"module:function"`` making the one-tree loop's sampling and steering, "" for a planner with its own loop.
    """

    name: str
    summary: str
    runner: str
    defaults: Mapping[str, Any] = field(default_factory=dict)
    paper: Mapping[str, Any] = field(default_factory=dict)
    extender: str = ""

    def run(self, model: Any, start: Any, goals: Any, config: Any, **kwargs: Any) -> Any:
        """Call the runner, imported on first use; a one-tree runner is handed its extender's factory."""
        extras = (resolve(self.extender),) if self.extender else ()
        return resolve(self.runner)(model, start, goals, config, *extras, **kwargs)


def resolve(target: str) -> Callable[..., Any]:
    """The object a ``"module:function"`` string names, importing its module (python-can's ``_get_class_for_interface``)."""
    module, function = target.split(":")
    return getattr(importlib.import_module(module), function)  # type: ignore[no-any-return]


_SPECS = (
    # The paper's charts and steps over the robot's whole tension range (20 seeds, first path): every
    # bundled problem 20/20, where the old default (R 6, beta 2, extension 12 within the ends' tensions
    # +-8 N) planned none of swing, wall or excursion; faster than it on scenario 1, bar and branches,
    # even on scenario 2, slower on passage; every other R or beta measured lost on scenario 1
    # (plans/README.md, "The sampler's box and the charts").
    # Sweep halvings 3 (one-tree: 0): bar 14/20 -> 20/20 and passage 18/20 -> 20/20 on the split-step model.
    PlannerSpec("atlas-birrt-star", "bidirectional AtlasRRT*: start and goal trees on one atlas (the default)",
                "crhil.planning.bidirectional:run_bidirectional",
                defaults={**_PAPER_ATLAS, "sweep_halvings": 3}, paper=_PAPER_ATLAS),
    PlannerSpec("atlas-rrt-star", "the paper's AtlasRRT* (Table I)", "crhil.planning.rrt_star:run_rrt_star",
                paper=_PAPER_ATLAS, extender="crhil.planning.atlas_rrt_star:AtlasExtender"),
    PlannerSpec("rrt-star-tau", "the paper's RRT*-tau baseline", "crhil.planning.rrt_star:run_rrt_star",
                defaults={"extension": 7.0}, paper={"extension": 7.0},
                extender="crhil.planning.baselines:TauExtender"),
    PlannerSpec("rrt-star-lambda-tau", "the paper's RRT*-(lambda,tau) baseline", "crhil.planning.rrt_star:run_rrt_star",
                defaults={"extension": 20.0}, paper={"extension": 20.0},
                extender="crhil.planning.baselines:LambdaTauExtender"),
)

REGISTRY: Mapping[str, PlannerSpec] = MappingProxyType({s.name: s for s in _SPECS})
PLANNERS: tuple[str, ...] = tuple(REGISTRY)
DEFAULT_PLANNER = "atlas-birrt-star"
# The paper's three planners, in Table I's order.
PAPER_PLANNERS: tuple[str, ...] = ("atlas-rrt-star", "rrt-star-tau", "rrt-star-lambda-tau")


def spec(name: str) -> PlannerSpec:
    """The planner called ``name``; KeyError for an unknown name (settings turn it into a ConfigError)."""
    return REGISTRY[name]


__all__ = ["DEFAULT_PLANNER", "PAPER_PLANNERS", "PLANNERS", "REGISTRY", "PlannerSpec", "resolve", "spec"]
