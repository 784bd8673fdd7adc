"""A world of sixteen objects: compiled in seconds, planned by the default planner."""

from __future__ import annotations

import json
from pathlib import Path

from crhil.cli import main
from crhil.records.plan_file import read_plan

PLANS = Path(__file__).resolve().parents[2] / "plans"


def test_the_sixteen_object_world_plans_with_the_default_planner(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "cluttered.mcap"
    assert main(["plan", str(PLANS / "cluttered.toml"), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "exact", summary
    plan = read_plan(out)
    assert plan.success and len(plan.problem["obstacle"]) == 16
    assert list(plan.waypoints[0].tau) == [-8.0, 0.0, 0.09]
    assert list(plan.waypoints[-1].tau) == [8.0, 0.0, 0.09]


def test_bench_compile_times_a_fresh_cache(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["bench", "compile", "--obstacles", "0", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["rows"]
    assert row["obstacles"] == 0 and row["converged"]
    assert 0 < row["first_solve_s"] <= row["all_libraries_s"]
    assert set(row["source_bytes"]) == {"solve", "full", "stability"}


def test_bench_compile_refuses_a_count_past_the_limit(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["bench", "compile", "--obstacles", "1,17"]) == 2
    assert "--obstacles: 17 is outside [0, 16]" in capsys.readouterr().err
