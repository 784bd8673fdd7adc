"""Estimator timing and accuracy on scenario 2 (for ``crhil bench loop``).

``python -m crhil.bench.estimation [--json]`` times the estimator update
before and after in one run: the lean path (``ManifoldEstimator``) and the
filterpy implementation it replaced (``FilterpyManifoldEstimator``), on the
same samples, rounds interleaved, with medians side by side and how far
their estimates differ. ``--placement`` runs
:func:`run_worker_placement_bench` instead. ``crhil bench loop`` reports
``estimator_update_us_median`` from :func:`estimator_update_us_median`.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.bench.statics import bundled_problem
from crhil.estimation import GROUPS, EstimatorConfig, ManifoldEstimator, line_path, simulate_motion
from crhil.estimation.kernel import new_kernel
from crhil.model import StaticsModel
from crhil.model.statics import backend_for


@dataclass
class EstimatorBenchReport:
    values: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return self.values

    def as_text(self) -> str:
        v = self.values
        nis = "  ".join(f"{g} {v['nis_mean'][g]:.2f}/{v['nis_dof'][g]}" for g in GROUPS)
        return "\n".join([
            f"estimator on scenario 2, {v['updates']} updates along start -> goal x {v['rounds']} rounds "
            f"({v['n_steps']} RK4 steps, {'compiled C' if v['compiled'] else 'CasADi VM'})",
            "one update (predict + correct)     lean (now)    filterpy (before)",
            f"  median wall                    {v['estimator_update_us_median']:8.1f} us  "
            f"{v['reference_update_us_median']:8.1f} us   ({v['update_speedup']:.2f}x)",
            f"  p99 wall                       {v['estimator_update_us_p99']:8.1f} us  "
            f"{v['reference_update_us_p99']:8.1f} us",
            f"  median CPU time of the thread  {v['estimator_update_cpu_us_median']:8.1f} us  "
            f"{v['reference_update_cpu_us_median']:8.1f} us",
            f"  of which the model's measure   {v['measure_us_median']:8.1f} us  "
            f"{v['reference_measure_us_median']:8.1f} us   ("
            f"{'lean: from its kernel, timed alone; ' if v['model_called_from_kernel'] else ''}"
            f"StaticsModel.measure alone {v['measure_alone_us_median']:.1f} us)",
            f"  the rest (filter, gating)      {v['overhead_us_median']:8.1f} us  "
            f"{v['reference_overhead_us_median']:8.1f} us   ({v['overhead_speedup']:.2f}x)",
            f"lean vs filterpy on the same samples: max |dx| {v['max_x_difference_sigmas']:.1e} sigma, "
            f"max |dP| {v['max_covariance_difference']:.1e} sigma_i sigma_j, same decisions: {v['same_decisions']}",
            f"mean NIS / dof: {nis}",
            f"max |lambda error|: moments {v['max_moment_error_nm']:.2e} N m, forces {v['max_force_error_n']:.2e} N;"
            f" max |tau1,2 error| {v['max_tension_error_n']:.2e} N",
            f"updates with every sensor group accepted: {v['accepted_fraction']:.3f}",
            f"the run's estimator (EKF + world filter, {v['joint_world_corrections']} world corrections a round): median "
            f"{v['joint_update_us_median']:.1f} us per update; EKF-only updates {v['joint_ekf_update_us_median']:.1f} us,"
            f" world corrections {v['joint_world_update_us_median']:.0f} us (p99 {v['joint_world_update_us_p99']:.0f} us)",
        ])


class _TimedMeasure:
    """The statics model, with the wall time of each ``measure`` call kept (the update's one model call)."""

    def __init__(self, model: StaticsModel) -> None:
        self._model = model
        self.times_ns: list[int] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._model, name)

    def measure(self, lam: np.ndarray, tau: np.ndarray) -> Any:
        t0 = time.perf_counter_ns()
        out = self._model.measure(lam, tau)
        self.times_ns.append(time.perf_counter_ns() - t0)
        return out


def _timed_run(cls: Any, model: StaticsModel, start: Any, steps: list[Any], config: EstimatorConfig,
               times: dict[str, np.ndarray], *, wrap: bool = True) -> list[Any]:
    """One pass of ``cls`` over ``steps``: per update the wall time, the thread's CPU time and the wall
    time of its ``measure`` call [ns] into ``times["wall"]``, ``["cpu"]``, ``["measure"]``.

    ``wrap`` False: the bare model, which the estimator's kernel calls from C (not timed here:
    ``times["measure"]`` stays as it is)."""
    timed = _TimedMeasure(model)
    estimator = cls(timed if wrap else model, lam=start.lam, tau=start.tau, config=config)
    results = []
    for k, step in enumerate(steps[1:]):
        calls = len(timed.times_ns)
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        result = estimator.update(step.reading, step.commanded_delta_tau)
        times["wall"][k] = time.perf_counter_ns() - t0
        times["cpu"][k] = time.thread_time_ns() - c0
        if wrap:
            times["measure"][k] = sum(timed.times_ns[calls:])
        results.append(result)
    return results


def _decisions(result: Any) -> tuple[Any, ...]:
    return (tuple((g.status, g.excluded) for g in result.groups), result.flagged, result.relocalized)


def run_estimator_bench(*, updates: int = 300, seed: int = 0, rounds: int = 5) -> EstimatorBenchReport:
    """Time ``ManifoldEstimator.update`` along scenario 2's start -> goal line, beside the filterpy reference.

    The motion (truth by continuation, noisy readings) is simulated first;
    only the updates are timed. Each round runs the lean path and the
    filterpy reference over the same samples, in alternating order (the
    machine's load falls on both alike). The reference's one ``measure``
    call per update is timed inside it, so the model's cost and the
    filter's (the rest of the same update) are told apart. The lean path
    calls the model's compiled measure from its C kernel
    (``crhil.estimation.kernel``), where no Python wrapper sees it: its
    model time is that same call timed alone at each update's state, and
    "the rest" is the update's time less it (per update, the same round).
    ``StaticsModel.measure`` alone, back to back at the same states, is
    the Python call's floor (warm caches). Medians over every update of
    every round.
    """
    from crhil.estimation.reference import FilterpyManifoldEstimator

    problem = bundled_problem("scenario2")
    assert problem.start is not None and problem.goal is not None
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    config = EstimatorConfig()
    rng = np.random.default_rng(seed)
    start = model.solve(np.array(problem.start.tau), problem.start.lambda_guess)
    steps = simulate_motion(
        model, line_path(problem.start.tau, problem.goal.tau, updates), start.lam, rng, config=config
    )
    variants = {"lean": ManifoldEstimator, "reference": FilterpyManifoldEstimator}
    # The lean path calls the model's compiled measure from its C kernel (no Python call to
    # time inside the update): it runs on the bare model, as in the supervisor, and its
    # model time is that same C call's, timed alone at the same states below.
    kernel = new_kernel() if model.compiled else None
    address = backend_for(model.layout).entry_address("measure") if kernel is not None else None
    fused = kernel is not None and address is not None
    times = {name: {kind: np.empty((rounds, updates)) for kind in ("wall", "cpu", "measure")} for name in variants}
    last: dict[str, list[Any]] = {}
    for r in range(rounds):
        for name in (variants if r % 2 == 0 else reversed(list(variants))):
            last[name] = _timed_run(variants[name], model, start, steps, config,
                                    {kind: t[r] for kind, t in times[name].items()},
                                    wrap=not (fused and name == "lean"))
    results, reference = last["lean"], last["reference"]
    # The model's measure alone, back to back at the same states (warm caches: a floor):
    # through StaticsModel.measure, and (fused) through the kernel as the lean update calls it.
    measure_alone = np.empty((rounds, updates))
    for r in range(rounds):
        for k, result in enumerate(results):
            t0 = time.perf_counter_ns()
            model.measure(result.lam, result.tau)
            measure_alone[r, k] = time.perf_counter_ns() - t0
            if fused:
                assert kernel is not None and address is not None
                if r == 0 and k == 0:
                    kernel.use_model(address, model.params)
                t0 = time.perf_counter_ns()
                kernel.measure(result.lam, result.tau)
                times["lean"]["measure"][r, k] = time.perf_counter_ns() - t0

    # The run's estimator: the same EKF with the world filter beside it (a world correction
    # every fifth update at 50 Hz, as in the supervisor), on the same samples, ``rounds`` times.
    from crhil.estimation.joint import JointEstimator

    joint_wall = np.empty((rounds, updates))
    corrected = np.zeros((rounds, updates), dtype=bool)
    for r in range(rounds):
        joint = JointEstimator(model, ManifoldEstimator(model, lam=start.lam, tau=start.tau, config=config,
                                                        dt_s=0.02))
        for k, step in enumerate(steps[1:]):
            before = joint.world_estimate.updates if joint.world_estimate is not None else 0
            t0 = time.perf_counter_ns()
            joint.update(step.reading, step.commanded_delta_tau)
            joint_wall[r, k] = time.perf_counter_ns() - t0
            corrected[r, k] = (joint.world_estimate.updates if joint.world_estimate is not None else 0) > before

    errors = np.array([r.x - np.concatenate([s.lam, s.tau]) for r, s in zip(results, steps[1:], strict=True)])
    sigma = [np.sqrt(np.diag(b.covariance)) for b in reference]
    nis_mean = {g: float(np.nanmean([r.group(g).nis for r in results])) for g in GROUPS}
    nis_dof = {g: int(np.median([r.group(g).dof for r in results])) for g in GROUPS}

    def median_us(values: np.ndarray) -> float:
        return float(np.median(values) / 1e3)

    lean, ref = times["lean"], times["reference"]
    values: dict[str, Any] = {
        "updates": updates,
        "rounds": rounds,
        "n_steps": model.layout.n_steps,
        "compiled": model.compiled,
        "model_called_from_kernel": fused,
        "estimator_update_us_median": median_us(lean["wall"]),
        "estimator_update_us_p99": float(np.percentile(lean["wall"], 99) / 1e3),
        "estimator_update_cpu_us_median": median_us(lean["cpu"]),
        "reference_update_us_median": median_us(ref["wall"]),
        "reference_update_us_p99": float(np.percentile(ref["wall"], 99) / 1e3),
        "reference_update_cpu_us_median": median_us(ref["cpu"]),
        "update_speedup": median_us(ref["wall"]) / median_us(lean["wall"]),
        # The update's own measure call, and the rest of the same update (paired within each update).
        "measure_us_median": median_us(lean["measure"]),
        "reference_measure_us_median": median_us(ref["measure"]),
        "overhead_us_median": median_us(lean["wall"] - lean["measure"]),
        "reference_overhead_us_median": median_us(ref["wall"] - ref["measure"]),
        "measure_alone_us_median": median_us(measure_alone),
        "overhead_speedup": median_us(ref["wall"] - ref["measure"]) / median_us(lean["wall"] - lean["measure"]),
        "max_x_difference_sigmas": float(max(np.max(np.abs(a.x - b.x) / sd)
                                             for a, b, sd in zip(results, reference, sigma, strict=True))),
        "max_covariance_difference": float(max(np.max(np.abs(a.covariance - b.covariance) / np.outer(sd, sd))
                                               for a, b, sd in zip(results, reference, sigma, strict=True))),
        "same_decisions": all(_decisions(a) == _decisions(b) for a, b in zip(results, reference, strict=True)),
        "nis_mean": nis_mean,
        "nis_dof": nis_dof,
        "max_moment_error_nm": float(np.abs(errors[:, 0:3]).max()),
        "max_force_error_n": float(np.abs(errors[:, 3:6]).max()),
        "max_tension_error_n": float(np.abs(errors[:, 6:8]).max()),
        "max_length_error_m": float(np.abs(errors[:, 8]).max()),
        "accepted_fraction": float(np.mean([len(r.accepted) == len(GROUPS) for r in results])),
        "joint_update_us_median": median_us(joint_wall),
        "joint_ekf_update_us_median": median_us(joint_wall[~corrected]),
        "joint_world_update_us_median": median_us(joint_wall[corrected]),
        "joint_world_update_us_p99": float(np.percentile(joint_wall[corrected], 99) / 1e3),
        "joint_world_corrections": int(corrected[0].sum()),
    }
    return EstimatorBenchReport(values)


def estimator_update_us_median(*, updates: int = 300, seed: int = 0) -> float:
    """Median microseconds of one estimator update on scenario 2 (the lean path)."""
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


def main(argv: list[str] | None = None) -> int:
    """``python -m crhil.bench.estimation``: the update bench, before and after (or ``--placement``)."""
    import json
    import sys

    parser = argparse.ArgumentParser(prog="python -m crhil.bench.estimation", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--placement", action="store_true",
                        help="the cycle's lateness with the EKF in a thread or a process instead (JSON)")
    parser.add_argument("--updates", type=int, default=300, help="updates per round (default 300)")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of each variant (default 5)")
    args = parser.parse_args(argv)
    if args.updates < 1 or args.rounds < 1:
        parser.error("--updates and --rounds must be positive")
    if args.placement:
        sys.stdout.write(json.dumps(run_worker_placement_bench(), indent=1) + "\n")
        return 0
    report = run_estimator_bench(updates=args.updates, rounds=args.rounds)
    sys.stdout.write((json.dumps(report.as_json(), indent=1) if args.json else report.as_text()) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
