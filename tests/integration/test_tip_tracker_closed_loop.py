"""A tip tracker in the closed loop: its readings join the world's estimate, and its registration is learnt.

The two-branch problem in a world off its file (the rail 0.7 mm along its
axis, 0.1 mm lower, 0.86 times as stiff, its field 10 % wider; the rod 9 %
softer), with an emulated EM tracker (0.2 mm noise, 40 Hz) whose
registration is 0.9 mm off: the run reaches the goal, its estimate backs
it, and the registration's offset is learnt within 3 sigma.
"""

from __future__ import annotations

import json

import pytest

from crhil.records.run_log import read_run_log

WORLD = """
name = "branches, the rail as placed"
[[obstacle]]
shape = "capsule"
start_m = [0.010742183040654121, 2.5226373318704277e-05, 0.06491874386674948]
end_m = [0.04574218304065412, 2.5226373318704277e-05, 0.06491874386674948]
radius_m = 0.003
field_radius_m = 0.013184218944751356
stiffness_n_per_m2 = 17223.73868824318
"""
RIG = """
[rig]
seed = 19
[rig.robot]
youngs_modulus_pa = 45455351981.12893
"""
OFFSET_M = (0.000301388416766724, -0.0008838592885714874, 0.00017351505102718986)
TRACKER_RIG = f"""
[tip_tracker]
rate_hz = 40.0
noise_std_m = 0.0002
registration_offset_m = {list(OFFSET_M)}
"""
ROBOT = """
[tip_tracker]
noise_std_m = 0.0002
registration_std_m = 0.0005
rate_hz = 40.0
"""


@pytest.mark.slow
def test_a_tip_trackers_readings_join_the_worlds_estimate_and_its_registration_is_learnt(run_crhil, tmp_path) -> None:
    plan = tmp_path / "branches.mcap"
    out = run_crhil("plan", "crhil/problems/branches.toml", "-o", plan, "--seed", "0")
    assert out.returncode == 0, out.stderr
    world, rig, robot = (tmp_path / n for n in ("world.toml", "rig.toml", "robot.toml"))
    world.write_text(WORLD)
    rig.write_text(RIG + TRACKER_RIG)
    robot.write_text(ROBOT)
    log_path = tmp_path / "run.mcap"
    out = run_crhil("execute", plan, "--sim", "--fast", "--world", world, "--rig", rig, "--robot", robot,
                    "--log", log_path, "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    log = read_run_log(log_path)
    # The goal is reached and the estimate backs it, within its own sigma of the truth.
    assert summary["completed_by_estimate"] and summary["final_tip_error_mm"] < 1.0
    assert abs(summary["final_tip_error_estimated_mm"] - summary["final_tip_error_mm"]) < (
        3.0 * summary["final_tip_error_estimated_sigma_mm"] + 0.01)
    # Every reading is in the log, and they entered the world's corrections.
    readings = log.payloads("/tip_tracker")
    assert len(readings) > 100 and all(r["visible"] for r in readings)
    last = [p["world"] for p in log.payloads("/estimate") if p.get("world")][-1]
    names = last["names"]
    # The registration is learnt (excited) and its truth lies within 3 sigma.
    for axis, truth in zip("xyz", OFFSET_M, strict=True):
        i = names.index(f"tracker.d{axis}_m")
        assert f"tracker.d{axis}_m" in last["excited"]
        assert abs(last["theta"][i] - truth) <= 3.0 * last["std"][i]
        assert last["std"][i] < 0.5 * 0.0005  # well below its prior


def test_a_robot_files_tip_tracker_table_is_checked(run_crhil, tmp_path) -> None:
    robot = tmp_path / "robot.toml"
    for table, needle in (("[tip_tracker]\nnoise_std_m = 0.0002\nrate_hz = 40.0\n", "registration_std_m is missing"),
                          ("[tip_tracker]\nnoise_std_m = -1\nregistration_std_m = 0.0\nrate_hz = 40.0\n",
                           "tip_tracker.noise_std_m must be a number in"),
                          ("[tip_tracker]\nnoise = 0.1\n", "tip_tracker.noise is not a known key")):
        robot.write_text(table)
        out = run_crhil("execute", "plans/bar.mcap", "--sim", "--fast", "--robot", robot,
                        "--log", tmp_path / "never.mcap")
        assert out.returncode == 2, out.stderr
        assert needle in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert not (tmp_path / "never.mcap").exists()


@pytest.mark.slow
def test_a_silent_tip_tracker_is_an_event_and_the_run_goes_on_with_the_tendons(run_crhil, tmp_path) -> None:
    robot = tmp_path / "robot.toml"
    robot.write_text(ROBOT)  # the host expects a tracker the emulated rig does not have
    log = tmp_path / "run.mcap"
    out = run_crhil("execute", "plans/bar.mcap", "--sim", "--fast", "--robot", robot, "--log", log, "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["completed_by_estimate"] and summary["final_tip_error_mm"] < 0.1
    run_log = read_run_log(log)
    events = [e for e in run_log.payloads("/events") if e["kind"].startswith("tip_tracker")]
    assert [e["kind"] for e in events] == ["tip_tracker_silent"]
    assert run_log.config()["run"]["tip_tracker"]["rate_hz"] == 40.0
