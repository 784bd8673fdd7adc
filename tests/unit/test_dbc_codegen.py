"""Firmware authors get C pack/unpack code from the DBC: it generates, compiles and agrees with Python."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from firmware_interface.protocol import Codec, dbc_path

gcc = shutil.which("gcc")

MAIN_C = r"""
#include <stdio.h>
#include <string.h>
#include "crhil_drives.h"

int main(void)
{
    struct crhil_drives_tension_setpoint_t cmd;
    uint8_t buf[8];
    memset(&cmd, 0, sizeof(cmd));
    cmd.tension0 = crhil_drives_tension_setpoint_tension0_encode(12.34);
    cmd.tension1 = crhil_drives_tension_setpoint_tension1_encode(0.0);
    cmd.tension2 = crhil_drives_tension_setpoint_tension2_encode(70.0);
    cmd.tension3 = crhil_drives_tension_setpoint_tension3_encode(0.01);
    cmd.counter = 7;
    if (crhil_drives_tension_setpoint_pack(buf, &cmd, sizeof(buf)) != 8) return 1;
    for (int i = 0; i < 8; i++) printf("%02x", buf[i]);
    printf("\n");

    /* A drive's feedback frame, unpacked the way the firmware's test bench would. */
    uint8_t fb[6] = {FEEDBACK_BYTES};
    struct crhil_drives_tendon_feedback0_t msg;
    if (crhil_drives_tendon_feedback0_unpack(&msg, fb, sizeof(fb)) != 0) return 2;
    printf("%.2f %.6f %u %u\n", crhil_drives_tendon_feedback0_tension_decode(msg.tension),
           crhil_drives_tendon_feedback0_payout_decode(msg.payout), msg.state, msg.counter);
    return 0;
}
"""


def _generate(tmp_path, *extra):
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "generate_c_source", dbc_path(), "-o", str(tmp_path), *extra],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "crhil_drives.c").exists() and (tmp_path / "crhil_drives.h").exists()


def test_cantools_generates_c_source(tmp_path):
    _generate(tmp_path)
    header = (tmp_path / "crhil_drives.h").read_text()
    for function in ("crhil_drives_tension_setpoint_pack", "crhil_drives_tendon_feedback3_unpack",
                     "crhil_drives_elongation_setpoint_length_encode", "crhil_drives_driver_status4_unpack"):
        assert function in header


@pytest.mark.skipif(gcc is None, reason="needs gcc")
def test_generated_c_compiles_cleanly_and_packs_like_python(tmp_path):
    _generate(tmp_path, "--use-round")
    codec = Codec()
    feedback = codec.encode("TendonFeedback0", {"Tension": -1.25, "Payout": -0.001234, "State": 2, "Counter": 9})
    main = MAIN_C.replace("FEEDBACK_BYTES", ", ".join(f"0x{b:02x}" for b in feedback.data))
    (tmp_path / "main.c").write_text(main)
    exe = tmp_path / "pack"
    build = subprocess.run(
        [gcc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O1", "-I", str(tmp_path),
         str(tmp_path / "crhil_drives.c"), str(tmp_path / "main.c"), "-o", str(exe), "-lm"],
        capture_output=True, text=True, timeout=120,
    )
    assert build.returncode == 0, build.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stdout + run.stderr
    packed_hex, unpacked = run.stdout.splitlines()
    python = codec.encode("TensionSetpoint", {"Tension0": 12.34, "Tension1": 0.0, "Tension2": 70.0,
                                             "Tension3": 0.01, "Counter": 7})
    assert packed_hex == python.data.hex()
    tension, payout, state, counter = unpacked.split()
    assert (float(tension), float(payout), int(state), int(counter)) == (-1.25, -0.001234, 2, 9)
