"""``crhil bench planners``: every row holds the values of the runs it summarises (a tiny budget, no OMPL)."""

from __future__ import annotations

import time

import numpy as np
import pytest

SEEDS = 2
MAX_NODES = 25


@pytest.fixture(scope="module")
def report():
    from crhil.bench.planners import run_planner_bench

    return run_planner_bench(seeds=SEEDS, ompl=False, progress=False, max_nodes=MAX_NODES)


def test_rows_cover_planners_and_scenarios(report):
    from crhil.bench.planners import PLANNERS

    rows = report.as_json()["rows"]
    assert [(r["scenario"], r["planner"]) for r in rows] == [
        (s, p) for s in ("scenario1", "scenario2") for p in PLANNERS
    ]
    assert report.as_json()["seeds"] == SEEDS


def test_each_row_is_the_median_of_its_own_runs(report):
    # Re-run every planner and seed independently; the row must hold exactly their numbers.
    from crhil.bench.statics import bundled_problem
    from crhil.model import StaticsModel
    from crhil.planning import default_config, plan

    for row in report.as_json()["rows"]:
        problem = bundled_problem(row["scenario"])
        model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)

        def runs_in(mode: str, planner: str = row["planner"], model=model, problem=problem) -> list:
            config = default_config(planner, max_nodes=MAX_NODES, stability=mode)
            return [plan(model, problem.start, [problem.goal], config, rng=np.random.default_rng(seed), seed=seed,
                         clock=time.perf_counter) for seed in range(SEEDS)]

        # Table I in the paper's rank stability, energy stability beside it.
        assert row["stability"] == "rank"
        runs = runs_in("rank")
        ok = [r for r in runs if r.success]
        energy = runs_in("energy")
        e = row["energy"]
        assert e["runs"] == SEEDS and e["successes"] == sum(r.success for r in energy)
        assert e["success_rate"] == e["successes"] / SEEDS
        assert e["projections_median"] == float(np.median([r.stats.projections for r in energy]))
        if row["scenario"] == "scenario1":
            assert e["successes"] == 0
            assert e["invalid_start"].startswith("start is unstable: Morse index 1")
        else:
            assert e["invalid_start"] == ""
        assert row["runs"] == SEEDS
        assert row["successes"] == len(ok)
        assert row["success_rate"] == len(ok) / SEEDS
        assert row["nodes_median"] == float(np.median([r.stats.nodes for r in runs]))
        assert 2 <= row["nodes_median"] <= MAX_NODES
        assert row["projections_median"] == float(np.median([r.stats.projections for r in runs]))
        assert row["projections_median"] > 0
        if ok:
            assert row["cost_mm_median"] == pytest.approx(float(np.median([r.cost_mm for r in ok])))
            assert row["cost_mm_median"] > 0
            assert row["samples_median"] == float(np.median([r.stats.samples_to_first_path for r in ok]))
        else:
            assert row["cost_mm_median"] is None and row["samples_median"] is None
        assert row["time_s_median"] > 0


def test_paper_columns_are_table_one(report):
    from crhil.bench.planners import PAPER_TABLE

    rows = {(r["scenario"], r["planner"]): r for r in report.as_json()["rows"]}
    # Wang & Chen, Table I: (samples, cost mm, time s).
    assert rows[("scenario1", "atlas-rrt-star")]["paper"] == {"samples": 54.6, "cost_mm": 93.2, "time_s": 763.1}
    assert rows[("scenario2", "rrt-star-lambda-tau")]["paper"] == {"samples": 127.2, "cost_mm": 125.4,
                                                                   "time_s": 2305.7}
    assert rows[("scenario1", "rrt-star-tau")]["paper"] == {"samples": None, "cost_mm": None, "time_s": 2242.9}
    for key, (samples, cost, t) in PAPER_TABLE.items():
        assert rows[key]["paper"] == {"samples": samples, "cost_mm": cost, "time_s": t}


def test_text_prints_each_row_with_its_numbers(report):
    text = report.as_text().splitlines()
    assert text[0].startswith(f"Table I side by side: {SEEDS} seeds, medians over successful runs; rank stability")
    for row in report.as_json()["rows"]:
        line = next(t for t in text if t.startswith(f"{row['scenario']:<10} {row['planner']:<22} "))
        assert f"{row['successes']:>3}/{row['runs']:<4}" in line
        assert format(row["projections_median"], "7.0f") in line
        if row["cost_mm_median"] is not None:
            assert format(row["cost_mm_median"], "8.1f") in line
        assert format(row["paper"]["time_s"], "7.1f") in line
        assert f"| {row['energy']['successes']:>3}/{row['energy']['runs']:<4}" in line


def test_bench_planners_without_seeds_is_one_line(run_crhil):
    out = run_crhil("bench", "planners", "--seeds", "0", "--no-ompl", timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "crhil: error: argument --seeds: must be an integer in [1, 1000], got 0"]
