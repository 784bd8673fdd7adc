"""Bus budget: worst-case frame lengths and the load of the default control cycle."""

from __future__ import annotations

import json

import pytest

from firmware_interface.budget import bus_budget, frame_bits_worst_case
from firmware_interface.protocol import DEFAULT_CONTROL_RATE_HZ


def test_worst_case_frame_lengths_match_the_literature():
    # Davis et al. 2007: 8-byte standard frame 135 bits, 0-byte 55 bits (IFS included).
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(0) == 55
    assert frame_bits_worst_case(8, extended_id=True) == 160
    with pytest.raises(ValueError):
        frame_bits_worst_case(9)


def test_default_cycle_fits_the_target():
    budget = bus_budget()
    assert budget.control_rate_hz == DEFAULT_CONTROL_RATE_HZ >= 500
    assert budget.frames_per_cycle == 8
    assert budget.bus_load_nominal < budget.bus_load_worst_case < 0.5
    # Load is linear in the rate: double the rate, about double the cycle load.
    fast = bus_budget(2 * DEFAULT_CONTROL_RATE_HZ)
    assert fast.bus_load_worst_case > 0.85  # why 1 kHz with every axis does not fit
    assert fast.bus_load_worst_case == pytest.approx(
        2 * budget.bus_load_worst_case - budget.status_bits_per_s_worst_case / 1e6)


def test_crhil_bench_bus_json(run_crhil):
    out = run_crhil("bench", "bus", "--json", timeout=60)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["control_rate_hz"] == 500 and data["bitrate"] == 1_000_000
    assert data["frames_per_cycle"] == 8
    assert 0.3 < data["bus_load_worst_case"] < 0.5
    slow = json.loads(run_crhil("bench", "bus", "--json", "--rate", "250", "--bitrate", "500000").stdout)
    assert slow["bus_load_worst_case"] == pytest.approx(data["bus_load_worst_case"], rel=0.05)


def test_crhil_bench_bus_text_and_bad_rate(run_crhil):
    out = run_crhil("bench", "bus", timeout=60)
    assert out.returncode == 0 and "worst-case bus load" in out.stdout
    bad = run_crhil("bench", "bus", "--rate", "-5", timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--rate" in bad.stderr


def test_registering_bus_options_does_not_import_python_can():
    import subprocess
    import sys

    code = ("import sys; from crhil.cli import build_parser; build_parser()\n"
            "print(','.join(m for m in ('can', 'cantools') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == ""
