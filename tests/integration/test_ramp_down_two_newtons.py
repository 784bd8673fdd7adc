"""The ramp-down ruckig used to refuse, through ``crhil plan`` and ``crhil execute --sim --fast``.

``tests/data/bar_two_newton.toml`` is the bar problem at tau = (2 N, 0,
85 mm): its goal is the one tension from which ruckig 0.19 gave no
ramp-down (a profile-boundary case), and every run ended with the
straight fallback ramp and exit 3. The ramp is now ruckig's, within the
rate limits, and the run completes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from crhil.records.run_log import read_run_log
from tests.integration.test_safe_end import assert_safe_end, tension_rate_in_ramps

PROBLEM = Path(__file__).resolve().parent.parent / "data" / "bar_two_newton.toml"


def test_the_ramp_down_from_two_newtons_completes_within_the_rate_limits(tmp_path, capsys) -> None:
    from crhil.cli import main

    plan = tmp_path / "plan.mcap"
    assert main(["plan", str(PROBLEM), "-o", str(plan), "--seed", "0", "--json"]) == 0
    capsys.readouterr()
    log_path = tmp_path / "run.mcap"
    code = main(["execute", str(plan), "--sim", "--fast", "--log", str(log_path), "--json"])
    s = json.loads(capsys.readouterr().out)
    log = read_run_log(log_path)
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert code == 0 and s["completed"], s["message"]
    assert s["ramp_failed"] is None and "ramp_failed" not in kinds
    # The ramp starts from the goal's tau, the one ruckig refused.
    ramp_start = next(t for t, e in log.messages["/events"] if e["kind"] == "ramp_down")
    at_ramp = [p for t, p in log.messages["/setpoints"] if t >= ramp_start][0]
    assert abs(at_ramp["tau"][0] - 2.0) < 1e-6, at_ramp["tau"]
    assert_safe_end(log, 0)
    robot = log.config()["robot"]
    assert tension_rate_in_ramps(log) <= robot["max_tension_rate_n_per_s"] * (1 + 1e-6)
    assert np.allclose(log.payloads("/setpoints")[-1]["tensions_n"], 0.0)
