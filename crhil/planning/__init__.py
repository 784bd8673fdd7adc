"""Planning on the stable-equilibrium manifold: bidirectional AtlasRRT*, AtlasRRT* and the paper's baselines.

Pure math: no files, CAN, clocks or threads. A time limit needs a clock
callable (e.g. ``time.perf_counter``) passed in by the caller.

    result = plan(model, start, [goal], default_config(), rng=np.random.default_rng(0),
                  clock=time.perf_counter)

``start`` and each goal are anything with ``tau`` (3,) and ``lambda_guess``
(6,) or ``lam`` (6,) attributes: a problem's Endpoint, an Equilibrium, a
path Waypoint. The result's ``status`` says how it ended; no expected
outcome raises.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from crhil.model import StaticsModel
from crhil.model.configuration import Endpoint
from crhil.planning.atlas import Atlas, Chart, Metric
from crhil.planning.continuation import ContinuationSettings, Edge, State, continue_edge
from crhil.planning.registry import DEFAULT_PLANNER, REGISTRY
from crhil.planning.result import PlanResult, PlanStats, PlanStatus, TreeNode, Waypoint
from crhil.planning.rrt_star import PlanProgress
from crhil.planning.settings import PAPER, PLANNERS, PlannerConfig, config_from_mapping, default_config


def plan(
    model: StaticsModel,
    start: object,
    goals: Sequence[object],
    config: PlannerConfig,
    *,
    rng: np.random.Generator,
    seed: int | None = None,
    clock: Callable[[], float] | None = None,
    progress: Callable[[PlanProgress], None] | None = None,
) -> PlanResult:
    """Plan a path from ``start`` to any one of ``goals`` with ``config.planner``.

    Parameters
    ----------
    model
        The statics of the robot in its world.
    start, goals
        Endpoints (``tau`` and ``lambda_guess`` or ``lam``); each is solved and
        checked (converged, stable, collision-free) before sampling starts.
    config
        Planner settings (``default_config(name)``).
    rng
        The only source of randomness: the same seed gives the same plan.
    seed
        Recorded in the result.
    clock
        Seconds as a float, for ``config.time_limit_s`` and the timing
        statistics; None disables both.
    progress
        Called with a ``PlanProgress`` a few times a second (needs ``clock``).
    """
    return REGISTRY[config.planner].run(model, start, goals, config, rng=rng, seed=seed, clock=clock,  # type: ignore[no-any-return]
                                        progress=progress)


__all__ = [
    "DEFAULT_PLANNER",
    "PAPER",
    "PLANNERS",
    "Atlas",
    "Chart",
    "ContinuationSettings",
    "Edge",
    "Endpoint",
    "Metric",
    "PlanProgress",
    "PlanResult",
    "PlanStats",
    "PlanStatus",
    "PlannerConfig",
    "State",
    "TreeNode",
    "Waypoint",
    "config_from_mapping",
    "continue_edge",
    "default_config",
    "plan",
]
