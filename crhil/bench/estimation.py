"""Estimator timing and accuracy on scenario 2 (for ``crhil bench loop``).

Not wired to the CLI here: ``crhil bench loop`` reports
``estimator_update_us_median`` from :func:`estimator_update_us_median`, or
the whole :func:`run_estimator_bench` report.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.bench.statics import bundled_problem
from crhil.estimation import GROUPS, EstimatorConfig, ManifoldEstimator, line_path, simulate_motion
from crhil.model import StaticsModel


@dataclass
class EstimatorBenchReport:
    values: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return self.values

    def as_text(self) -> str:
        v = self.values
        nis = "  ".join(f"{g} {v['nis_mean'][g]:.2f}/{v['nis_dof'][g]}" for g in GROUPS)
        return "\n".join([
            f"estimator on scenario 2, {v['updates']} updates along start -> goal "
            f"({v['n_steps']} RK4 steps, {'compiled C' if v['compiled'] else 'CasADi VM'})",
            f"one update (predict + correct):  median {v['estimator_update_us_median']:8.1f} us"
            f"   p99 {v['estimator_update_us_p99']:8.1f} us",
            f"  of which StaticsModel.measure: median {v['measure_us_median']:8.1f} us (one call per update)",
            f"  the rest (filter, gating):     median {v['overhead_us_median']:8.1f} us",
            f"mean NIS / dof: {nis}",
            f"max |lambda error|: moments {v['max_moment_error_nm']:.2e} N m, forces {v['max_force_error_n']:.2e} N;"
            f" max |tau1,2 error| {v['max_tension_error_n']:.2e} N",
            f"updates with every sensor group accepted: {v['accepted_fraction']:.3f}",
        ])


def run_estimator_bench(*, updates: int = 300, seed: int = 0) -> EstimatorBenchReport:
    """Time ``ManifoldEstimator.update`` along scenario 2's start -> goal line.

    The motion (truth by continuation, noisy readings) is simulated first;
    only the updates are timed, then the model's ``measure`` alone at the
    same states, so the filter's own cost is visible next to the model's.
    """
    problem = bundled_problem("scenario2")
    assert problem.start is not None and problem.goal is not None
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    config = EstimatorConfig()
    rng = np.random.default_rng(seed)
    start = model.solve(np.array(problem.start.tau), problem.start.lambda_guess)
    steps = simulate_motion(
        model, line_path(problem.start.tau, problem.goal.tau, updates), start.lam, rng, config=config
    )
    estimator = ManifoldEstimator(model, lam=start.lam, tau=start.tau, config=config)
    times = np.empty(updates)
    results = []
    for k, step in enumerate(steps[1:]):
        t0 = time.perf_counter()
        result = estimator.update(step.reading, step.commanded_delta_tau)
        times[k] = time.perf_counter() - t0
        results.append(result)
    measure_times = np.empty(updates)
    for k, result in enumerate(results):
        t0 = time.perf_counter()
        model.measure(result.lam, result.tau)
        measure_times[k] = time.perf_counter() - t0

    errors = np.array([r.x - np.concatenate([s.lam, s.tau]) for r, s in zip(results, steps[1:], strict=True)])
    nis_mean = {g: float(np.nanmean([r.group(g).nis for r in results])) for g in GROUPS}
    nis_dof = {g: int(np.median([r.group(g).dof for r in results])) for g in GROUPS}
    update_us = float(np.median(times) * 1e6)
    measure_us = float(np.median(measure_times) * 1e6)
    values: dict[str, Any] = {
        "updates": updates,
        "n_steps": model.layout.n_steps,
        "compiled": model.compiled,
        "estimator_update_us_median": update_us,
        "estimator_update_us_p99": float(np.percentile(times, 99) * 1e6),
        "measure_us_median": measure_us,
        # Difference of medians: pairing single samples would mix the noise of both.
        "overhead_us_median": update_us - measure_us,
        "nis_mean": nis_mean,
        "nis_dof": nis_dof,
        "max_moment_error_nm": float(np.abs(errors[:, 0:3]).max()),
        "max_force_error_n": float(np.abs(errors[:, 3:6]).max()),
        "max_tension_error_n": float(np.abs(errors[:, 6:8]).max()),
        "max_length_error_m": float(np.abs(errors[:, 8]).max()),
        "accepted_fraction": float(np.mean([len(r.accepted) == len(GROUPS) for r in results])),
    }
    return EstimatorBenchReport(values)


def estimator_update_us_median(*, updates: int = 300, seed: int = 0) -> float:
    """Median microseconds of one estimator update on scenario 2."""
    return float(run_estimator_bench(updates=updates, seed=seed).values["estimator_update_us_median"])


def run_from_args(args) -> EstimatorBenchReport:  # type: ignore[no-untyped-def]
    return run_estimator_bench(seed=getattr(args, "seed", 0))
