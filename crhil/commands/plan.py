"""``crhil plan``: plan a path through contact and write it to a plan file.

Exit codes: 0 a path was found; 1 planning ended without one (the file is
still written, with the tree); 2 bad input, including a start or goal that
does not converge, is unstable or collides (nothing is written). In the
default energy mode a start or goal that is a saddle of the energy is
unstable: one line names it, its Morse index and its lowest mode.

The node budget (``--max-nodes``) decides the outcome: the same problem and
seed give the same plan file on any machine, however fast. ``--time-limit``
is an optional wall-time cap on top; when it ends the run, the outcome
depends on the machine and says so (status ``timeout`` without a path,
``deadline_hit`` in the statistics and the summary either way). The plan
file records no wall-clock time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from crhil.commands import float_in, int_in, print_json, seed_int
from crhil.input_limits import PLANNER_MAX_NODES


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from crhil.planning.registry import DEFAULT_PLANNER, REGISTRY

    p = sub.add_parser("plan", help="plan a path on the stable-equilibrium manifold (AtlasRRT* or a baseline)")
    p.add_argument("problem", help="problem TOML (robot, obstacles, start, goal, [planner])")
    p.add_argument("-o", "--output", required=True, help="plan file to write (MCAP)")
    p.add_argument("--planner", choices=tuple(REGISTRY),
                   help=f"default: the problem's, else {DEFAULT_PLANNER}; "
                        + "; ".join(f"{name}: {spec.summary}" for name, spec in REGISTRY.items()))
    p.add_argument("--paper-settings", action="store_true",
                   help="the paper's settings for the planner (R = 10, epsilon = 5, beta = 5, the delta beta R "
                        "extension over the whole tension range; the baselines' extensions 7 and 20), over the "
                        "problem's [planner] table; --max-nodes and --stability still apply")
    p.add_argument("--stability", choices=("energy", "rank"),
                   help="energy: every configuration a minimum of the energy (default); "
                        "rank: the paper's full-rank test (Table I)")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed in [0, 2**32 - 1] (default 0)")
    p.add_argument("--max-nodes", type=int_in(2, PLANNER_MAX_NODES),
                   help=f"tree size at which to stop, in [2, {PLANNER_MAX_NODES}] (default 300)")
    p.add_argument("--time-limit", type=float_in(0.0, 1e6, low_open=True), metavar="S",
                   help="wall-time cap [s], in (0, 1e6] (default none: the node budget decides, the same on "
                        "any machine; a cap that ends the run is reported as deadline_hit)")
    p.add_argument("--calibration", metavar="FILE",
                   help="plan for the robot a calibration identified (crhil calibrate): its bending stiffness "
                        "and tendon offset replace the problem's")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)


def progress_line(label: str):  # type: ignore[no-untyped-def]
    """A ``plan(progress=...)`` callback redrawing one stderr line: nodes, charts, best cost, elapsed time."""

    def show(p) -> None:  # type: ignore[no-untyped-def]
        best = "no path yet" if p.best_cost_mm != p.best_cost_mm else f"best {p.best_cost_mm:.1f} mm"
        sys.stderr.write(f"\r{label}: {p.nodes} nodes, {p.charts} charts, {best}, {p.elapsed_s:.1f} s\x1b[K")
        sys.stderr.flush()

    return show


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from crhil.config import load_problem
    from crhil.errors import ConfigError
    from crhil.io_paths import check_output
    from crhil.model import StaticsModel
    from crhil.planning import PlanProgress, PlanStatus, config_from_mapping, plan
    from crhil.records.plan_file import write_plan

    out = check_output(Path(args.output), "-o", [args.problem, args.calibration])
    problem = load_problem(args.problem)
    if args.calibration:
        from dataclasses import replace

        from calibration import load_calibration

        calibration = load_calibration(args.calibration, problem.robot)
        problem = replace(problem, robot=calibration.corrected_robot(problem.robot))
    if problem.start is None or problem.goal is None:
        raise ConfigError(f"{problem.source}: a plan needs both [start] and [goal]")
    config = config_from_mapping(problem.planner, problem.source, paper=args.paper_settings, planner=args.planner,
                                 max_nodes=args.max_nodes, time_limit_s=args.time_limit,
                                 stability=args.stability)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    line = None if args.json or not sys.stderr.isatty() else progress_line(config.planner)
    result = plan(model, problem.start, [problem.goal], config, rng=np.random.default_rng(args.seed),
                  seed=args.seed, clock=time.perf_counter, progress=line)
    if line is not None:
        # The last redraw shows where planning ended: a fast plan may finish
        # before the first periodic update after its start.
        st = result.stats
        line(PlanProgress(st.nodes, st.charts, result.cost_mm if result.success else math.nan, st.time_s))
        sys.stderr.write("\n")
    if result.status in (PlanStatus.INVALID_START, PlanStatus.INVALID_GOAL):
        raise ConfigError(f"{problem.source}: {result.message}")
    backbones = [model.shape(w.lam, w.tau).positions_m for w in result.path]
    write_plan(out, result, robot=problem.robot.fingerprint(), problem=problem.as_dict(), backbones_m=backbones)
    s = result.stats
    summary = {
        "success": result.success,
        "status": result.status.value,
        "planner": result.planner,
        "stability": config.stability,
        "paper_settings": bool(args.paper_settings),
        "seed": args.seed,
        "samples_to_first_path": s.samples_to_first_path,
        "cost_mm": None if not result.success else result.cost_mm,
        "time_s": s.time_s,
        "time_to_first_path_s": s.time_to_first_path_s,
        "nodes": s.nodes,
        "charts": s.charts,
        "path_charts": len(result.path_chart_ids()),
        "waypoints": len(result.path),
        "projections": s.projections,
        "tangent_evaluations": s.tangent_evaluations,
        "samples": s.samples,
        "deadline_hit": s.deadline_hit,
        "output": str(out),
    }
    capped = (f" (stopped by the {config.time_limit_s:g} s wall-time cap: another machine may plan differently)"
              if s.deadline_hit else "")
    if args.json:
        print_json(summary)
    elif result.success:
        print(f"{result.planner}: path of {len(result.path)} configurations, {result.cost_mm:.1f} mm of tip travel, "  # noqa: T201
              f"first found after {s.samples_to_first_path} nodes; {s.nodes} nodes, {s.charts} charts, "
              f"{s.projections} solves in {s.time_s:.2f} s{capped} -> {out}")
    else:
        print(f"{result.planner}: no path ({result.status.value}) after {s.nodes} nodes and {s.samples} samples "  # noqa: T201
              f"in {s.time_s:.2f} s{capped}; tree written to {out}")
    return 0 if result.success else 1
