"""``crhil bench loop``: control-cycle cost, wall-clock overruns, estimator and replan cost.

Runs, in one process and one go:
1. a ``--sim --fast`` execution of scenario 2 (start to goal and back,
   with the EKF): per-cycle compute p50/p99 at the default control rate,
   on the wall (``cycle_us_*``) and as the cycle thread's CPU time
   (``cycle_cpu_us_*``: its own work, without the time the scheduler gave
   other processes, which dominates the wall figure's tail on a shared
   machine); ``--fast-only`` stops here (seconds, not minutes);
2. a real-time two-process ``--sim`` execution (the emulator in its own
   process, ``crhil sim``, over udp_multicast on loopback) going back and
   forth for ``--duration`` seconds (default 60): overrun rate, period
   jitter and the worst period;
3. the same run beside one busy-looping process (``*_loaded`` keys): what
   a machine with one other job does to the deadline;
4. the estimator benchmark (median update on scenario 2);
5. local replans from perturbed estimates onto scenario 2's path (median).

The period figures come from the run summary's loop statistics when the
executor reports them (``period_jitter_us_p99``, ``worst_period_us``), else
from the run log's ``/loop/timing`` (the cycle's wake-up times).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from crhil.bench.statics import bundled_problem
from crhil.execution.executor import ExecutionSettings
from crhil.execution.plan_view import continuation_plan
from crhil.execution.session import SessionOptions, run_session


@dataclass
class LoopReport:
    values: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return self.values

    def as_text(self) -> str:
        v = self.values
        lines = [
            f"control rate {v['control_rate_hz']:.0f} Hz (estimator every {v['estimator_every']} cycles)",
            f"per-cycle compute, --sim --fast, {v['fast_cycles']} cycles: p50 {v['cycle_us_p50']:.0f} us, "
            f"p99 {v['cycle_us_p99']:.0f} us (target p99 <= 300 us); CPU time p50 {v['cycle_cpu_us_p50']:.0f} us, "
            f"p99 {v['cycle_cpu_us_p99']:.0f} us",
        ]
        if "wall_cycles" not in v:
            return "\n".join(lines)
        lines += [
            f"real-time two-process --sim run, {v['wall_duration_s']:.1f} s, {v['wall_cycles']} cycles: overruns "
            f"{v['wall_overruns']} ({v['overrun_rate'] * 100:.3f} %, target <= 0.1 %), "
            f"cycle p99 {v['wall_cycle_us_p99']:.0f} us, period jitter p99 {v['period_jitter_us_p99']:.0f} us "
            f"(target <= 200 us), worst period {v['worst_period_us']:.0f} us",
            f"the same beside one busy process, {v['wall_cycles_loaded']} cycles: overruns "
            f"{v['wall_overruns_loaded']} ({v['overrun_rate_loaded'] * 100:.3f} %, target <= 1 %), "
            f"cycle p99 {v['wall_cycle_us_p99_loaded']:.0f} us, period jitter p99 "
            f"{v['period_jitter_us_p99_loaded']:.0f} us, worst period {v['worst_period_us_loaded']:.0f} us",
            f"estimator update (scenario 2): median {v['estimator_update_us_median']:.0f} us (target <= 200 us); "
            f"with the world filter beside it (the run's estimator) {v['joint_update_us_median']:.0f} us, of which "
            f"EKF-only updates {v['joint_ekf_update_us_median']:.0f} us and world corrections "
            f"{v['joint_world_update_us_median'] / 1e3:.1f} ms (p99 {v['joint_world_update_us_p99'] / 1e3:.1f} ms)",
        ]
        lines.append(f"trajectory: 30-waypoint plan {v['trajectory_plan_ms_median']:.1f} ms, re-time from a moving "
                     f"state {v['trajectory_replan_ms_median']:.1f} ms, ramp-down {v['ramp_down_us_median']:.0f} us, "
                     f"one setpoint {v['setpoint_us_median']:.1f} us (p99 {v['setpoint_us_p99']:.1f})")
        if v.get("replan_ms_median") is not None:
            lines.append(f"local replan (scenario 2, perturbed estimates, {v['replans']} runs): "
                         f"median {v['replan_ms_median']:.1f} ms (target <= 100 ms), "
                         f"{v['replan_success']}/{v['replans']} landed")
        return "\n".join(lines)


def _back_and_forth(problem: Any, repeats: int):  # type: ignore[no-untyped-def]
    there = np.linspace(problem.start.tau, problem.goal.tau, 12)
    taus = np.vstack([there] + [there[::-1][1:] if i % 2 == 0 else there[1:] for i in range(repeats)])
    return continuation_plan(problem.robot, problem.world, taus, source=f"{problem.name} back and forth")


def run_loop_bench(*, duration_s: float = 60.0, replans: int = 10, seed: int = 0,
                   fast_only: bool = False) -> LoopReport:
    """Every figure of the module docstring; with ``fast_only``, the ``--sim --fast`` run's alone."""
    problem = bundled_problem("scenario2")
    settings = ExecutionSettings()
    values: dict[str, Any] = {"control_rate_hz": settings.rate_hz, "estimator_every": settings.estimator_every}
    with tempfile.TemporaryDirectory() as tmp:
        plan = _back_and_forth(problem, 1)
        summary, _ = run_session(plan, problem.robot, SessionOptions(sim=True, fast=True, settings=settings,
                                 log_path=Path(tmp) / "fast.mcap"), plan_path=Path(tmp) / "plan.mcap")
        values.update(fast_cycles=summary.cycles, cycle_us_p50=summary.loop["cycle_us_p50"],
                      cycle_us_p99=summary.loop["cycle_us_p99"], cycle_cpu_us_p50=summary.loop["cycle_cpu_us_p50"],
                      cycle_cpu_us_p99=summary.loop["cycle_cpu_us_p99"], fast_completed=summary.completed)
        if fast_only:
            return LoopReport(values)
        # Enough back and forth to fill the wall-clock run.
        one_way_s = max(summary.duration_s / 2.0, 0.5)
        plan = _back_and_forth(problem, max(1, int(np.ceil(duration_s / one_way_s))))
        wall = replace(settings, settle_s=0.0)
        for suffix, load in (("", False), ("_loaded", True)):
            log_path = Path(tmp) / f"wall{suffix}.mcap"
            with _busy_process(load):
                t0 = time.monotonic()
                summary, _ = run_session(plan, problem.robot, SessionOptions(sim=True, fast=False, settings=wall,
                                         log_path=log_path), plan_path=Path(tmp) / "plan.mcap")
                elapsed = time.monotonic() - t0
            jitter, worst = _period_figures(summary.loop, log_path, wall.rate_hz)
            values.update({f"wall_duration_s{suffix}": elapsed, f"wall_cycles{suffix}": summary.cycles,
                           f"wall_overruns{suffix}": summary.overruns,
                           f"overrun_rate{suffix}": summary.loop["overrun_rate"],
                           f"wall_cycle_us_p99{suffix}": summary.loop["cycle_us_p99"],
                           f"period_jitter_us_p99{suffix}": jitter, f"worst_period_us{suffix}": worst,
                           f"wall_completed{suffix}": summary.completed, f"wall_message{suffix}": summary.message})
        values["wall_topology"] = "two processes: crhil sim over udp_multicast on loopback"
    from crhil.bench.estimation import run_estimator_bench
    from crhil.bench.trajectory import run_trajectory_bench

    estimation = run_estimator_bench().values
    values["estimator_update_us_median"] = estimation["estimator_update_us_median"]
    # The run's estimator: the EKF with the world filter beside it (a world correction every fifth update).
    for key in ("joint_update_us_median", "joint_ekf_update_us_median", "joint_world_update_us_median",
                "joint_world_update_us_p99"):
        values[key] = estimation[key]
    traj = run_trajectory_bench(repeats=10).as_json()
    for key in ("trajectory_plan_ms_median", "trajectory_replan_ms_median", "ramp_down_us_median",
                "setpoint_us_median", "setpoint_us_p99"):
        values[key] = traj.get(key)
    values.update(_replan_bench(replans, seed))
    return LoopReport(values)


@contextmanager
def _busy_process(on: bool) -> Iterator[None]:
    """One other process spinning on a core for the duration (nothing when ``on`` is False)."""
    if not on:
        yield
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield
    finally:
        proc.kill()
        proc.wait()


def _period_figures(loop: dict[str, Any], log_path: Path, rate_hz: float) -> tuple[float, float]:
    """(period jitter p99, worst period) [us]: the summary's, else from the log's cycle wake-ups.

    Jitter is ``|period - 1/rate|`` of consecutive cycles' wake-ups; both
    are taken over the whole run, connect and ramp-down included.
    """
    if loop.get("period_jitter_us_p99") is not None and loop.get("worst_period_us") is not None:
        return float(loop["period_jitter_us_p99"]), float(loop["worst_period_us"])
    from crhil.records.run_log import read_run_log

    timing = read_run_log(log_path).messages.get("/loop/timing", [])
    if len(timing) < 2:
        return float("nan"), float("nan")
    # Every gap between consecutive wake-ups, overruns included: a drive's watchdog sees them all.
    periods_us = np.diff(np.array([t for t, _ in timing], dtype=float)) / 1e3
    jitter_us = np.abs(periods_us - 1e6 / rate_hz)
    return float(np.percentile(jitter_us, 99)), float(periods_us.max())


def _replan_bench(count: int, seed: int) -> dict[str, Any]:
    from crhil.bench.replan import replan_times_ms

    times, landed = replan_times_ms(count, seed)
    return {"replan_ms_median": float(np.median(times)) if times else None, "replans": len(times),
            "replan_success": landed}


def run_from_args(args) -> LoopReport:  # type: ignore[no-untyped-def]
    return run_loop_bench(duration_s=args.duration, seed=args.seed, fast_only=getattr(args, "fast_only", False))
