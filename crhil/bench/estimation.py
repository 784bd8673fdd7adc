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


# -- where the estimator may run: beside the cycle in a thread, or in a process ------------------

def _cycle_work(a: np.ndarray) -> float:
    """Stand-in for one control cycle's own compute (~0.1-0.2 ms of small numpy calls)."""
    total = 0.0
    for _ in range(40):
        total += float(np.dot(a, a) + np.max(np.abs(a)))
    return total


def _estimator_inputs(updates: int, seed: int):  # type: ignore[no-untyped-def]
    problem = bundled_problem("scenario2")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    start = model.solve(np.array(problem.start.tau), problem.start.lambda_guess)
    steps = simulate_motion(model, line_path(problem.start.tau, problem.goal.tau, updates), start.lam,
                            np.random.default_rng(seed))
    return model, start, steps


def _process_worker(conn: Any, updates: int, seed: int) -> None:
    model, start, steps = _estimator_inputs(updates, seed)
    est = ManifoldEstimator(model, lam=start.lam, tau=start.tau, dt_s=0.02)
    conn.send("ready")
    while True:
        k = conn.recv()
        if k is None:
            return
        step = steps[1 + k % updates]
        update = est.update(step.reading, step.commanded_delta_tau)
        conn.send((k, update.lam, update.tau))


def run_worker_placement_bench(*, seconds: float = 10.0, rate_hz: float = 500.0, every: int = 10,
                               seed: int = 0) -> dict[str, Any]:
    """Cycle lateness and compute at ``rate_hz`` on the wall clock with the EKF beside it.

    Variants, one after the other in one process: no estimator; the EKF in
    a worker thread at Python's default switch interval (5 ms) and at
    0.1 ms; the EKF in a child process fed through a pipe. Each cycle does
    a fixed stand-in of the cycle's own compute; every ``every`` cycles it
    hands the worker a sample. Returns per variant the wake-up lateness
    p50/p99/max and the cycle compute p99 [us], and the overrun rate.
    """
    import multiprocessing as mp
    import queue
    import sys
    import threading

    from crhil.clock import WallClock

    updates = 200
    clock = WallClock()
    period_ns = round(1e9 / rate_hz)
    a = np.linspace(0.0, 1.0, 9)

    def loop(submit: Any, collect: Any) -> dict[str, float]:
        n = int(seconds * rate_hz)
        late = np.empty(n)
        compute = np.empty(n)
        overruns = 0
        deadline = clock.now_ns() + period_ns
        for k in range(n):
            clock.sleep_until(deadline)
            t0 = time.perf_counter_ns()
            late[k] = (t0 - deadline) / 1e3
            _cycle_work(a)
            if submit is not None and k % every == 0:
                submit(k // every)
            if collect is not None:
                collect()
            compute[k] = (time.perf_counter_ns() - t0) / 1e3
            deadline += period_ns
            now = clock.now_ns()
            if now > deadline:
                overruns += 1
                deadline += ((now - deadline) // period_ns + 1) * period_ns
        return {"lateness_us_p50": float(np.percentile(late, 50)), "lateness_us_p99": float(np.percentile(late, 99)),
                "lateness_us_max": float(late.max()), "cycle_us_p99": float(np.percentile(compute, 99)),
                "overrun_rate": overruns / n}

    results: dict[str, Any] = {"rate_hz": rate_hz, "estimator_every": every, "seconds": seconds}
    results["none"] = loop(None, None)

    model, start, steps = _estimator_inputs(updates, seed)
    previous = sys.getswitchinterval()
    for label, switch_s in (("thread_switch_5ms", previous), ("thread_switch_0.1ms", 1e-4)):
        est = ManifoldEstimator(model, lam=start.lam, tau=start.tau, dt_s=every / rate_hz)
        inbox: queue.SimpleQueue[int | None] = queue.SimpleQueue()
        update_us: list[float] = []

        def work(est: Any = est, inbox: Any = inbox, update_us: list[float] = update_us) -> None:
            while (k := inbox.get()) is not None:
                step = steps[1 + k % updates]
                t0 = time.perf_counter_ns()
                est.update(step.reading, step.commanded_delta_tau)
                update_us.append((time.perf_counter_ns() - t0) / 1e3)

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        sys.setswitchinterval(switch_s)
        try:
            results[label] = loop(inbox.put, None)
        finally:
            sys.setswitchinterval(previous)
            inbox.put(None)
            thread.join(5.0)
        results[label]["estimator_update_us_median"] = float(np.median(update_us))

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_process_worker, args=(child, updates, seed), daemon=True)
    proc.start()
    try:
        parent.recv()  # the child has built its model

        def collect() -> None:
            while parent.poll(0):
                parent.recv()

        results["process"] = loop(parent.send, collect)
    finally:
        parent.send(None)
        proc.join(5.0)
    return results


if __name__ == "__main__":
    import json
    import sys

    sys.stdout.write(json.dumps(run_worker_placement_bench(), indent=1) + "\n")
