"""The bar problem end to end: a plan through minima only runs with no snap and no replan."""

from __future__ import annotations

import json

import numpy as np

from crhil.records.run_log import read_run_log


def test_the_bar_plan_runs_on_the_simulated_rig_with_no_snap_and_no_replan(run_crhil, tmp_path) -> None:
    from tests.conftest import PLANS

    log = tmp_path / "run.mcap"
    out = run_crhil("execute", PLANS / "bar.mcap", "--sim", "--fast", "--log", log, "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["completed"] and summary["reason"] == "completed"
    assert summary["replans"] == 0 and summary["plant_events"] == 0
    assert summary["limit_violations"] == 0
    assert summary["final_tip_error_mm"] < 1.0
    run = read_run_log(log)
    assert run.complete
    kinds = [e["kind"] for e in run.payloads("/events")]
    assert "replan" not in kinds and "snap" not in kinds
    # The rig went beneath the bar on the way: the length setpoints dipped below its field.
    lengths = np.array([s["elongation_m"] for s in run.payloads("/setpoints")])
    assert lengths.min() < 0.050
