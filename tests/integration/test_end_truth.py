"""The exit code follows what happened at the end, through ``crhil execute --sim --fast``.

A signal while a finished run ramps down, a drive that never reports it
is disabled, and a ramp-down that ruckig refuses: each is the run's
reason, exit code, ``end`` event and summary field, and the drives still
reach zero tension within the rate limits.
"""

from __future__ import annotations

import json
import os
import signal

import numpy as np

from crhil.records.run_log import read_run_log
from tests.conftest import PLANS
from tests.integration.test_safe_end import assert_safe_end, tension_rate_in_ramps

PLAN = str(PLANS / "scenario2.mcap")


def _execute(tmp_path, capsys, *extra: str) -> tuple[int, dict, str, object]:
    from crhil.cli import main

    log_path = tmp_path / "run.mcap"
    code = main(["execute", PLAN, "--sim", "--fast", "--log", str(log_path), "--json", *extra])
    out = capsys.readouterr()
    return code, json.loads(out.out), out.err, read_run_log(log_path)


def _kinds(log) -> list[str]:  # type: ignore[no-untyped-def]
    return [e["kind"] for e in log.payloads("/events")]


def test_a_signal_during_the_final_ramp_keeps_the_ramp_and_gives_its_code(tmp_path, monkeypatch, capsys) -> None:
    from crhil.execution.executor import Executor

    run_ramp = Executor._run_ramp
    sent: list[int] = []

    def ramp_with_sigterm(self, traj):  # type: ignore[no-untyped-def]
        if not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGTERM)  # crhil's handler: a stop request, mid-ramp
        return run_ramp(self, traj)

    monkeypatch.setattr(Executor, "_run_ramp", ramp_with_sigterm)
    code, s, err, log = _execute(tmp_path, capsys)
    assert code == 143 and s["reason"] == "terminated", s["message"]
    assert "terminated (SIGTERM)" in err.strip().splitlines()[-1]
    assert_safe_end(log, 143)
    kinds = _kinds(log)
    assert kinds.index("goal") < kinds.index("ramp_down") < kinds.index("stop") < kinds.index("end")
    assert "ramp_failed" not in kinds and s["ramp_failed"] is None


def test_a_drive_that_never_reports_disabled_exits_3_and_is_named(tmp_path, monkeypatch, capsys) -> None:
    from firmware_interface.emulator import Emulator
    from firmware_interface.protocol import Command

    command = Emulator.command

    def deaf_to_disable(self, i, code):  # type: ignore[no-untyped-def]
        if not (i == 2 and code == Command.DISABLE):
            command(self, i, code)

    monkeypatch.setattr(Emulator, "command", deaf_to_disable)
    code, s, err, log = _execute(tmp_path, capsys)
    assert code == 3 and s["reason"] == "disable_failed", s["message"]
    assert s["drives_not_disabled"] == ["tendon2 is ENABLED"]
    assert "tendon2 is ENABLED" in err.strip().splitlines()[-1]
    assert "disable_failed" in _kinds(log)
    assert_safe_end(log, 3)


def test_a_transport_delay_inside_the_rig_range_still_confirms_disable(tmp_path, capsys) -> None:
    # 0.3 s each way: DISABLE's answer comes 0.6 s after it leaves.
    rig = tmp_path / "rig.toml"
    rig.write_text("[faults]\ndelay_s = 0.3\n")
    code, s, _, log = _execute(tmp_path, capsys, "--rig", str(rig))
    kinds = _kinds(log)
    # Exit 0 only when every drive said it is disabled.
    assert code != 0 or ("disabled" in kinds and "disable_failed" not in kinds), (code, s["message"])
    assert s["drives_not_disabled"] == [] and "disabled" in kinds, s["message"]


def test_a_refused_ramp_down_exits_3_and_a_straight_ramp_reaches_zero(tmp_path, monkeypatch, capsys) -> None:
    import crhil.execution.phases as phases
    from crhil.errors import TrajectoryError

    def refused(state, robot):  # type: ignore[no-untyped-def]
        raise TrajectoryError("ruckig rejected the ramp-down: error in step 1, dof: 0")

    monkeypatch.setattr(phases, "ramp_down", refused)
    code, s, err, log = _execute(tmp_path, capsys)
    assert code == 3 and s["reason"] == "ramp_failed", s["message"]
    assert "ruckig rejected the ramp-down" in s["ramp_failed"]
    assert "ramp_failed" in err.strip().splitlines()[-1]
    kinds = _kinds(log)
    assert kinds.index("goal") < kinds.index("ramp_failed") < kinds.index("end")
    # The straight ramp: zero tension at the end, never faster than the robot allows.
    assert_safe_end(log, 3)
    robot = log.config()["robot"]
    assert tension_rate_in_ramps(log) <= robot["max_tension_rate_n_per_s"] * 1.01
    assert np.allclose(log.payloads("/setpoints")[-1]["tensions_n"], 0.0)
