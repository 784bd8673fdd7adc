"""``crhil bench loop``: control-cycle cost, wall-clock overruns, estimator and replan cost.

Runs, in one process and one go:
1. a ``--sim --fast`` execution of scenario 2 (start to goal and back,
   with the EKF): per-cycle compute p50/p99 at the default control rate;
2. a wall-clock ``--sim`` execution (emulator in its own thread, real time)
   going back and forth for ``--duration`` seconds (default 60): overrun rate;
3. the estimator benchmark (median update on scenario 2);
4. local replans from perturbed estimates onto scenario 2's path (median).
"""

from __future__ import annotations

import tempfile
import time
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
            f"p99 {v['cycle_us_p99']:.0f} us (target p99 <= 1000 us)",
            f"wall-clock --sim run, {v['wall_duration_s']:.1f} s, {v['wall_cycles']} cycles: overruns "
            f"{v['wall_overruns']} ({v['overrun_rate'] * 100:.3f} %, target <= 0.1 %), "
            f"cycle p99 {v['wall_cycle_us_p99']:.0f} us",
            f"estimator update (scenario 2): median {v['estimator_update_us_median']:.0f} us (target <= 200 us)",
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


def run_loop_bench(*, duration_s: float = 60.0, replans: int = 10, seed: int = 0) -> LoopReport:
    problem = bundled_problem("scenario2")
    settings = ExecutionSettings()
    values: dict[str, Any] = {"control_rate_hz": settings.rate_hz, "estimator_every": settings.estimator_every}
    with tempfile.TemporaryDirectory() as tmp:
        plan = _back_and_forth(problem, 1)
        summary, _ = run_session(plan, problem.robot, SessionOptions(sim=True, fast=True, settings=settings,
                                 log_path=Path(tmp) / "fast.mcap"), plan_path=Path(tmp) / "plan.mcap")
        values.update(fast_cycles=summary.cycles, cycle_us_p50=summary.loop["cycle_us_p50"],
                      cycle_us_p99=summary.loop["cycle_us_p99"], fast_completed=summary.completed)
        # Enough back and forth to fill the wall-clock run.
        one_way_s = max(summary.duration_s / 2.0, 0.5)
        plan = _back_and_forth(problem, max(1, int(np.ceil(duration_s / one_way_s))))
        wall = replace(settings, settle_s=0.0)
        t0 = time.monotonic()
        summary, _ = run_session(plan, problem.robot, SessionOptions(sim=True, fast=False, settings=wall,
                                 log_path=Path(tmp) / "wall.mcap"), plan_path=Path(tmp) / "plan.mcap")
        values.update(wall_duration_s=time.monotonic() - t0, wall_cycles=summary.cycles,
                      wall_overruns=summary.overruns, overrun_rate=summary.loop["overrun_rate"],
                      wall_cycle_us_p99=summary.loop["cycle_us_p99"], wall_completed=summary.completed,
                      wall_message=summary.message)
    from crhil.bench.estimation import estimator_update_us_median
    from crhil.bench.trajectory import run_trajectory_bench

    values["estimator_update_us_median"] = estimator_update_us_median()
    traj = run_trajectory_bench(repeats=10).as_json()
    for key in ("trajectory_plan_ms_median", "trajectory_replan_ms_median", "ramp_down_us_median",
                "setpoint_us_median", "setpoint_us_p99"):
        values[key] = traj.get(key)
    values.update(_replan_bench(replans, seed))
    return LoopReport(values)


def _replan_bench(count: int, seed: int) -> dict[str, Any]:
    from crhil.bench.replan import replan_times_ms

    times, landed = replan_times_ms(count, seed)
    return {"replan_ms_median": float(np.median(times)) if times else None, "replans": len(times),
            "replan_success": landed}


def run_from_args(args) -> LoopReport:  # type: ignore[no-untyped-def]
    return run_loop_bench(duration_s=args.duration, seed=args.seed)
