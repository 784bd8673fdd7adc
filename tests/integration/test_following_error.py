"""Measured against commanded, every cycle, through ``crhil execute --sim --fast``.

A load cell that freezes mid-run leaves the following-error window:
exit 3 with the safe end. The window comes from the robot file's
``[following_error]`` table, checked like the rest of the file.
"""

from __future__ import annotations

import json

from crhil.records.run_log import read_run_log
from tests.conftest import PLANS
from tests.integration.test_safe_end import assert_safe_end

PLAN = str(PLANS / "scenario2.mcap")
STUCK = '[faults]\nstuck_load_cell = { node = "tendon0", at_s = 2.0 }\n'


def _execute(tmp_path, capsys, *extra: str):  # type: ignore[no-untyped-def]
    from crhil.cli import main

    log_path = tmp_path / "run.mcap"
    rig = tmp_path / "rig.toml"
    rig.write_text(STUCK)
    code = main(["execute", PLAN, "--sim", "--fast", "--rig", str(rig), "--log", str(log_path), "--json", *extra])
    out = capsys.readouterr()
    return code, out, log_path


def test_a_frozen_load_cell_is_a_following_error(tmp_path, capsys) -> None:
    code, out, log_path = _execute(tmp_path, capsys)
    s = json.loads(out.out)
    assert code == 3 and s["reason"] == "following_error", s["message"]
    assert "tendon 0 measured" in s["message"] and "window 3 N" in s["message"]
    log = read_run_log(log_path)
    assert_safe_end(log, 3)
    assert log.config()["settings"]["following_tension_window_n"] == 3.0


def test_the_window_comes_from_the_robot_file(tmp_path, capsys) -> None:
    robot = tmp_path / "robot.toml"
    robot.write_text("[robot]\n[following_error]\ntension_window_n = 50.0\ntime_s = 0.5\n")
    code, out, log_path = _execute(tmp_path, capsys, "--robot", str(robot))
    s = json.loads(out.out)
    assert s["reason"] != "following_error", s["message"]
    settings = read_run_log(log_path).config()["settings"]
    assert settings["following_tension_window_n"] == 50.0 and settings["following_time_s"] == 0.5


def test_a_bad_window_is_one_line_naming_file_and_key(tmp_path, capsys) -> None:
    robot = tmp_path / "robot.toml"
    robot.write_text("[robot]\n[following_error]\ntension_window_n = -1\n")
    code, out, _ = _execute(tmp_path, capsys, "--robot", str(robot))
    assert code == 2
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and str(robot) in lines[0] and "following_error.tension_window_n" in lines[0]
