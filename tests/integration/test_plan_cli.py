"""``crhil plan`` and ``crhil plot`` through the console script."""

from __future__ import annotations

import json

import pytest

from crhil.planning.registry import DEFAULT_PLANNER
from tests.conftest import PLANS


@pytest.fixture(scope="module")
def planned(tmp_path_factory, run_crhil):
    out = tmp_path_factory.mktemp("plan") / "s2.mcap"
    proc = run_crhil("plan", PLANS / "scenario2.toml", "-o", out, "--seed", "0", "--max-nodes", "120", "--json")
    return proc, out


def test_plan_writes_a_file_and_prints_the_summary(planned):
    proc, out = planned
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    for key in ("success", "samples_to_first_path", "cost_mm", "time_s", "nodes", "charts", "projections",
                "planner", "seed"):
        assert key in d
    assert d["success"] is True and d["planner"] == DEFAULT_PLANNER and d["seed"] == 0
    assert d["nodes"] == 120 and d["cost_mm"] > 0 and out.stat().st_size > 1000


def test_plot_draws_a_png(planned, run_crhil, tmp_path):
    _, out = planned
    fig = tmp_path / "fig.png"
    proc = run_crhil("plot", out, "-o", fig)
    assert proc.returncode == 0, proc.stderr
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_truncated_plan_is_one_line_exit_2(planned, run_crhil, tmp_path):
    _, out = planned
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(out.read_bytes()[:2000])
    proc = run_crhil("plot", cut, "-o", tmp_path / "x.png")
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "truncated" in proc.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello")
    proc = run_crhil("plot", junk, "-o", tmp_path / "x.png")
    assert proc.returncode == 2 and "not an MCAP file" in proc.stderr


def test_start_in_collision_is_rejected_before_planning(run_crhil, tmp_path):
    text = (PLANS / "scenario1.toml").read_text()
    text = text.replace('tau = [3.0, 0.0, 0.080]     # [N, N, m]\nlambda_guess = [0.0, -0.34, 0.0, -6.4, 0.0, -4.5]',
                        "tau = [0.0, 0.0, 0.090]")
    assert "tau = [0.0, 0.0, 0.090]" in text
    problem = tmp_path / "bad.toml"
    problem.write_text(text)
    out = tmp_path / "bad.mcap"
    proc = run_crhil("plan", problem, "-o", out, "--json")
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "start" in proc.stderr and "collision" in proc.stderr
    assert not out.exists()


def test_unknown_planner_key_is_a_config_error(run_crhil, tmp_path):
    problem = tmp_path / "p.toml"
    problem.write_text((PLANS / "scenario2.toml").read_text() + "\n[planner]\nchart_raduis = 3.0\n")
    proc = run_crhil("plan", problem, "-o", tmp_path / "p.mcap")
    assert proc.returncode == 2 and "chart_raduis" in proc.stderr
