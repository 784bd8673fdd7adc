"""``crhil statics``: solve the rod statics at one actuation."""

from __future__ import annotations

import argparse
import time

import numpy as np

from crhil.commands import finite_float, float_in, floats, print_json
from crhil.errors import ConfigError
from crhil.input_limits import LAMBDA_GUESS_MAX


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("statics", help="solve the rod statics at one actuation")
    p.add_argument("problem", help="problem TOML (robot and obstacles)")
    p.add_argument("--tau", nargs=3, type=finite_float, required=True, metavar=("T1", "T2", "L"),
                   help="actuation: tensions [N] and length [m] (within the robot's limits)")
    p.add_argument("--guess", nargs=6, type=float_in(-LAMBDA_GUESS_MAX, LAMBDA_GUESS_MAX), metavar="L",
                   help=f"initial lambda [N m, N], each within +-{LAMBDA_GUESS_MAX:g} (default Lambda(0) = 0)")
    p.add_argument("--json", action="store_true",
                   help="print one strict JSON object (a non-finite number is null, named in 'non_finite')")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from crhil.config import load_problem
    from crhil.model import StaticsModel, stability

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
    st = stability(model, eq, with_mode=True) if eq.converged else None
    result = {
        "converged": bool(eq.converged),
        "status": eq.status,
        "lambda": floats(eq.lam),
        "tau": floats(eq.tau),
        "tip_position_m": floats(eq.tip_position_m),
        "stable": bool(eq.rank_stable and st is not None and st.morse_index == 0),
        "rank_stable": bool(eq.rank_stable),
        "morse_index": None if st is None else st.morse_index,
        "mode": "" if st is None else st.mode,
        "lowest_eigenvalue": None if st is None else st.lowest_eigenvalue,
        "at_field_boundary": None if st is None else st.at_field_boundary,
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
        result["tendon_excursions_m"] = floats(model.shape(eq.lam, eq.tau).tendon_excursions_m)
    if args.json:
        print_json(result)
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
    assert st is not None
    if st.morse_index == 0:
        verdict = f"yes: an energy minimum (lowest mode {st.mode})"
    else:
        verdict = f"NO: a saddle, Morse index {st.morse_index} ({st.mode})"
    print(f"stable: {verdict}")
    print(f"rank test (paper): {'full rank' if eq.rank_stable else 'rank deficient'} (rcond {eq.rcond:.3g}); "
          f"collision-free: {'yes' if eq.collision_free else 'NO'}")
    if st.at_field_boundary:
        print("note: a node lies on a field boundary d = b; its field curvature is taken as zero")
    return 0
