"""The ``crhil`` command line: one subcommand per user task.

Every fault a user can cause ends in one line on stderr and a documented
exit code (2: bad input; 3: a driver fault; 1: anything else crhil
detected), never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from crhil.errors import ConfigError, CrhilError

Handler = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"crhil: error: {message}\n")
        raise SystemExit(2)


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=None, sort_keys=False))


def _floats(values: Sequence[float]) -> list[float]:
    return [float(v) for v in values]


# --- statics ---------------------------------------------------------------
def cmd_statics(args: argparse.Namespace) -> int:
    from crhil.config import load_problem
    from crhil.model import StaticsModel

    problem = load_problem(args.problem)
    tau = np.array(args.tau, dtype=float)
    violation = problem.robot.tau_violation(tau)
    if violation:
        raise ConfigError(f"--tau: {violation}")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    guess = None if args.guess is None else np.array(args.guess, dtype=float)
    t0 = time.perf_counter()
    eq = model.solve(tau, guess)
    elapsed = time.perf_counter() - t0
    result = {
        "converged": bool(eq.converged),
        "status": eq.status,
        "lambda": _floats(eq.lam),
        "tau": _floats(eq.tau),
        "tip_position_m": _floats(eq.tip_position_m),
        "stable": bool(eq.stable),
        "collision_free": bool(eq.collision_free),
        "clearance_m": eq.clearance_m if problem.world.obstacles else None,
        "rcond": eq.rcond,
        "residual_n": eq.residual_n,
        "iterations": eq.iterations,
        "evaluations": eq.evaluations,
        "solve_time_s": elapsed,
        "compiled": model.compiled,
    }
    if eq.converged:
        result["tendon_excursions_m"] = _floats(model.shape(eq.lam, eq.tau).tendon_excursions_m)
    if args.json:
        _print_json(result)
        return 0
    if not eq.converged:
        print(f"not converged ({eq.status}) after {eq.iterations} iterations; "
              f"residual {eq.residual_n:.3g} N")
        return 0
    tip = eq.tip_position_m * 1e3
    print(f"converged in {eq.iterations} iterations ({elapsed * 1e6:.0f} us, "
          f"{'compiled' if model.compiled else 'CasADi VM'})")
    print("lambda   [N m, N]: " + " ".join(f"{v:+.6g}" for v in eq.lam))
    print(f"tip      [mm]    : {tip[0]:+.4f} {tip[1]:+.4f} {tip[2]:+.4f}")
    print(f"stable: {'yes' if eq.stable else 'no'} (rcond {eq.rcond:.3g}); "
          f"collision-free: {'yes' if eq.collision_free else 'NO'}")
    return 0


# --- bench -----------------------------------------------------------------
def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "statics":
        from crhil.bench.statics import run_statics_bench

        report = run_statics_bench(samples=args.samples, seed=args.seed, oracle=not args.no_oracle)
    else:
        raise ConfigError(f"bench {args.what}: not available in this build")
    if args.json:
        _print_json(report.as_json())
    else:
        print(report.as_text())
    return 0


def build_parser() -> argparse.ArgumentParser:
    from crhil import __version__

    parser = _Parser(prog="crhil", description="Hardware-in-the-loop control of tendon-driven continuum robots.")
    parser.add_argument("--version", action="version", version=f"crhil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("statics", help="solve the rod statics at one actuation")
    p.add_argument("problem", help="problem TOML (robot and obstacles)")
    p.add_argument("--tau", nargs=3, type=float, required=True, metavar=("T1", "T2", "L"),
                   help="actuation: tensions [N] and length [m]")
    p.add_argument("--guess", nargs=6, type=float, metavar="L", help="initial lambda (default Lambda(0) = 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=cmd_statics)

    p = sub.add_parser("bench", help="benchmarks")
    p.add_argument("what", choices=["statics"], help="what to measure")
    p.add_argument("--samples", type=int, default=2000, help="timed solves per case")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-oracle", action="store_true", help="skip the (slow) adaptive reference")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except CrhilError as exc:
        sys.stderr.write(f"crhil: error: {exc}\n")
        return exc.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("crhil: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
