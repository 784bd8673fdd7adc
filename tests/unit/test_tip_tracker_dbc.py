"""The tip tracker's TipPosition frame: layout, signed micrometre round trip, range, status table, C code."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

from crhil.errors import LimitError
from firmware_interface.protocol import (
    TIP_POSITION_MESSAGE,
    Codec,
    FrameStatus,
    TrackerStatus,
    dbc_path,
    load_database,
)

DB = load_database()
CODEC = Codec()
MESSAGE = DB.get_message_by_name(TIP_POSITION_MESSAGE)
LIMIT_M = 0.262143


def _frame(x, y, z, status=TrackerStatus.OK, counter=0):
    return CODEC.encode(TIP_POSITION_MESSAGE, {"X": x, "Y": y, "Z": z, "Status": int(status), "Counter": counter})


def test_tip_position_is_the_trackers_eight_byte_frame_in_the_drives_block():
    assert MESSAGE.frame_id == 0x190 and MESSAGE.length == 8 and not MESSAGE.is_extended_frame
    assert MESSAGE.senders == ["TRACKER"]
    assert "TRACKER" in [node.name for node in DB.nodes]
    signals = {s.name: s for s in MESSAGE.signals}
    assert list(signals) == ["X", "Y", "Z", "Status", "Counter"]
    for axis in "XYZ":
        s = signals[axis]
        assert (s.length, s.is_signed, s.byte_order, s.unit) == (19, True, "little_endian", "m")
        assert s.scale == pytest.approx(1e-6) and (s.minimum, s.maximum) == (-LIMIT_M, LIMIT_M)
        assert s.receivers == ["HOST"]
    assert (signals["Status"].length, signals["Counter"].length) == (2, 4)
    assert sum(s.length for s in MESSAGE.signals) <= 64


def test_status_enum_matches_the_dbc_value_table():
    choices = {int(k): str(v) for k, v in MESSAGE.get_signal_by_name("Status").choices.items()}
    assert choices == {int(s): s.name for s in TrackerStatus}


@pytest.mark.parametrize("xyz", [(0.0, 0.0, 0.0), (0.012345, -0.006789, 0.08), (-LIMIT_M, LIMIT_M, -1e-6),
                                 (LIMIT_M, -LIMIT_M, 1e-6)])
@pytest.mark.parametrize("status", list(TrackerStatus))
def test_signed_positions_round_trip_to_the_micrometre(xyz, status):
    frame = _frame(*xyz, status=status, counter=13)
    decoded = CODEC.decode(frame)
    assert decoded.status is FrameStatus.OK and decoded.name == TIP_POSITION_MESSAGE
    np.testing.assert_allclose([decoded.signals[a] for a in "XYZ"], xyz, atol=1e-12)
    assert decoded.signals["Status"] == int(status) and decoded.signals["Counter"] == 13


def test_positions_round_to_the_nearest_micrometre_and_agree_with_cantools():
    rng = np.random.default_rng(0)
    for xyz in rng.uniform(-LIMIT_M, LIMIT_M, size=(200, 3)):
        frame = _frame(*xyz, counter=int(rng.integers(16)))
        decoded = CODEC.decode(frame).signals
        np.testing.assert_allclose([decoded[a] for a in "XYZ"], xyz, atol=0.5e-6 + 1e-12)
        reference = MESSAGE.decode(bytes(frame.data), decode_choices=False)
        assert all(reference[k] == pytest.approx(v, abs=1e-12) for k, v in decoded.items())
        assert bytes(frame.data) == MESSAGE.encode(reference, strict=True)


@pytest.mark.parametrize("signal,bad", [("X", LIMIT_M + 1e-6), ("Y", -LIMIT_M - 1e-6), ("Z", float("nan")),
                                        ("Status", 2), ("Counter", 16)])
def test_out_of_range_readings_raise_before_a_frame_exists(signal, bad):
    values = {"X": 0.0, "Y": 0.0, "Z": 0.1, "Status": 0, "Counter": 0, signal: bad}
    with pytest.raises(LimitError, match=TIP_POSITION_MESSAGE):
        CODEC.encode(TIP_POSITION_MESSAGE, values)


MAIN_C = r"""
#include <stdio.h>
#include <string.h>
#include "crhil_drives.h"

int main(void)
{
    struct crhil_drives_tip_position_t msg;
    uint8_t buf[8];
    memset(&msg, 0, sizeof(msg));
    msg.x = crhil_drives_tip_position_x_encode(0.012345);
    msg.y = crhil_drives_tip_position_y_encode(-0.006789);
    msg.z = crhil_drives_tip_position_z_encode(0.0805);
    msg.status = 1;
    msg.counter = 11;
    if (crhil_drives_tip_position_pack(buf, &msg, sizeof(buf)) != 8) return 1;
    for (int i = 0; i < 8; i++) printf("%02x", buf[i]);
    printf("\n");
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_the_tracker_bridge_gets_c_code_that_packs_like_python(tmp_path):
    gen = subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", dbc_path(), "-o", str(tmp_path),
                          "--use-round", "--node", "TRACKER"], capture_output=True, text=True, timeout=120)
    assert gen.returncode == 0, gen.stderr
    assert "crhil_drives_tip_position_pack" in (tmp_path / "crhil_drives.h").read_text()
    (tmp_path / "main.c").write_text(MAIN_C)
    exe = tmp_path / "pack"
    build = subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O1", "-I", str(tmp_path),
                            str(tmp_path / "crhil_drives.c"), str(tmp_path / "main.c"), "-o", str(exe), "-lm"],
                           capture_output=True, text=True, timeout=120)
    assert build.returncode == 0, build.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stderr
    python = _frame(0.012345, -0.006789, 0.0805, status=TrackerStatus.NOT_VISIBLE, counter=11)
    assert run.stdout.strip() == python.data.hex()
