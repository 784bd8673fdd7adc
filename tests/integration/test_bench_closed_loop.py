"""``crhil bench closed-loop`` through the CLI: a user's problem file, the table, the JSON, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from crhil.cli import main

USER_PROBLEM = Path(__file__).resolve().parent.parent / "data" / "bar_two_newton.toml"


@pytest.mark.slow
def test_a_users_problem_file_is_planned_and_benchmarked_as_json(capsys) -> None:
    assert main(["bench", "closed-loop", "--problems", str(USER_PROBLEM), "--worlds", "1", "--seed", "3",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["bench"] == "closed-loop" and report["worlds"] == 1 and report["seed"] == 3
    (problem,) = report["problems"]
    assert problem["problem"] == "bar_two_newton" and problem["plan"].startswith("planned here")
    assert sorted(problem["modes"]) == ["closed", "open"]
    for mode in ("open", "closed"):
        figures = problem["modes"][mode]
        assert figures["runs"] == 1 and 0.0 <= figures["within_tolerance"] <= 1.0
        assert figures["failed_ramps"] == 0
    runs = {r["mode"]: r for r in problem["runs"]}
    # A goal out of reach says why; one in reach says nothing.
    for run in runs.values():
        assert (run["goal_unreachable_why"] == "") == run["goal_reachable"]
        assert run["goal_unreachable_why"] in ("", "inside a core", "no minimum found")
    assert sum(problem["modes"]["closed"]["goal_unreachable_why"].values()) == 1 - runs["closed"]["goal_reachable"]
    assert runs["open"]["completed_by_estimate"] is None
    assert runs["open"]["final_tip_error_estimated_mm"] is None
    assert runs["closed"]["final_tip_error_estimated_sigma_mm"] > 0.0
    assert problem["modes"]["closed"]["nees_samples"] > 0
    # Both modes ran in the same drawn world.
    assert len(problem["worlds"]) == 1 and len(problem["worlds"][0]["obstacles"]) == 1
    shift = problem["worlds"][0]["obstacles"][0]["shift_mm"]
    assert 0.0 <= shift <= 5.0


@pytest.mark.slow
def test_a_bundled_problem_prints_the_table(capsys) -> None:
    assert main(["bench", "closed-loop", "--problems", "scenario2", "--worlds", "1"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert any(line.split()[:2] == ["scenario2", "open"] for line in lines), out
    assert any(line.split()[:2] == ["scenario2", "closed"] for line in lines), out
    assert "plan shipped scenario2.mcap" in out


def test_bad_input_is_one_line(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main(["bench", "closed-loop", "--worlds", "0"])
    assert info.value.code == 2
    assert "--worlds" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[[obstacle]]\nshape = 'cube'\n")
    assert main(["bench", "closed-loop", "--problems", str(bad), "--worlds", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.toml" in err[0], err
    assert main(["bench", "closed-loop", "--problems", "no-such-problem", "--worlds", "1"]) == 2
    assert "neither a bundled problem" in capsys.readouterr().err
