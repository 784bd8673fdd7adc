"""``crhil demo``: the embedded default. Plan the bundled bar problem (two
stable branches at one tau, joined by retracting beneath the bar) on the
manifold of energy minima, then execute the plan on the simulated rig
(emulated drives on a virtual CAN bus) and print the summary.

Scenario 1, the paper's, is not the default: its start is a saddle of the
energy (Morse index 1), which a real rod - and the emulator - rolls off.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from crhil.commands import refuse_bus_options_with_sim, seed_int
from crhil.errors import ConfigError, CrhilError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from crhil.bench.statics import BUNDLED_PROBLEMS
    from crhil.commands.execute import add_execute_arguments

    p = sub.add_parser("demo", help="plan the bar problem and execute it on the simulated rig (the embedded default)")
    p.add_argument("--problem", default="bar",
                   help=f"bundled problem ({', '.join(BUNDLED_PROBLEMS)}; default bar) or a TOML path")
    p.add_argument("--out", default="crhil-demo", help="folder for the plan and the run log")
    p.add_argument("--seed", type=seed_int, default=0, help="planner seed in [0, 2**32 - 1] (default 0)")
    add_execute_arguments(p)
    p.set_defaults(handler=run, sim=True)


def run(args: argparse.Namespace) -> int:
    from crhil import __version__
    from crhil.bench.statics import BUNDLED_PROBLEMS, bundled_problem
    from crhil.config import load_problem
    from crhil.model import StaticsModel
    from crhil.planning import config_from_mapping, plan
    from crhil.planning.result import PlanStatus
    from crhil.records.plan_file import write_plan

    refuse_bus_options_with_sim(args)
    problem = bundled_problem(args.problem) if args.problem in BUNDLED_PROBLEMS else load_problem(args.problem)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot make the output folder: {exc.strerror or exc}") from None
    plan_path = out / f"{problem.name}.mcap"
    from crhil.io_paths import check_output

    # Never replaced: a second demo into the same folder is refused before it plans.
    check_output(plan_path, "--out", [None if args.problem in BUNDLED_PROBLEMS else args.problem])
    if args.log is not None:
        check_output(args.log, "--log", [plan_path, None if args.problem in BUNDLED_PROBLEMS else args.problem],
                     make_parents=True)
    else:
        check_output(out / f"{problem.name}-run.mcap", "--out")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    config = config_from_mapping(problem.planner, problem.source)
    # A sampling planner can miss on a seed; the demo tries the next seed,
    # as an operator would (the node budget decides: the same on any machine).
    t0 = time.perf_counter()
    for seed in range(args.seed, args.seed + 5):
        sys.stderr.write(f"planning {problem.name} with {config.planner} (seed {seed}) ...\n")
        result = plan(model, problem.start, [problem.goal], config, rng=np.random.default_rng(seed),
                      seed=seed, clock=time.perf_counter)
        if result.success:
            break
        if result.status in (PlanStatus.INVALID_START, PlanStatus.INVALID_GOAL):
            raise ConfigError(f"{problem.source}: {result.message}")
        sys.stderr.write(f"  {result.status.value} after {len(result.tree)} nodes\n")
    elapsed = time.perf_counter() - t0
    if not result.success:
        raise CrhilError(f"planning {problem.name} ended {result.status.value} after {elapsed:.2f} s"
                         + (f": {result.message}" if result.message else ""))
    backbones = [model.shape(w.lam, w.tau).positions_m for w in result.path]
    write_plan(plan_path, result, robot=problem.robot.fingerprint(), problem=problem.as_dict(),
               backbones_m=backbones, crhil_version=__version__)
    sys.stderr.write(f"plan: {len(result.path)} waypoints, tip path {result.cost_mm:.1f} mm, "
                     f"{len(result.tree)} nodes, {elapsed:.2f} s -> {plan_path}\n")
    args.sim = True
    if args.log is None:
        args.log = str(out / f"{problem.name}-run.mcap")
    from crhil.commands.execute import execute_plan_file

    return execute_plan_file(plan_path, args)
