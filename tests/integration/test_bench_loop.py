"""`crhil bench loop --json`: its keys, and the real-time two-process figures beside them."""

from __future__ import annotations

import json
import math

import pytest

OLD_KEYS = ("control_rate_hz", "estimator_every", "fast_cycles", "cycle_us_p50", "cycle_us_p99", "fast_completed",
            "wall_duration_s", "wall_cycles", "wall_overruns", "overrun_rate", "wall_cycle_us_p99", "wall_completed",
            "wall_message", "estimator_update_us_median", "trajectory_plan_ms_median", "replan_ms_median",
            "joint_update_us_median", "joint_world_update_us_median")
TWO_PROCESS_KEYS = ("period_jitter_us_p99", "worst_period_us")


@pytest.mark.slow
def test_bench_loop_reports_the_two_process_run_quiet_and_loaded(run_crhil) -> None:
    out = run_crhil("bench", "loop", "--duration", "1", "--json", timeout=900)
    assert out.returncode == 0, out.stderr
    v = json.loads(out.stdout)
    for key in OLD_KEYS + TWO_PROCESS_KEYS:
        assert key in v, key
    assert "two processes" in v["wall_topology"]
    # The fast run's cycle cost as CPU time beside the wall time (its tail is other processes' slices).
    assert 0.0 < v["cycle_cpu_us_p50"] <= v["cycle_cpu_us_p99"]
    period_us = 1e6 / v["control_rate_hz"]
    for suffix in ("", "_loaded"):
        assert v[f"wall_completed{suffix}"], v[f"wall_message{suffix}"]
        assert v[f"wall_cycles{suffix}"] > 0
        assert 0.0 <= v[f"overrun_rate{suffix}"] <= 1.0
        assert v[f"wall_overruns{suffix}"] == round(v[f"overrun_rate{suffix}"] * v[f"wall_cycles{suffix}"])
        jitter, worst = v[f"period_jitter_us_p99{suffix}"], v[f"worst_period_us{suffix}"]
        assert math.isfinite(jitter) and jitter >= 0.0
        # The worst gap between two wake-ups is at least one period (less than a sample's rounding short).
        assert worst >= period_us - jitter - 1.0


def test_the_fast_only_report_says_the_per_cycle_figures_alone() -> None:
    from crhil.bench.loop import LoopReport

    text = LoopReport({"control_rate_hz": 500.0, "estimator_every": 10, "fast_cycles": 3118, "cycle_us_p50": 190.0,
                       "cycle_us_p99": 410.0, "cycle_cpu_us_p50": 185.0, "cycle_cpu_us_p99": 380.0,
                       "fast_completed": True}).as_text()
    assert text.splitlines()[1] == ("per-cycle compute, --sim --fast, 3118 cycles: p50 190 us, p99 410 us "
                                    "(target p99 <= 300 us); CPU time p50 185 us, p99 380 us")
    assert len(text.splitlines()) == 2
