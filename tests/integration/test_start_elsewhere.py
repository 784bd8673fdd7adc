"""Start where the robot is: a robot found off the plan's start is planned from, not refused.

The true world is the bar problem's with a field 8 % narrower and 20 % softer
(and the bar 0.7 mm off along y): the plan's start equilibrium does not
exist there, and the rod rests on the other side of the bar at the start's
tau. Open loop the run must refuse (exit 5); closed loop it moves a little
there to read the world (the identification motion), then plans from where
the robot is to the goal.
"""

from __future__ import annotations

import json

from crhil.records.run_log import read_run_log

WORLD = """
name = "bar-as-found"
[[obstacle]]
shape = "capsule"
start_m = [-4.8e-06, -0.0392687, 0.0625184]
end_m = [-4.8e-06, 0.0407313, 0.0625184]
radius_m = 0.004
field_radius_m = 0.0165449
stiffness_n_per_m2 = 16242.55
"""
RIG = "[rig.robot]\nyoungs_modulus_pa = 51.7e9\n"


def test_a_start_on_another_branch_is_planned_from_closed_loop_and_refused_open_loop(run_crhil, tmp_path) -> None:
    world, rig = tmp_path / "world.toml", tmp_path / "rig.toml"
    world.write_text(WORLD)
    rig.write_text(RIG)
    args = ("execute", "plans/bar.mcap", "--sim", "--fast", "--world", world, "--rig", rig, "--json")
    refused = run_crhil(*args, "--no-estimator", "--log", tmp_path / "open.mcap")
    s = json.loads(refused.stdout)
    assert refused.returncode == 5 and s["reason"] == "start_mismatch", s["message"]
    out = run_crhil(*args, "--log", tmp_path / "closed.mcap")
    s = json.loads(out.stdout)
    assert out.returncode == 0 and s["completed"], s["message"]
    assert s["final_tip_error_mm"] < 1.0 and s["completed_by_estimate"] is True
    events = read_run_log(tmp_path / "closed.mcap").payloads("/events")
    kinds = [e["kind"] for e in events]
    assert "start_elsewhere" in kinds
    replans = [e for e in events if e["kind"] == "replan"]
    assert replans and "not at the plan's start" in replans[0]["message"]
    # In contact there, the world was read at several actuations before the plan was made in it:
    # the identification motion, and the rod's stiffness known to under half its prior sigma.
    assert "identify" in kinds and kinds.index("identify") < kinds.index("replan")
    log = read_run_log(tmp_path / "closed.mcap")
    planned_at = next(t for t, e in log.messages["/events"] if e["kind"] == "replan")
    world = [p["world"] for t, p in log.messages["/estimate"] if p.get("world") and t <= planned_at][-1]
    assert world["updates"] >= 10
    assert world["std"][world["names"].index("backbone.log_stiffness")] < 0.5 * 0.05
