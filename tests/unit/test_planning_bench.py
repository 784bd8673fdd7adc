"""``crhil bench planners``: every row holds the values of the runs it summarises (a tiny budget, no OMPL)."""

from __future__ import annotations

import time

import numpy as np
import pytest

SEEDS = 2
MAX_NODES = 25
PROBLEMS = ("scenario1", "scenario2", "bar")


@pytest.fixture(scope="module")
def report():
    from crhil.bench.planners import run_planner_bench

    return run_planner_bench(seeds=SEEDS, ompl=False, progress=False, max_nodes=MAX_NODES, problems=PROBLEMS)


def _runs(problem_name: str, planner: str, mode: str, paper: bool) -> list:
    from crhil.bench.statics import bundled_problem
    from crhil.model import StaticsModel
    from crhil.planning import config_from_mapping, plan

    problem = bundled_problem(problem_name)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    config = config_from_mapping(problem.planner, paper=paper, planner=planner, max_nodes=MAX_NODES, stability=mode)
    return [plan(model, problem.start, [problem.goal], config, rng=np.random.default_rng(seed), seed=seed,
                 clock=time.perf_counter) for seed in range(SEEDS)]


def _assert_summary_of(stats: dict, runs: list) -> None:
    ok = [r for r in runs if r.success]
    assert stats["runs"] == SEEDS and stats["successes"] == len(ok)
    assert stats["success_rate"] == len(ok) / SEEDS
    assert stats["nodes_median"] == float(np.median([r.stats.nodes for r in runs]))
    assert stats["projections_median"] == float(np.median([r.stats.projections for r in runs]))
    if ok:
        assert stats["cost_mm_median"] == pytest.approx(float(np.median([r.cost_mm for r in ok])))
        assert stats["samples_median"] == float(np.median([r.stats.samples_to_first_path for r in ok]))
    else:
        assert stats["cost_mm_median"] is None and stats["samples_median"] is None


def test_rows_cover_every_planner_on_every_problem_and_flag_the_default(report):
    from crhil.planning.registry import DEFAULT_PLANNER, PLANNERS

    rows = report.as_json()["rows"]
    assert [(r["problem"], r["planner"]) for r in rows] == [(s, p) for s in PROBLEMS for p in PLANNERS]
    assert [r["planner"] for r in rows if r["default"]] == [DEFAULT_PLANNER] * len(PROBLEMS)
    assert {r["problem"]: r["stability"] for r in rows} == {"scenario1": "rank", "scenario2": "energy",
                                                            "bar": "energy"}
    assert report.as_json()["seeds"] == SEEDS and report.as_json()["default_planner"] == DEFAULT_PLANNER


def test_each_row_is_the_median_of_its_own_runs(report):
    for row in report.as_json()["rows"]:
        _assert_summary_of(row, _runs(row["problem"], row["planner"], row["stability"], paper=False))
        assert 2 <= row["nodes_median"] <= MAX_NODES and row["projections_median"] > 0
        assert row["cpu_s_median"] > 0.0  # each run's process CPU time, beside its wall time
        assert row["first_cpu_s_median"] is None  # a full run's CPU time is not that to its first path


def test_table_one_puts_the_paper_settings_beside_ours(report):
    from crhil.bench.planners import PAPER_TABLE

    table = report.as_json()["table_i"]
    assert [(r["problem"], r["planner"]) for r in table] == [
        (s, p) for s in ("scenario1", "scenario2")
        for p in ("atlas-rrt-star", "rrt-star-tau", "rrt-star-lambda-tau", "atlas-birrt-star")]
    for row in table:
        assert row["stability"] == "rank"
        _assert_summary_of(row["paper_settings"], _runs(row["problem"], row["planner"], "rank", paper=True))
        _assert_summary_of(row["ours"], _runs(row["problem"], row["planner"], "rank", paper=False))
        key = (row["problem"], row["planner"])
        if key in PAPER_TABLE:
            samples, cost, t = PAPER_TABLE[key]
            assert row["paper"] == {"samples": samples, "cost_mm": cost, "time_s": t}
        else:
            assert row["paper"] is None
    rows = {(r["problem"], r["planner"]): r for r in table}
    assert rows[("scenario1", "atlas-rrt-star")]["paper"] == {"samples": 54.6, "cost_mm": 93.2, "time_s": 763.1}
    # The paper's AtlasRRT* (R = 10, the delta beta R step) grows a different tree from ours.
    a = rows[("scenario2", "atlas-rrt-star")]
    assert a["paper_settings"]["projections_median"] != a["ours"]["projections_median"]


def test_text_prints_each_row_with_its_numbers(report):
    text = report.as_text().splitlines()
    assert text[0].startswith(f"The suite: {SEEDS} seeds, {MAX_NODES} nodes, our settings")
    for row in report.as_json()["rows"]:
        mark = "*" if row["default"] else " "
        line = next(t for t in text if t.startswith(f"{row['problem']:<10} {row['planner'] + mark:<24} "))
        assert f"{row['successes']:>3}/{row['runs']:<4}" in line
        assert format(row["projections_median"], "7.0f") in line
        assert format(row["cpu_s_median"], "7.2f") in line
        if row["cost_mm_median"] is not None:
            assert format(row["cost_mm_median"], "8.1f") in line
    for row in report.as_json()["table_i"]:
        mark = "*" if row["default"] else " "
        line = next(t for t in text if t.startswith(f"{row['problem']:<10} {row['planner'] + mark:<24} |"))
        if row["paper"]:
            assert format(row["paper"]["time_s"], "7.1f") in line
        assert f"{row['paper_settings']['successes']:>3}/{SEEDS:<4}" in line


def test_bench_planners_without_seeds_is_one_line(run_crhil):
    out = run_crhil("bench", "planners", "--seeds", "0", "--no-ompl", timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "crhil: error: argument --seeds: must be an integer in [1, 1000], got 0"]


def test_bench_planners_refuses_an_unknown_problem_in_one_line(run_crhil):
    out = run_crhil("bench", "planners", "--problems", "scenario2,moon", "--no-ompl", timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--problems" in lines[0] and "moon" in lines[0] and "Traceback" not in out.stderr


def test_first_path_mode_reports_the_full_runs_reach(report):
    """--first-path stops each run at its first path: the same successes and nodes to it as the full run."""
    from crhil.bench.planners import run_planner_bench

    quick = run_planner_bench(seeds=SEEDS, ompl=False, progress=False, max_nodes=MAX_NODES, problems=PROBLEMS,
                              table_i=False, first_path=True).as_json()
    assert quick["first_path"] is True and not quick["table_i"]
    full = {(r["problem"], r["planner"]): r for r in report.as_json()["rows"]}
    for row in quick["rows"]:
        whole = full[(row["problem"], row["planner"])]
        assert (row["successes"], row["samples_median"]) == (whole["successes"], whole["samples_median"])
        if row["successes"]:
            assert row["nodes_median"] <= whole["nodes_median"]
            # A first-path run's CPU time is its CPU time to the path: the column set beside OMPL's.
            assert row["first_cpu_s_median"] > 0.0
        else:
            assert row["first_cpu_s_median"] is None
    assert quick["vs_ompl"] == []  # no OMPL rows to face


def test_bench_planners_takes_a_users_problem_file_beside_a_bundled_name(tmp_path, capsys):
    """``--problems`` mixes bundled names and files; the file's own [planner] table is used, and the OMPL
    rows run on the file too (their subprocess reads it)."""
    import json
    from pathlib import Path

    from crhil.cli import main

    text = (Path(__file__).resolve().parents[2] / "plans" / "swing.toml").read_text()
    lab = tmp_path / "lab.toml"  # a name no bundled problem has
    lab.write_text(text.replace('name = "swing"', 'name = "lab"') + '\n[planner]\nmax_samples = 4000\n')
    argv = ["bench", "planners", "--problems", f"scenario2,{lab}", "--planners", "atlas-birrt-star", "--seeds", "1",
            "--first-path", "--no-table-i", "--json", "--ompl-planners", "KPIECE1", "--ompl-time-limit", "0.5"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {(r["problem"], r["planner"]): r for r in out["rows"]}
    ours = rows[(str(lab), "atlas-birrt-star")]
    assert ours["runs"] == 1 and ours["successes"] == 1 and ours["stability"] == "energy"
    assert ("scenario2", "atlas-birrt-star") in rows
    if out["ompl_available"]:
        ompl = rows[(str(lab), "ompl-atlas-kpiece1")]
        assert ompl["runs"] == 1 and ompl["errors"] == [], ompl
        assert ompl["nodes_median"] is not None and ompl["nodes_median"] > 1  # it planned on the file's problem


def test_bench_planners_refuses_a_bad_problem_file_in_one_line(run_crhil, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[start]\ntau = [0.0, 0.0, 0.05]\n[goal]\ntau = [1.0, 0.0, 0.05]\n[planner]\nwobble = 1\n')
    out = run_crhil("bench", "planners", "--problems", str(bad), "--no-ompl", timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml" in lines[0]


def test_bench_planners_paper_settings_plan_the_suite_as_crhil_plan_paper_settings_does(capsys):
    import json

    from crhil.cli import main

    argv = ["bench", "planners", "--problems", "scenario2", "--planners", "atlas-rrt-star", "--seeds", "2",
            "--max-nodes", "25", "--no-table-i", "--no-ompl", "--json"]
    rows = {}
    for flag in ((), ("--paper-settings",)):
        assert main([*argv, *flag]) == 0
        (row,) = json.loads(capsys.readouterr().out)["rows"]
        rows[bool(flag)] = row
    assert rows[False]["settings"] == "ours" and rows[True]["settings"] == "paper"
    _assert_summary_of(rows[True], _runs("scenario2", "atlas-rrt-star", "energy", True))
    _assert_summary_of(rows[False], _runs("scenario2", "atlas-rrt-star", "energy", False))
