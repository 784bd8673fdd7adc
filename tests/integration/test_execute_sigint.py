"""SIGINT to a real-time `crhil execute --sim`: ramp-down, a readable log, exit code 130."""

from __future__ import annotations

import signal
import subprocess

import numpy as np

from crhil.records.run_log import read_run_log
from tests.conftest import PLANS, _crhil_command, signal_while_executing


def test_sigint_mid_run_ramps_down_and_exits_130(tmp_path) -> None:
    log_path = tmp_path / "run.mcap"
    proc = subprocess.Popen([*_crhil_command(), "execute", str(PLANS / "scenario2.mcap"), "--sim",
                             "--log", str(log_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Interrupt at the execute phase's first progress line, however slow the machine.
    early = signal_while_executing(proc, signal.SIGINT)
    _, rest = proc.communicate(timeout=60)
    err = early + rest
    assert proc.returncode == 130, err
    assert "interrupted" in err.strip().splitlines()[-1]
    log = read_run_log(log_path)
    assert log.complete
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert "ramp_down" in kinds and kinds[-1] == "summary"
    assert np.allclose(log.payloads("/setpoints")[-1]["tensions_n"], 0.0, atol=1e-9)
