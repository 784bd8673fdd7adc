"""``crhil bench statics``: solve and evaluation times, accuracy against the oracle."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import numpy as np

from crhil.config import load_problem, problem_from_dict
from crhil.model import StaticsModel, stability
from crhil.model import reference as ref

BUNDLED_PROBLEMS = ("scenario1", "scenario2", "bar", "passage", "branches", "excursion", "swing", "wall",
                    "cluttered")
# The contact discretisation before the field-boundary split, measured beside
# the default in the same run: 64 uniform RK4 steps.
UNIFORM_STEPS = 64


def bundled_problem(name: str):  # type: ignore[no-untyped-def]
    """A problem shipped with crhil (a copy of plans/NAME.toml)."""
    import tomllib

    text = resources.files("crhil.problems").joinpath(f"{name}.toml").read_text()
    return problem_from_dict(tomllib.loads(text), f"<bundled {name}.toml>")


def _median_us(fn, n: int) -> float:  # type: ignore[no-untyped-def]
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


@dataclass
class StaticsReport:
    values: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return self.values

    def as_text(self) -> str:
        v = self.values
        lines = [
            f"rod model: {v['n_steps']} RK4 steps, {'compiled C' if v['compiled'] else 'CasADi VM'}",
            f"free-space solve (Lambda(0) = 0, random tau):   median {v['free_solve_us_median']:8.1f} us"
            f"   ({v['free_iterations_median']:.0f} Newton iterations)",
            f"free-space solve (warm, a neighbour 1 N / 1 mm away): median {v['free_warm_solve_us_median']:8.1f} us"
            f"   ({v['free_warm_iterations_median']:.0f} iterations)",
            f"scenario 2 solve (warm: tangent prediction 1 N / 1 mm away, neighbour's Jacobian):\n                                                  median {v['scenario2_solve_us_median']:8.1f} us"
            f"   ({v['scenario2_iterations_median']:.0f} iterations)",
            f"scenario 2 solve (cold, Lambda(0) = 0):         median {v['scenario2_cold_solve_us_median']:8.1f} us"
            f"   ({v['scenario2_cold_iterations_median']:.0f} iterations)",
            f"residual + Jacobian evaluation, free space:     median {v['eval_free_us_median']:8.1f} us",
            f"residual + Jacobian evaluation, scenario 2:     median {v['eval_us_median']:8.1f} us",
            f"[F_lambda F_tau] evaluation, scenario 2:        median {v['eval_full_us_median']:8.1f} us",
            f"Morse index (energy Hessian + Riccati), scen. 2: median {v['stability_us_median']:8.1f} us",
            f"  ... with the lowest mode named:               median {v['stability_with_mode_us_median']:8.1f} us",
        ]
        b = v.get("before")
        if b is not None:
            lines.append(
                f"before / after, scenario 2 ({b['n_steps']} uniform steps / {v['n_steps']} steps, "
                f"boundary crossings split):"
            )
            lines.append(
                f"  warm solve {b['scenario2_solve_us_median']:8.1f} / {v['scenario2_solve_us_median']:.1f} us"
                f"   cold solve {b['scenario2_cold_solve_us_median']:8.1f} / {v['scenario2_cold_solve_us_median']:.1f} us"
                f"   residual + Jacobian {b['eval_us_median']:6.1f} / {v['eval_us_median']:.1f} us"
            )
        if v.get("suite_max_tip_error_um") is not None:
            line = (f"worst tip error vs the oracle over the suite ({v['suite_cases']} endpoints of "
                    f"{len(BUNDLED_PROBLEMS)} problems + 3 free): {v['suite_max_tip_error_um']:.3f} um")
            if b is not None and b.get("suite_max_tip_error_um") is not None:
                line += f" (before: {b['suite_max_tip_error_um']:.3f} um)"
            lines.append(line)
        if v.get("max_tip_error_um") is not None:
            lines.append(
                f"tip error vs adaptive DOP853 oracle (rtol 1e-10), {v['oracle_cases']} cases: "
                f"max {v['max_tip_error_um']:.3f} um"
            )
        lines.append(f"paper (Matlab ode45 + fsolve) / scipy adaptive shooting: {v.get('oracle_solve_s_median', float('nan')):.2f} s per solve here")
        return "\n".join(lines)


def _contact_timings(model2: StaticsModel, s2, rng: np.random.Generator, samples: int) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    """Warm and cold scenario 2 solves and one residual + Jacobian evaluation."""
    lo, hi = s2.robot.tau_lower, s2.robot.tau_upper
    # Warm solves: from an equilibrium 1 N / 1 mm away, predicted along the
    # tangent with the neighbour's Jacobian, as a planner's projection or a
    # continuation step does.
    base = []
    for ep in (s2.start, s2.goal):
        assert ep is not None
        eq = model2.solve(np.array(ep.tau), ep.lambda_guess)
        base.append((eq, model2.tangent_basis(eq.lam, eq.tau)))
    pairs = []
    while len(pairs) < samples:
        eq, phi = base[len(pairs) % 2]
        step = rng.normal(size=3)
        step = step / np.linalg.norm(step) * np.array([1.0, 1.0, 1e-3])
        tau = np.clip(eq.tau + step, lo, hi)
        pairs.append((eq.lam + phi[:6] @ (tau - eq.tau), tau, eq.jacobian_lambda))
    warm_iters: list[int] = []

    def warm_solve(i: int) -> None:
        lam, tau, jac = pairs[i]
        warm_iters.append(model2.solve(tau, lam, jacobian_guess=jac).iterations)

    warm_us = _median_us(warm_solve, samples)
    cold_iters: list[int] = []

    def cold_solve(i: int) -> None:
        cold_iters.append(model2.solve(base[i % 2][0].tau).iterations)

    cold_us = _median_us(cold_solve, max(samples // 4, 10))
    backend2 = model2._backend
    eq0 = base[0][0]
    eval_us = _median_us(lambda i: backend2.fj(eq0.lambda0, eq0.tau, model2.params), samples)
    return {
        "n_steps": model2.layout.n_steps,
        "scenario2_solve_us_median": warm_us,
        "scenario2_iterations_median": float(np.median(warm_iters)),
        "scenario2_cold_solve_us_median": cold_us,
        "scenario2_cold_iterations_median": float(np.median(cold_iters)),
        "eval_us_median": eval_us,
        "_base": base,
    }


def _suite_tip_errors(robot, free: StaticsModel, **model_options: Any) -> list[float]:  # type: ignore[no-untyped-def]
    """Tip error [um] against the oracle at three free-space actuations and at
    both endpoints of every bundled problem, on each problem's model."""
    cases: list[tuple[StaticsModel, np.ndarray, np.ndarray | None]] = []
    for tau in ([70.0, 0.0, 0.1], [-35.0, 50.0, 0.06], [10.0, -5.0, 0.025]):
        cases.append((free, np.array(tau), None))
    for name in BUNDLED_PROBLEMS:
        problem = bundled_problem(name)
        options = dict(model_options)
        if problem.n_steps is not None:
            options["n_steps"] = problem.n_steps
        model = StaticsModel(problem.robot, problem.world, **options)
        for ep in (problem.start, problem.goal):
            if ep is not None:
                cases.append((model, np.array(ep.tau), ep.lambda_guess))
    errors = []
    for model, tau, guess in cases:
        eq = model.solve(tau, guess)
        r = ref.refine(robot, model.world, eq.tau, eq.lam, eq.jacobian_lambda)
        errors.append(float(np.linalg.norm(eq.tip_position_m - r["tip_position_m"])) * 1e6
                      if eq.converged and r["converged"] else float("nan"))
    return errors


def run_statics_bench(*, samples: int = 2000, seed: int = 0, oracle: bool = True,
                      before: bool = True) -> StaticsReport:
    """Solve and evaluation times, the Morse index cost, and tip errors.

    With ``before`` the contact numbers are measured a second time, in the
    same run, on the discretisation the split replaced (``UNIFORM_STEPS``
    uniform steps), under ``values["before"]``.
    """
    rng = np.random.default_rng(seed)
    s2 = bundled_problem("scenario2")
    s1 = bundled_problem("scenario1")
    robot = s2.robot
    free = StaticsModel(robot, type(s2.world)())
    model2 = StaticsModel(robot, s2.world, n_steps=s2.n_steps)

    lo, hi = robot.tau_lower, robot.tau_upper
    taus = lo + (hi - lo) * rng.random((samples, 3))
    iters: list[int] = []

    def free_solve(i: int) -> None:
        iters.append(free.solve(taus[i]).iterations)

    free_us = _median_us(free_solve, samples)
    # The same from a neighbour's equilibrium 1 N / 1 mm away (its lambda and
    # Jacobian): Lambda(0) != 0, so the general quasi-Newton path, not the
    # closed form at rest (rod._fj_at_rest) the solve above takes.
    neighbours, rng_near = [], np.random.default_rng(seed + 1)  # keeps rng's stream for the rest
    for tau in taus:
        step = rng_near.normal(size=3)
        near = np.clip(tau + step / np.linalg.norm(step) * np.array([1.0, 1.0, 1e-3]), lo, hi)
        eq = free.solve(near)
        neighbours.append((eq.lam, eq.jacobian_lambda))
    free_warm_iters: list[int] = []

    def free_warm_solve(i: int) -> None:
        lam, jac = neighbours[i]
        free_warm_iters.append(free.solve(taus[i], lam, jacobian_guess=jac).iterations)

    free_warm_us = _median_us(free_warm_solve, samples)
    contact = _contact_timings(model2, s2, rng, samples)
    base = contact.pop("_base")

    # The Morse index (Riccati on the compiled Hessian) at both ends, as the
    # planner's energy check runs it per point; the lowest mode only on request.
    stability(model2, base[0][0])  # builds (and compiles) the energy Hessian once
    stability_us = _median_us(lambda i: stability(model2, base[i % 2][0]), samples)
    stability_mode_us = _median_us(lambda i: stability(model2, base[i % 2][0], with_mode=True),
                                   max(samples // 20, 10))

    eq0 = base[0][0]
    eval_full_us = _median_us(lambda i: model2.residual_jacobian(eq0.lam, eq0.tau), samples)
    backend0 = free._backend
    tau0 = np.array([20.0, -10.0, 0.08])
    eval_free_us = _median_us(lambda i: backend0.fj(np.zeros(6), tau0, free.params), samples)

    values: dict[str, Any] = {
        "n_steps": model2.layout.n_steps,
        "compiled": model2.compiled,
        "free_solve_us_median": free_us,
        "free_iterations_median": float(np.median(iters)),
        "free_warm_solve_us_median": free_warm_us,
        "free_warm_iterations_median": float(np.median(free_warm_iters)),
        **contact,
        "eval_free_us_median": eval_free_us,
        "eval_full_us_median": eval_full_us,
        "stability_us_median": stability_us,
        "stability_with_mode_us_median": stability_mode_us,
        "max_tip_error_um": None,
        "suite_max_tip_error_um": None,
    }
    if before:
        uniform = StaticsModel(robot, s2.world, n_steps=UNIFORM_STEPS, split_boundaries=False)
        old = _contact_timings(uniform, s2, np.random.default_rng(seed), samples)
        old.pop("_base")
        values["before"] = old
    if oracle:
        cases = []
        for tau in ([70.0, 0.0, 0.1], [-35.0, 50.0, 0.06], [10.0, -5.0, 0.025]):
            cases.append((free, np.array(tau), None))
        model1 = StaticsModel(robot, s1.world, n_steps=s1.n_steps)
        for ep in (s1.start, s1.goal):
            assert ep is not None
            cases.append((model1, np.array(ep.tau), ep.lambda_guess))
        for ep in (s2.start, s2.goal):
            assert ep is not None
            cases.append((model2, np.array(ep.tau), ep.lambda_guess))
        errors, oracle_times = [], []
        for model, tau, guess in cases:
            eq = model.solve(tau, guess)
            t0 = time.perf_counter()
            r = ref.solve(robot, model.world, tau, eq.lam)
            oracle_times.append(time.perf_counter() - t0)
            errors.append(float(np.linalg.norm(eq.tip_position_m - r["tip_position_m"])) * 1e6)
        values["max_tip_error_um"] = max(errors)
        values["tip_errors_um"] = errors
        values["oracle_cases"] = len(cases)
        values["oracle_solve_s_median"] = float(np.median(oracle_times))
        suite = _suite_tip_errors(robot, free)
        values["suite_tip_errors_um"] = suite
        values["suite_cases"] = len(suite)
        values["suite_max_tip_error_um"] = float(np.max(suite))
        if before:
            old_suite = _suite_tip_errors(robot, free, n_steps=UNIFORM_STEPS, split_boundaries=False)
            values["before"]["suite_tip_errors_um"] = old_suite
            values["before"]["suite_max_tip_error_um"] = float(np.max(old_suite))
    return StaticsReport(values)


def run_from_args(args) -> StaticsReport:  # type: ignore[no-untyped-def]
    return run_statics_bench(samples=args.samples, seed=args.seed, oracle=not args.no_oracle)


__all__ = ["BUNDLED_PROBLEMS", "bundled_problem", "load_problem", "run_statics_bench"]
