"""Plans that pass a saddle of the energy are refused before anything is enabled.

Scenario 1's shipped plan (written in the paper's rank mode, the only mode
that plans it) starts on a saddle: a real rod set up there rolls round the
ball, and so does the emulator. The executor re-solves every waypoint in the
configured world and refuses the plan with exit 5, naming the waypoint.
"""

from __future__ import annotations

import json

from crhil.records.run_log import read_run_log
from tests.conftest import PLANS


def test_scenario1_rank_plan_is_refused_before_enabling(run_crhil, tmp_path) -> None:
    log_path = tmp_path / "run.mcap"
    out = run_crhil("execute", PLANS / "scenario1.mcap", "--sim", "--fast", "--log", log_path, "--json")
    assert out.returncode == 5, out.stderr
    s = json.loads(out.stdout)
    assert s["reason"] == "unstable_plan" and not s["completed"]
    assert "waypoint 0 " in s["message"] and "Morse index 1 (out-of-plane bending)" in s["message"]
    assert out.stderr.strip().splitlines()[-1].startswith("crhil: unstable_plan: plan refused before enabling")
    log = read_run_log(log_path)
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert "enabled" not in kinds and "approach" not in kinds
    assert log.payloads("/setpoints") == []
    end = [e for e in log.payloads("/events") if e["kind"] == "end"]
    assert end and end[0]["reason"] == "unstable_plan"


def test_a_different_true_world_still_reaches_the_goal(run_crhil, tmp_path) -> None:
    world = tmp_path / "lower_bar.toml"
    text = (PLANS / "bar.toml").read_text()
    world.write_text(text.replace("0.040, 0.062]", "0.040, 0.059]"))
    assert world.read_text() != text
    out = run_crhil("execute", PLANS / "bar.mcap", "--sim", "--fast", "--world", world,
                    "--log", tmp_path / "run.mcap", "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["completed"] and s["limit_violations"] == 0 and s["plant_events"] == 0
    assert 0.01 < s["final_tip_error_mm"] < 1.0  # the world moved 3 mm: not exact, within tolerance
