"""``crhil bench WHAT``: benchmarks; each prints medians measured in one run.

``BENCHES`` maps a name to ``(module, function, help)``; the function takes
the parsed arguments and returns an object with ``as_json()`` and
``as_text()``. Extra options a bench needs are added in ``register``.
"""

from __future__ import annotations

import argparse
import importlib

from crhil.commands import float_in, int_in, print_json, seed_int

BENCHES: dict[str, tuple[str, str, str]] = {
    "statics": ("crhil.bench.statics", "run_from_args", "solve and evaluation times, tip error vs the oracle"),
    "bus": ("crhil.bench.bus", "run_from_args", "worst-case CAN bus load of the control cycle"),
    "loop": ("crhil.bench.loop", "run_from_args", "control-cycle cost, wall-clock overruns, estimator and replan cost"),
    "planners": ("crhil.bench.planners", "run_from_args",
                 "every planner and OMPL's best on the bundled problems; Table I, the paper's settings beside ours"),
    "compile": ("crhil.bench.compile", "run_from_args",
                "cold-cache time to a first solve and the generated code's size, per obstacle count"),
    "closed-loop": ("crhil.bench.closed_loop", "run_from_args",
                    "open vs closed loop in seeded perturbed true worlds: within tolerance, replans, false "
                    "successes, NEES consistency, failed ramps"),
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="benchmarks (medians, side by side in one run)")
    p.add_argument("what", choices=sorted(BENCHES), help="; ".join(f"{k}: {v[2]}" for k, v in BENCHES.items()))
    p.add_argument("--samples", type=int_in(1, 1_000_000), default=2000,
                   help="timed repetitions per case, in [1, 1e6] (statics)")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed in [0, 2**32 - 1] (default 0)")
    p.add_argument("--seeds", type=int_in(1, 1000), default=10,
                   help="seeds per planner and scenario, in [1, 1000] (planners)")
    p.add_argument("--no-oracle", action="store_true", help="statics: skip the slow adaptive reference")
    p.add_argument("--rate", type=float_in(1.0, 100_000.0, unit="Hz"), default=None,
                   help="bus: control rate [Hz], in [1, 1e5] (default 500)")
    p.add_argument("--tracker-rate", type=float_in(0.0, 100_000.0, unit="Hz"), default=None,
                   help="bus: a tip tracker's TipPosition rate [Hz] (default none)")
    p.add_argument("--bitrate", type=int_in(10_000, 8_000_000), default=None,
                   help="bus: bit rate [bit/s], in [1e4, 8e6] (default 1000000)")
    p.add_argument("--duration", type=float_in(0.0, 86_400.0, low_open=True, unit="s"), default=60.0,
                   help="loop: wall-clock run length [s], in (0, 86400]")
    p.add_argument("--fast-only", action="store_true",
                   help="loop: only the --sim --fast run's per-cycle compute (no wall-clock runs, estimator or replans)")
    p.add_argument("--problems", metavar="LIST",
                   help="planners, closed-loop: comma-separated bundled problems and problem files (PATH.toml; "
                        "planners' default every bundled problem: scenario1,scenario2,bar,passage,branches,excursion,"
                        "swing,wall,cluttered; closed-loop's scenario2,bar,branches,excursion)")
    p.add_argument("--worlds", type=int_in(1, 10_000), default=10,
                   help="closed-loop: seeded perturbed true worlds per problem, in [1, 1e4] (default 10)")
    p.add_argument("--tip-tracker", type=float_in(0.001, 5.0, unit="mm"), default=None, metavar="NOISE_MM",
                   help="closed-loop: a third mode, the closed loop with an emulated tip tracker of this noise "
                        "[mm, 1 sigma per axis] at 40 Hz, its registration off by a drawn offset "
                        "(see --registration-mm)")
    p.add_argument("--registration-mm", type=float_in(0.0, 10.0, unit="mm"), default=0.5, metavar="MM",
                   help="closed-loop with --tip-tracker: the registration's sigma per axis [mm] (default 0.5, a "
                        "paired-point registration's typical target error); each world draws its offset from it")
    p.add_argument("--planners", metavar="LIST", help="planners: comma-separated planner names (default all)")
    p.add_argument("--no-table-i", action="store_true", help="planners: skip Table I (the paper's settings)")
    p.add_argument("--max-nodes", type=int_in(2, 100_000), default=300,
                   help="planners: node budget of each run, in [2, 1e5] (default 300, the paper's)")
    p.add_argument("--paper-settings", action="store_true",
                   help="planners: the suite's rows with each planner's paper settings (as crhil plan --paper-settings)")
    p.add_argument("--first-path", action="store_true",
                   help="planners: stop each run at its first path (reach and time to it, cheaply; the same "
                        "first path as the full run)")
    p.add_argument("--ompl-planners", metavar="LIST",
                   help="planners: comma-separated OMPL planners on AtlasStateSpace, or 'all' (RRTConnect, RRT, "
                        "RRTstar, PRM, PRMstar, KPIECE1, BKPIECE1, LBKPIECE1, BITstar, AORRTC, FMT, BFMT); the best "
                        "per problem is flagged (default: each problem's best one or two measured, ompl_peer.OMPL_BEST)")
    p.add_argument("--no-ompl", action="store_true", help="planners: skip the OMPL peer (our rows alone)")
    p.add_argument("--ompl-only", action="store_true",
                   help="planners: OMPL's rows alone (none of our planners, no Table I)")
    p.add_argument("--ompl-time-limit", type=float_in(0.0, 86_400.0, low_open=True, unit="s"), default=10.0,
                   metavar="S", help="planners: OMPL's CPU time limit per seed [s], in (0, 86400] (default 10); "
                                     "each run stops at its first path or this")
    p.add_argument("--jobs", type=int_in(1, 64), default=None,
                   help="planners: OMPL runs at once, in [1, 64] (default 1); each reports its own CPU time, "
                        "wall times grow when jobs exceed the free cores; closed-loop: crhil execute runs at once "
                        "(default 2; outcomes do not depend on it)")
    p.add_argument("--obstacles", metavar="LIST",
                   help="compile: comma-separated obstacle counts in [0, 16] (default 0,1,3,8,16)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    module, function, _ = BENCHES[args.what]
    report = getattr(importlib.import_module(module), function)(args)
    if args.json:
        print_json(report.as_json())
    else:
        print(report.as_text())  # noqa: T201
    return 0
