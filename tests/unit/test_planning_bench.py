"""``crhil bench planners`` rows have the keys Table I needs (a tiny budget, no OMPL)."""

from __future__ import annotations


def test_bench_rows_cover_planners_and_scenarios():
    from crhil.bench.planners import PLANNERS, run_planner_bench

    report = run_planner_bench(seeds=1, ompl=False, progress=False, max_nodes=25)
    rows = report.as_json()["rows"]
    assert {(r["scenario"], r["planner"]) for r in rows} == {
        (s, p) for s in ("scenario1", "scenario2") for p in PLANNERS
    }
    for r in rows:
        for key in ("success_rate", "samples_median", "cost_mm_median", "time_s_median"):
            assert key in r
        assert 0.0 <= r["success_rate"] <= 1.0
        # Table I in the paper's rank stability, energy stability beside it.
        assert r["stability"] == "rank"
        assert 0.0 <= r["energy"]["success_rate"] <= 1.0
        if r["scenario"] == "scenario1":
            assert r["energy"]["successes"] == 0
            assert r["energy"]["invalid_start"].startswith("start is unstable: Morse index 1")
        else:
            assert r["energy"]["invalid_start"] == ""
    assert "paper" in report.as_text().lower() or "763.1" in report.as_text()
