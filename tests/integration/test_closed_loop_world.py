"""The closed loop in a world off its file: the estimator learns the world, and the run aims at the goal's tip.

The true world is scenario 2 with the first ball 3 mm further along +x
(and 1 mm in y and z) at twice its stiffness, and the capsule 3 mm along +x
at 1.5 times its stiffness. Open loop, the plan's goal tau puts the tip
0.9 mm from the goal there; closed loop, the run corrects it.
"""

from __future__ import annotations

import json
import math

import pytest

from crhil.records.run_log import read_run_log

WORLD = """
name = "scenario2-as-placed"
[[obstacle]]
shape = "sphere"
center_m = [-0.019, 0.001, 0.063]
radius_m = 0.007
field_radius_m = 0.020
stiffness_n_per_m2 = 4.0e4
[[obstacle]]
shape = "sphere"
center_m = [0.002, 0.0, 0.092]
radius_m = 0.006
field_radius_m = 0.016
stiffness_n_per_m2 = 2.0e4
[[obstacle]]
shape = "capsule"
start_m = [0.019, -0.030, 0.048]
end_m = [0.019, 0.030, 0.048]
radius_m = 0.004
field_radius_m = 0.014
stiffness_n_per_m2 = 3.0e4
"""


@pytest.mark.slow
def test_the_closed_loop_learns_the_world_and_reaches_the_goal_the_open_loop_misses(run_crhil, tmp_path) -> None:
    world = tmp_path / "world.toml"
    world.write_text(WORLD)
    runs = {}
    for mode, extra in (("open", ["--no-estimator"]), ("closed", [])):
        log = tmp_path / f"{mode}.mcap"
        out = run_crhil("execute", "plans/scenario2.mcap", "--sim", "--fast", "--world", world, "--log", log,
                        "--json", *extra)
        runs[mode] = (out, json.loads(out.stdout), read_run_log(log))
    open_out, open_s, _ = runs["open"]
    closed_out, closed_s, log = runs["closed"]
    # Open loop the goal tau is reached exactly, and in this world it is another tip.
    assert open_s["final_tip_error_mm"] > 0.5
    # Closed loop: the world was estimated, the monitor aimed, the tip is on the goal.
    assert closed_out.returncode == 0, closed_out.stderr
    assert closed_s["final_tip_error_mm"] < 0.25 * open_s["final_tip_error_mm"]
    aims = [e for e in log.payloads("/events") if e["kind"] == "aim"]
    assert aims and aims[0]["predicted_miss_mm"] > 0.25
    worlds = [p["world"] for p in log.payloads("/estimate") if p.get("world")]
    assert worlds and worlds[-1]["updates"] >= 20
    last = worlds[-1]
    # The first ball's offset along x and its stiffness were learnt in the right direction.
    names = last["names"]
    theta = dict(zip(names, last["theta"], strict=True))
    assert theta["obstacle0.dx_m"] > 1e-3 and theta["obstacle0.log_stiffness"] > 0.1
    assert "obstacle0.dx_m" in last["excited"] and "obstacle2.dy_m" not in last["excited"]


SOFT_BALL = """
name = "excursion-soft-ball"
[[obstacle]]
shape = "sphere"
center_m = [0.0007, -0.0027, 0.0531]
radius_m = 0.012
field_radius_m = 0.0306
stiffness_n_per_m2 = 1.19e4
"""


@pytest.mark.slow
def test_a_softer_nearer_ball_with_a_wider_field_is_learnt_and_the_goal_reached_from_inside_its_core(
        run_crhil, tmp_path) -> None:
    # The excursion problem's ball 0.7, -2.7 and 3.1 mm off, 0.6 times as stiff, its field 2 %
    # wider. Following the plan, the robot presses 0.4 mm past the ball's core (the real object
    # yields) and ends 10 mm from the goal. The estimated world puts the core into the robot's
    # measured shape: the aim plans with the core no larger than the shape allows.
    plan = tmp_path / "excursion.mcap"
    out = run_crhil("plan", "crhil/problems/excursion.toml", "-o", plan, "--seed", "0", "--json")
    assert out.returncode == 0, out.stderr
    world = tmp_path / "world.toml"
    world.write_text(SOFT_BALL)
    runs = {}
    for mode, extra in (("open", ["--no-estimator"]), ("closed", [])):
        log = tmp_path / f"{mode}.mcap"
        out = run_crhil("execute", plan, "--sim", "--fast", "--world", world, "--log", log, "--json", *extra)
        runs[mode] = (out, json.loads(out.stdout), read_run_log(log))
    open_out, open_s, _ = runs["open"]
    closed_out, closed_s, log = runs["closed"]
    assert open_out.returncode == 7 and open_s["final_tip_error_mm"] > 5.0
    assert closed_out.returncode == 0, closed_out.stderr
    assert closed_s["final_tip_error_mm"] < 1.0 and closed_s["completed_by_estimate"]
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert "observed_free" in kinds and kinds.index("observed_free") < kinds.index("aim")
    last = [p["world"] for p in log.payloads("/estimate") if p.get("world")][-1]
    theta = dict(zip(last["names"], last["theta"], strict=True))
    std = dict(zip(last["names"], last["std"], strict=True))
    # The field radius is among what is estimated, and the truth lies within 3 sigma.
    assert "obstacle0.log_field_radius" in last["excited"]
    assert abs(theta["obstacle0.log_field_radius"] - math.log(0.0306 / 0.030)) < 3.0 * std["obstacle0.log_field_radius"]
    assert abs(theta["obstacle0.log_stiffness"] - math.log(1.19e4 / 2.0e4)) < 3.0 * std["obstacle0.log_stiffness"]


# The two-branch problem's rail 2.4 mm shorter at its free end, 1 mm towards the goal's flank (-y),
# 2.1 mm lower, 0.73 times as stiff, its field 2.5 % narrower; the rod 6 % stiffer.
RAIL_MOVED = """
name = "branches, the rail as placed"
[[obstacle]]
shape = "capsule"
start_m = [0.00761250875565889, -0.000957821580303162, 0.06292824330404867]
end_m = [0.04261250875565889, -0.000957821580303162, 0.06292824330404867]
radius_m = 0.003
field_radius_m = 0.011699496929138724
stiffness_n_per_m2 = 14624.467211672805
"""
STIFFER_ROD = """
[rig]
seed = 18
[rig.robot]
youngs_modulus_pa = 53165578258.91153
"""


@pytest.mark.slow
def test_a_fold_the_world_moved_onto_the_paths_end_is_seen_ahead_and_the_goal_reached_on_its_flank(
        run_crhil, tmp_path) -> None:
    # In this world the goal's flank ends before the goal's tau: following the plan, the robot
    # snaps back across the rail on the last segment and ends 10 mm off, where no aim can
    # bring it back. The path ahead, followed in the estimated world, ends there first: the
    # monitor replans to where the goal's flank puts the tip on the goal.
    plan = tmp_path / "branches.mcap"
    out = run_crhil("plan", "crhil/problems/branches.toml", "-o", plan, "--seed", "0")
    assert out.returncode == 0, out.stderr
    world, rig = tmp_path / "world.toml", tmp_path / "rig.toml"
    world.write_text(RAIL_MOVED)
    rig.write_text(STIFFER_ROD)
    runs = {}
    for mode, extra in (("open", ["--no-estimator"]), ("closed", [])):
        log = tmp_path / f"{mode}.mcap"
        out = run_crhil("execute", plan, "--sim", "--fast", "--world", world, "--rig", rig, "--log", log,
                        "--json", *extra)
        runs[mode] = (out, json.loads(out.stdout), read_run_log(log))
    open_out, open_s, open_log = runs["open"]
    closed_out, closed_s, log = runs["closed"]
    assert open_out.returncode == 7 and open_s["final_tip_error_mm"] > 5.0
    assert any(e["kind"] == "snap" for e in open_log.payloads("/events"))
    assert closed_out.returncode == 0, closed_out.stderr
    assert closed_s["final_tip_error_mm"] < 1.0 and closed_s["completed_by_estimate"]
    kinds = [e["kind"] for e in log.payloads("/events")]
    # Seen ahead, then answered before the end: a local plan, or an aim straight at the goal's flank.
    assert "look_ahead" in kinds
    assert {"replan", "aim"} & set(kinds[kinds.index("look_ahead") + 1:])
    assert "snap" not in kinds
