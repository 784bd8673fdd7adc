"""The OMPL peer: AtlasStateSpace + one of OMPL's planners on crhil's compiled residual and validity check.

Run one seed per process (``python -m crhil.bench.ompl_peer PROBLEM SEED
CPU_LIMIT_S [PLANNER [STABILITY]]``, PROBLEM a bundled name or a problem
file): OMPL 2.0.1's ``RNG.setSeed`` works only before its first random
number in a process. Prints one JSON object.
``PLANNER`` is a key of ``OMPL_PLANNERS`` (default: the problem's best,
``best_planner``); ``STABILITY`` is ``energy`` or ``rank`` (default: the
problem's ``[planner] stability``, else energy).

The ambient coordinates are z = sqrt(M) x, so OMPL's Euclidean distances
are crhil's metric M; the constraint is F(z / sqrt(M)) with the Jacobian
[F_lambda F_tau] diag(1/sqrt(M)), both from ``StaticsModel.residual_jacobian``.
A state is valid when its tau is within the robot's limits and Newton at
its tau, started from its lambda, converges to an equilibrium that passes
crhil's own ``Check`` (energy: a minimum of the energy; rank: the paper's
full rank), collision-free.

The same problem as crhil's planners get (``ambient_box``, ``configure_atlas``):

- the tensions are bounded by the robot's limits, the box crhil's growing
  tension box grows into (``crhil.planning.tension_box``; a user's fixed
  ``"margin"`` box when the problem asks for one); OMPL's atlas walk stops
  at the ambient bounds;
- lambda is not bounded by crhil's atlas planners; OMPL needs bounds, so
  they are the free-space lambda range over the actuation box (the
  RRT*-(lambda, tau) box) grown to hold the start's and goal's lambda, all
  widened by ``lambda_margin``. Contact moves lambda outside the free-space
  range: the branches problem's flanks twist the rod by 0.03 N m against
  a free-space box of +-0.02 N m, and OMPL refused both ends as out of
  bounds (it stopped at once with no path in every seed);
- charts: OMPL's rho = crhil's R, epsilon = crhil's epsilon (both in M,
  through the scaling). crhil's charts have no angle condition; OMPL's
  alpha (largest angle between a chart and the manifold) keeps its
  default pi/16, which only makes OMPL's charts smaller where the manifold
  curves. Exploration (OMPL: the probability of sampling beyond the
  charts) and lambda (OMPL's traversal detour ratio) keep OMPL's defaults
  (0.75, 2); their crhil namesakes mean something else. delta (OMPL's
  traversal step) is 0.5, the largest the binding accepts for our extent;
  crhil's continuation step is 8.
- the range (longest extension) of tree planners is crhil's default
  planner's ``extension``; the goal is reached within 1 unit of M.

Stopping rule, as for crhil's first-path runs: the first exact path, or
``cpu_limit_s`` of this process's CPU time (a CPU limit, not OMPL's usual
wall time, so a busy machine does not cut OMPL short; checked every
``SLICE_S`` of wall time, so a run may overshoot by that much, and FMT*
and BFMT* sample their whole batch before they look at any limit). Cost is the tip
path length along OMPL's interpolated solution path.

Fairness the other way: OMPL checks validity only at the states it visits
(delta apart), not along the edge between them as crhil's continuation
does, and its interpolated solution path is not checked at all (it can
leave the robot's limits: ``states_outside_limits``). Each solution is
therefore re-checked with crhil's edge test
(``crhil.planning.continuation.continue_edge`` between consecutive states
of the interpolated path, arriving at the next state): ``edges_valid`` /
``edges`` in the output, ``path_valid`` when all pass.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import numpy as np

# OMPL's geometric planners the 2.0.1 bindings expose that plan on AtlasStateSpace.
# They have no BiTRRT, TRRT, LazyPRM, STRIDE, EST or SBL.
OMPL_PLANNERS = ("RRTConnect", "RRT", "RRTstar", "PRM", "PRMstar", "KPIECE1", "BKPIECE1", "LBKPIECE1",
                 "BITstar", "AORRTC", "FMT", "BFMT")
# OMPL's two fastest planners to a first path per suite problem (one where only one planned), from a
# sweep of every planner above at seed 0 with a 4 s CPU limit, in the robot's whole tension range
# (plans/README.md, "OMPL's planners on the suite"; branches: its seed-0 best, AORRTC and RRTConnect,
# planned 0 and 2 of 10 seeds, PRM and BKPIECE1 8 of 10); the bench runs both and flags the better.
OMPL_BEST = {"scenario1": ("KPIECE1", "PRM"), "scenario2": ("PRMstar", "PRM"), "bar": ("BKPIECE1", "PRMstar"),
             "passage": ("RRTConnect", "PRMstar"), "branches": ("PRM", "BKPIECE1"),
             "excursion": ("RRTConnect", "KPIECE1"), "swing": ("KPIECE1", "BKPIECE1"), "wall": ("BKPIECE1",),
             "cluttered": ("PRM", "RRTConnect")}
# A problem not in the sweep (a user's file) gets the planners that were the fastest on some suite problem.
OMPL_UNSWEPT = ("RRTConnect", "KPIECE1", "BKPIECE1")


def candidates(problem: str) -> tuple[str, ...]:
    """OMPL's best planners on a suite problem (``OMPL_UNSWEPT`` for a problem not in the sweep)."""
    return OMPL_BEST.get(problem, OMPL_UNSWEPT)


def best_planner(problem: str) -> str:
    """OMPL's fastest planner on a suite problem in the sweep."""
    return candidates(problem)[0]


# The wall-time slice OMPL plans in between checks of the CPU limit [s].
SLICE_S = 0.2


def available() -> bool:
    try:
        import ompl  # noqa: F401
    except ImportError:
        return False
    return True


def ambient_box(model: Any, config: Any, ends_x: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """OMPL's ambient bounds in x = (lambda, tau): (lo (9,), hi (9,)); see the module docstring."""
    from crhil.planning.baselines import lambda_box
    from crhil.planning.tension_box import TensionBox

    margin = np.asarray(config.lambda_margin, dtype=float)
    ends = np.array(ends_x, dtype=float)
    lam_lo, lam_hi = lambda_box(model, margin)
    lam_lo = np.minimum(lam_lo, ends[:, :6].min(axis=0) - margin)
    lam_hi = np.maximum(lam_hi, ends[:, :6].max(axis=0) + margin)
    # A fixed box is crhil's; OMPL cannot grow one, so crhil's growing box
    # is the box it grows into: the robot's limits.
    kind = "margin" if config.tension_box == "margin" else "limits"
    box = TensionBox(model.robot, kind, ends[:, 6:], config.tension_margin_n)
    return np.concatenate([lam_lo, box.lo]), np.concatenate([lam_hi, box.hi])


def configure_atlas(space: Any, config: Any) -> None:
    """crhil's chart radius and epsilon on OMPL's AtlasStateSpace (in z = sqrt(M) x, so in M)."""
    space.setRho(config.chart_radius)
    space.setEpsilon(config.chart_epsilon)
    space.setDelta(0.5)


def edge_check(model: Any, config: Any, xs: list[np.ndarray]) -> tuple[int, int]:
    """crhil's continuation edge test between consecutive configurations ``xs``: (valid edges, edges).

    An edge with an end outside the robot's limits is invalid (OMPL's
    interpolated path can leave its bounds between the states it checked).
    """
    from crhil.planning.atlas import Metric
    from crhil.planning.continuation import ContinuationSettings, State, continue_edge

    metric = Metric.of(config.metric)
    settings = ContinuationSettings(step=config.continuation_step, max_halvings=config.max_halvings,
                                    max_iterations=config.max_iterations, keep_det_sign=config.keep_det_sign,
                                    check=config.check)
    states = [None if model.robot.tau_violation(x[6:]) else State.of(model.solve(x[6:], x[:6]), model)
              for x in xs]
    valid = 0
    for a, b in zip(states, states[1:], strict=False):
        if a is not None and b is not None:
            edge = continue_edge(model, a, b.tau, b.lam - a.lam, metric, settings, lam_target=b.lam)
            valid += bool(edge.valid)
    return valid, len(states) - 1


def run_peer(scenario: str, seed: int, cpu_limit_s: float, planner_name: str | None = None,
             stability: str | None = None) -> dict[str, Any]:
    from ompl import util as ou

    ou.RNG.setSeed(seed + 1)  # before any other OMPL call: see the module docstring
    ou.setLogLevel(ou.LOG_ERROR) if hasattr(ou, "setLogLevel") else None
    from ompl import base as ob
    from ompl import geometric as og

    from crhil.bench.planners import load_bench_problem
    from crhil.model import Check, StabilityMode, StaticsModel
    from crhil.planning import config_from_mapping

    planner_name = planner_name or best_planner(scenario)
    problem = load_bench_problem(scenario)
    config = config_from_mapping(problem.planner, scenario, stability=stability)
    check = Check(StabilityMode(config.stability), explain=False)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    scale = np.sqrt(np.asarray(config.metric))
    counters = {"function": 0, "jacobian": 0, "valid": 0}

    class Statics(ob.Constraint):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__(9, 6, 1e-8)

        def function(self, z, out):  # type: ignore[no-untyped-def]
            counters["function"] += 1
            x = np.asarray(z) / scale
            out[:] = model.residual_jacobian(x[:6], x[6:])[0]

        def jacobian(self, z, out):  # type: ignore[no-untyped-def]
            counters["jacobian"] += 1
            x = np.asarray(z) / scale
            _, f_lam, f_tau = model.residual_jacobian(x[:6], x[6:])
            out[:, :] = np.hstack([f_lam, f_tau]) / scale

    start_eq = model.solve(np.array(problem.start.tau), problem.start.lambda_guess)
    goal_eq = model.solve(np.array(problem.goal.tau), problem.goal.lambda_guess)
    lo, hi = ambient_box(model, config, [start_eq.x, goal_eq.x])
    ambient = ob.RealVectorStateSpace(9)
    bounds = ob.RealVectorBounds(9)
    for i in range(9):
        bounds.setLow(i, float(lo[i] * scale[i]))
        bounds.setHigh(i, float(hi[i] * scale[i]))
    ambient.setBounds(bounds)
    constraint = Statics()
    space = ob.AtlasStateSpace(ambient, constraint)
    info = ob.ConstrainedSpaceInformation(space)
    setup = og.SimpleSetup(info)

    def valid(state) -> bool:  # type: ignore[no-untyped-def]
        counters["valid"] += 1
        x = np.array([state[i] for i in range(9)]) / scale
        if problem.robot.tau_violation(x[6:]):
            return False
        eq = model.solve(x[6:], x[:6])
        return bool(check(model, eq).ok)  # a plain bool: the binding rejects numpy.bool_

    setup.setStateValidityChecker(valid)
    start, goal = space.allocState(), space.allocState()
    start.copy([float(v) for v in start_eq.x * scale])
    goal.copy([float(v) for v in goal_eq.x * scale])
    space.anchorChart(start)
    space.anchorChart(goal)
    setup.setStartAndGoalStates(start, goal, 1.0)
    planner = getattr(og, planner_name)(info)
    if hasattr(planner, "setRange"):
        planner.setRange(config.extension)
    if hasattr(planner, "setKNearest"):
        planner.setKNearest(False)
    setup.setPlanner(planner)
    configure_atlas(space, config)
    setup.setup()
    pdef = setup.getProblemDefinition()
    objective = pdef.getOptimizationObjective()
    if objective is not None and hasattr(objective, "setCostThreshold"):
        objective.setCostThreshold(ob.Cost(float("inf")))  # any path satisfies it
    t0, cpu0 = time.perf_counter(), time.process_time()
    # The first exact path or the CPU limit, whichever comes first. The termination condition
    # must be OMPL's own (C++): PRM evaluates it in a second thread, and a Python one there
    # deadlocks on the GIL when the run ends without a path. So the planner runs in slices of
    # SLICE_S wall time, each stopped at the first exact path, until the CPU limit is spent;
    # OMPL's planners keep their graph between solve calls.
    while not pdef.hasExactSolution() and time.process_time() - cpu0 < cpu_limit_s:
        setup.solve(ob.plannerOrTerminationCondition(ob.timedPlannerTerminationCondition(SLICE_S),
                                                     ob.exactSolnPlannerTerminationCondition(pdef)))
    elapsed, cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
    success = bool(setup.haveExactSolutionPath())
    cost_mm = None
    states = 0
    edges = edges_valid = None
    outside = 0
    if success:
        path = setup.getSolutionPath()
        path.interpolate()
        states = path.getStateCount()
        xs = [np.array([path.getState(k)[i] for i in range(9)]) / scale for k in range(states)]
        inside = [x for x in xs if not problem.robot.tau_violation(x[6:])]
        outside = len(xs) - len(inside)
        tips = [model.solve(x[6:], x[:6]).tip_position_m for x in inside]  # cost over the states within limits
        cost_mm = float(np.sum(np.linalg.norm(np.diff(np.array(tips), axis=0), axis=1)) * 1e3)
        edges_valid, edges = edge_check(model, config, xs)
    data = ob.PlannerData(info)
    planner.getPlannerData(data)
    return {
        "scenario": scenario, "seed": seed, "planner": planner_name, "stability": config.stability,
        "success": success, "time_s": elapsed, "cpu_s": cpu_s, "cpu_limit_s": cpu_limit_s, "cost_mm": cost_mm,
        "nodes": int(data.numVertices()), "path_states": states, "charts": int(space.getChartCount()),
        "edges": edges, "edges_valid": edges_valid, "path_valid": None if edges is None else edges_valid == edges,
        "states_outside_limits": outside,
        "validity_checks": counters["valid"], "constraint_evaluations": counters["function"] + counters["jacobian"],
    }


def main(argv: list[str]) -> int:
    scenario, seed, limit = argv[0], int(argv[1]), float(argv[2])
    planner = argv[3] if len(argv) > 3 else None
    stability = argv[4] if len(argv) > 4 else None
    result = run_peer(scenario, seed, limit, planner, stability)
    sys.stdout.write(json.dumps(result) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
