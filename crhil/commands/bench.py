"""``crhil bench WHAT``: benchmarks; each prints medians measured in one run.

``BENCHES`` maps a name to ``(module, function, help)``; the function takes
the parsed arguments and returns an object with ``as_json()`` and
``as_text()``. Extra options a bench needs are added in ``register``.
"""

from __future__ import annotations

import argparse
import importlib

from crhil.commands import print_json

BENCHES: dict[str, tuple[str, str, str]] = {
    "statics": ("crhil.bench.statics", "run_from_args", "solve and evaluation times, tip error vs the oracle"),
    "bus": ("crhil.bench.bus", "run_from_args", "worst-case CAN bus load of the control cycle"),
    "loop": ("crhil.bench.loop", "run_from_args", "control-cycle cost, wall-clock overruns, estimator and replan cost"),
    "planners": ("crhil.bench.planners", "run_from_args", "Table I: the three planners and OMPL on scenarios 1-2"),
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="benchmarks (medians, side by side in one run)")
    p.add_argument("what", choices=sorted(BENCHES), help="; ".join(f"{k}: {v[2]}" for k, v in BENCHES.items()))
    p.add_argument("--samples", type=int, default=2000, help="timed repetitions per case (statics)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=int, default=10, help="seeds per planner and scenario (planners)")
    p.add_argument("--no-oracle", action="store_true", help="statics: skip the slow adaptive reference")
    p.add_argument("--rate", type=float, default=None, help="bus: control rate [Hz] (default 500)")
    p.add_argument("--bitrate", type=int, default=None, help="bus: bit rate [bit/s] (default 1000000)")
    p.add_argument("--duration", type=float, default=60.0, help="loop: wall-clock run length [s]")
    p.add_argument("--no-ompl", action="store_true", help="planners: skip the OMPL peer")
    p.add_argument("--ompl-time-limit", type=float, default=60.0, metavar="S",
                   help="planners: OMPL's time limit per seed [s]")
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
