"""The OMPL peer: AtlasStateSpace + one of OMPL's planners on crhil's compiled residual and validity check.

Run one seed per process (``python -m crhil.bench.ompl_peer PROBLEM SEED
TIME_LIMIT_S [PLANNER [STABILITY]]``): OMPL 2.0.1's ``RNG.setSeed`` works
only before its first random number in a process. Prints one JSON object.
``PLANNER`` is a key of ``OMPL_PLANNERS`` (default ``OMPL_BEST``);
``STABILITY`` is ``energy`` or ``rank`` (default: the problem's
``[planner] stability``, else energy).

The ambient coordinates are z = sqrt(M) x, so OMPL's Euclidean distances
are crhil's metric M; the constraint is F(z / sqrt(M)) with the Jacobian
[F_lambda F_tau] diag(1/sqrt(M)), both from ``StaticsModel.residual_jacobian``.
A state is valid when its tau is within the robot's limits and Newton at
its tau, started from its lambda, converges to an equilibrium that passes
crhil's own ``Check`` (energy: a minimum of the energy; rank: the paper's
full rank), collision-free. Charts use
crhil's R and epsilon; OMPL's delta (its interpolation step) is 0.5, the
largest this binding accepts for our extent. Cost is the tip path length
along OMPL's solution path, as for crhil's planners.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import numpy as np

# OMPL planners tried on AtlasStateSpace (all take the same space information).
# OMPL 2.0.1's Python bindings have no BiTRRT (nor TRRT); BKPIECE1 is their other two-tree planner.
OMPL_PLANNERS = ("RRTstar", "RRTConnect", "BKPIECE1", "PRM", "BITstar")
# The best of them where measured (plans/README.md): the only one that planned scenario 1 in 10 s.
OMPL_BEST = "PRM"


def available() -> bool:
    try:
        import ompl  # noqa: F401
    except ImportError:
        return False
    return True


def run_peer(scenario: str, seed: int, time_limit_s: float, planner_name: str = OMPL_BEST,
             stability: str | None = None) -> dict[str, Any]:
    from ompl import util as ou

    ou.RNG.setSeed(seed + 1)  # before any other OMPL call: see the module docstring
    ou.setLogLevel(ou.LOG_WARN) if hasattr(ou, "setLogLevel") else None
    from ompl import base as ob
    from ompl import geometric as og

    from crhil.bench.statics import bundled_problem
    from crhil.model import Check, StabilityMode, StaticsModel
    from crhil.planning import config_from_mapping

    problem = bundled_problem(scenario)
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

    ambient = ob.RealVectorStateSpace(9)
    bounds = ob.RealVectorBounds(9)
    from crhil.planning.baselines import lambda_box

    lam_lo, lam_hi = lambda_box(model, np.asarray(config.lambda_margin))
    lo = np.concatenate([lam_lo, problem.robot.tau_lower]) * scale
    hi = np.concatenate([lam_hi, problem.robot.tau_upper]) * scale
    for i in range(9):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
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
    start_eq = model.solve(np.array(problem.start.tau), problem.start.lambda_guess)
    goal_eq = model.solve(np.array(problem.goal.tau), problem.goal.lambda_guess)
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
    space.setRho(config.chart_radius)
    space.setEpsilon(config.chart_epsilon)
    space.setDelta(0.5)
    setup.setup()
    # Stop at the first exact solution: compared with crhil's time to its first path.
    objective = setup.getProblemDefinition().getOptimizationObjective()
    if objective is not None and hasattr(objective, "setCostThreshold"):
        objective.setCostThreshold(ob.Cost(float("inf")))
    t0, cpu0 = time.perf_counter(), time.process_time()
    setup.solve(time_limit_s)  # OMPL's limit is wall time: on a busy machine it gets less CPU within it
    elapsed, cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
    success = bool(setup.haveExactSolutionPath())
    cost_mm = None
    states = 0
    if success:
        path = setup.getSolutionPath()
        path.interpolate()
        states = path.getStateCount()
        tips = []
        lam = start_eq.lam
        for k in range(states):
            s = path.getState(k)
            x = np.array([s[i] for i in range(9)]) / scale
            eq = model.solve(x[6:], x[:6])
            tips.append(eq.tip_position_m)
        cost_mm = float(np.sum(np.linalg.norm(np.diff(np.array(tips), axis=0), axis=1)) * 1e3)
        del lam
    data = ob.PlannerData(info) if hasattr(ob, "PlannerData") else None
    nodes = None
    if data is not None:
        planner.getPlannerData(data)
        nodes = int(data.numVertices())
    return {
        "scenario": scenario, "seed": seed, "planner": planner_name, "stability": config.stability,
        "success": success, "time_s": elapsed, "cpu_s": cpu_s, "cost_mm": cost_mm,
        "nodes": nodes, "path_states": states, "charts": int(space.getChartCount()),
        "validity_checks": counters["valid"], "constraint_evaluations": counters["function"] + counters["jacobian"],
    }


def main(argv: list[str]) -> int:
    scenario, seed, limit = argv[0], int(argv[1]), float(argv[2])
    planner = argv[3] if len(argv) > 3 else OMPL_BEST
    stability = argv[4] if len(argv) > 4 else None
    result = run_peer(scenario, seed, limit, planner, stability)
    sys.stdout.write(json.dumps(result) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
