"""Calibration on the real rig (skipped unless ``pytest --hardware``).

Needs the rig on SocketCAN (``CRHIL_CAN_CHANNEL``, default ``can0``), the
robot at rest in free space. Only the tare runs unattended: it keeps every
drive disabled. The gain needs a person with the reference mass
(``crhil calibrate gain`` on a terminal).
"""

from __future__ import annotations

import os

import pytest

pytestmark = pytest.mark.hardware


def test_tare_on_the_rig(run_crhil, tmp_path):
    channel = os.environ.get("CRHIL_CAN_CHANNEL", "can0")
    out = tmp_path / "tare.toml"
    proc = run_crhil("calibrate", "tare", "--interface", "socketcan", "--channel", channel, "-o", out, timeout=60)
    assert proc.returncode == 0, proc.stderr
    from calibration import load_calibration
    from crhil.model import RobotParameters

    cal = load_calibration(out, RobotParameters())
    assert cal.routines == ("tare",)
    assert all(abs(v) < 5.0 for v in cal.load_cell_offset_n)  # a plausible residual offset [N]
