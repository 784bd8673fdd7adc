"""The bus budget with a tip tracker: its frames' share, and nothing without one."""

from __future__ import annotations

import argparse

import pytest

from crhil.bench.bus import run_from_args
from crhil.errors import ConfigError
from firmware_interface.budget import bus_budget, frame_bits_worst_case


def test_a_40_hz_tracker_adds_its_frames_and_none_adds_nothing():
    plain, tracked = bus_budget(), bus_budget(tracker_rate_hz=40.0)
    assert plain.tracker_rate_hz == plain.tracker_bits_per_s_worst_case == 0.0
    assert tracked.tracker_bits_per_s_worst_case == 40.0 * frame_bits_worst_case(8) == 5400.0
    assert tracked.bus_load_worst_case == pytest.approx(plain.bus_load_worst_case + 5400.0 / 1e6)
    assert tracked.bus_load_nominal == pytest.approx(plain.bus_load_nominal + 40.0 * (47 + 64) / 1e6)
    assert tracked.max_control_rate_hz_at_half_load < plain.max_control_rate_hz_at_half_load
    with pytest.raises(ValueError):
        bus_budget(tracker_rate_hz=-1.0)


def test_the_bench_reports_the_tracker_when_asked():
    report = run_from_args(argparse.Namespace(rate=None, bitrate=None, tracker_rate=40.0))
    assert report.as_json()["tracker_bits_per_s_worst_case"] == 5400.0
    assert "TipPosition at 40 Hz" in report.as_text()
    assert "tip tracker" not in run_from_args(argparse.Namespace(rate=None, bitrate=None)).as_text()
    with pytest.raises(ConfigError, match="--tracker-rate"):
        run_from_args(argparse.Namespace(rate=None, bitrate=None, tracker_rate=-5.0))
