"""The emulated tracker's bridge alone (no bus): schedule, offset, noise stream, visibility, counter, saturation."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_interface.emulator.tracker import TRACKER_STREAM, TipTracker
from firmware_interface.protocol import TIP_POSITION_MESSAGE, Codec, TrackerStatus
from firmware_interface.rig import TipTrackerRig

CODEC = Codec()
TICK_NS = 1_000_000


def _decode(frame):
    s = CODEC.decode(frame).signals
    return np.array([s["X"], s["Y"], s["Z"]]), int(s["Status"]), int(s["Counter"])


def _due_ticks(rate_hz: float, duration_s: float) -> list[int]:
    tracker = TipTracker(TipTrackerRig(rate_hz=rate_hz, noise_std_m=0.0), CODEC, 0, 0)
    return [t for t in range(0, round(duration_s * 1e9), TICK_NS) if tracker.due(t)]


@pytest.mark.parametrize("rate_hz", [40.0, 30.0, 333.0, 1000.0])
def test_readings_come_at_the_rate_on_the_tick(rate_hz):
    ticks = _due_ticks(rate_hz, 3.0)
    assert ticks[0] == 0
    assert len(ticks) == pytest.approx(3.0 * rate_hz, abs=1)
    assert _due_ticks(40.0, 1.0) == list(range(0, 1_000_000_000, 25_000_000))


def test_a_noiseless_reading_is_the_truth_plus_the_offset_to_the_micrometre():
    rig = TipTrackerRig(rate_hz=40.0, noise_std_m=0.0, registration_offset_m=(0.001, -0.002, 0.0005))
    position, status, counter = _decode(TipTracker(rig, CODEC, 0, 0).reading(np.array([0.0123, 0.004, 0.078])))
    np.testing.assert_allclose(position, [0.0133, 0.002, 0.0785], atol=0.5e-6 + 1e-12)
    assert status == TrackerStatus.OK and counter == 0


def test_the_noise_is_the_trackers_own_seeded_stream():
    rig = TipTrackerRig(rate_hz=40.0, noise_std_m=1e-3)
    truth = np.array([0.0, 0.0, 0.08])
    a, b, c = (TipTracker(rig, CODEC, seed, 0) for seed in (5, 5, 6))
    ra, rb, rc = ([_decode(t.reading(truth))[0] for _ in range(500)] for t in (a, b, c))
    np.testing.assert_array_equal(ra, rb)
    assert not np.array_equal(ra, rc)
    expected = np.random.default_rng([5, TRACKER_STREAM]).normal(0.0, 1.0, (500, 3)) * 1e-3 + truth
    np.testing.assert_allclose(ra, expected, atol=0.5e-6 + 1e-12)
    assert np.std(np.array(ra) - truth) == pytest.approx(1e-3, rel=0.1)


def test_outside_the_visible_radius_the_reading_is_not_visible_and_the_noise_stream_goes_on():
    rig = TipTrackerRig(rate_hz=40.0, noise_std_m=1e-4, visible_radius_m=0.1)
    hidden, seen = TipTracker(rig, CODEC, 1, 0), TipTracker(rig, CODEC, 1, 0)
    _, status, _ = _decode(hidden.reading(np.array([0.0, 0.09, 0.05])))   # 103 mm from the base
    assert status == TrackerStatus.NOT_VISIBLE
    seen.reading(np.array([0.0, 0.0, 0.05]))
    after_hidden, after_seen = (_decode(t.reading(np.array([0.0, 0.0, 0.05])))[0] for t in (hidden, seen))
    np.testing.assert_array_equal(after_hidden, after_seen)


def test_the_counter_rolls_over_at_16():
    tracker = TipTracker(TipTrackerRig(rate_hz=40.0, noise_std_m=0.0), CODEC, 0, 0)
    counters = [_decode(tracker.reading(np.zeros(3)))[2] for _ in range(35)]
    assert counters == [i % 16 for i in range(35)]


def test_a_reading_beyond_the_frames_range_saturates():
    low, high = CODEC.signal_range(TIP_POSITION_MESSAGE, "X")
    tracker = TipTracker(TipTrackerRig(rate_hz=40.0, noise_std_m=0.0, registration_offset_m=(0.3, -0.3, 0.0)),
                         CODEC, 0, 0)
    position, status, _ = _decode(tracker.reading(np.array([0.0, 0.0, 0.1])))
    assert status == TrackerStatus.OK
    np.testing.assert_allclose(position, [high, low, 0.1], atol=1e-12)
