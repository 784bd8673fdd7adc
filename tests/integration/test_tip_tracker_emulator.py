"""The emulated tip tracker and the host's decoding of it, on the virtual bus with a simulated clock.

A rig with a tracker sends ``TipPosition`` at its rate with the true tip plus
the registration offset and noise; the host puts it in ``Feedback.tip_*``.
A rig without one sends nothing new, and the drives' frames do not depend
on whether a tracker is there.
"""

from __future__ import annotations

import itertools
import math

import can
import numpy as np
import pytest

from crhil.clock import SimulatedClock
from crhil.errors import DriverTimeoutError
from crhil.model import RobotParameters
from firmware_interface import RigParameters, SimulatedRig, open_bus
from firmware_interface.driver import RX, HostDriver
from firmware_interface.protocol import TIP_POSITION_MESSAGE, Codec, TrackerStatus
from firmware_interface.rig import FaultSchedule, TipTrackerRig

TIP_ID = 0x190
NOISE_M = 3e-4
OFFSET_M = (0.0012, -0.0007, 0.0004)
PULL = (np.array([4.0, 1.5, 0.0, 0.0]), 0.08)
_channels = itertools.count()


def _tracker_rig(**tracker) -> RigParameters:
    return RigParameters(tip_tracker=TipTrackerRig(**{"rate_hz": 40.0, "noise_std_m": NOISE_M,
                                                      "registration_offset_m": OFFSET_M, **tracker}))


def _readings(sim: SimulatedRig, duration_s: float) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(tip_frames, reading, truth) at each fresh reading the host's feedback shows within ``duration_s``."""
    seen = []
    last = [sim.driver.feedback().tip_frames]

    def cycle(t_ns):  # type: ignore[no-untyped-def]
        fb = sim.driver.feedback()
        if fb.tip_frames != last[0]:
            last[0] = fb.tip_frames
            seen.append((fb.tip_frames, fb.tip_position_m.copy(), sim.emulator.truth().tip_position_m))
        return PULL

    sim.run(duration_s, cycle)
    return seen


def test_a_40_hz_tracker_reports_the_true_tip_plus_offset_and_noise():
    with SimulatedRig(_tracker_rig()) as sim:
        sim.driver.enable()
        sim.run(0.5, lambda t: PULL)          # settle on the pulled pose
        before = sim.driver.feedback().tip_frames
        seen = _readings(sim, 1.0)
        fb = sim.driver.feedback()
    assert 39 <= fb.tip_frames - before <= 41
    assert len(seen) == fb.tip_frames - before       # one fresh reading per frame at a 500 Hz poll
    assert 0 <= sim.clock.now_ns() - fb.tip_time_ns <= 25_000_000
    truth = np.array([t for _, _, t in seen])
    assert truth[0][0] > 0.003                       # bent: the test is not of a straight rod only
    error = np.array([r for _, r, _ in seen]) - truth - np.asarray(OFFSET_M)
    n = len(seen)
    assert np.all(np.abs(error.mean(axis=0)) < 4 * NOISE_M / math.sqrt(n))
    std = error.std(axis=0, ddof=1)
    assert np.all((0.6 * NOISE_M < std) & (std < 1.5 * NOISE_M)), std
    assert sim.driver.tip_frames_missed == 0


def test_outside_the_visible_radius_the_position_is_nan():
    with SimulatedRig(_tracker_rig(visible_radius_m=0.05)) as sim:   # the tip is ~80 mm from the base
        sim.run(0.3)
        fb = sim.driver.feedback()
    assert fb.tip_frames >= 11 and fb.tip_time_ns >= 0
    assert np.all(np.isnan(fb.tip_position_m))


def test_without_a_tracker_there_are_no_tip_frames():
    ids = []
    with SimulatedRig(RigParameters(), frame_hook=lambda t, d, f: ids.append(f.arbitration_id)) as sim:
        sim.driver.enable()
        sim.run(0.3, lambda t: PULL)
        fb = sim.driver.feedback()
    assert TIP_ID not in ids and len(ids) > 100
    assert fb.tip_frames == 0 and fb.tip_time_ns == -1 and np.all(np.isnan(fb.tip_position_m))
    assert fb.tip_position_m.shape == (3,)


def _drive_frames(rig: RigParameters) -> list[tuple[int, int, bytes]]:
    """(host time, id, bytes) of every frame the host received except the tracker's."""
    log = []

    def hook(t_ns, direction, frame):  # type: ignore[no-untyped-def]
        if direction == RX and frame.arbitration_id != TIP_ID:
            log.append((t_ns, frame.arbitration_id, bytes(frame.data)))

    with SimulatedRig(rig, frame_hook=hook) as sim:
        sim.driver.enable()
        sim.run(0.6, lambda t: PULL)
    return log


def test_adding_a_tracker_leaves_the_drives_random_streams_alone():
    # Load-cell noise and frame loss both draw from the drives' generator; the tracker's own noise
    # and loss draws must not shift them.
    base = RigParameters(seed=7, load_cell_noise_n=0.02, faults=FaultSchedule(frame_loss=0.05))
    with_tracker = RigParameters(seed=7, load_cell_noise_n=0.02, faults=FaultSchedule(frame_loss=0.05),
                                 tip_tracker=TipTrackerRig(rate_hz=40.0, noise_std_m=NOISE_M))
    without, with_ = _drive_frames(base), _drive_frames(with_tracker)
    assert len(without) > 1000
    assert with_ == without


def test_the_tracker_frames_go_through_the_links_loss():
    events = []
    rig = RigParameters(faults=FaultSchedule(frame_loss=0.3),
                        tip_tracker=TipTrackerRig(rate_hz=200.0, noise_std_m=0.0))
    with SimulatedRig(rig, node_timeout_s=0.5) as sim:
        sim.driver.anomaly_hook = lambda t, kind, message, **extra: events.append((kind, extra))
        sim.run(1.0)
        fb = sim.driver.feedback()
    assert 100 < fb.tip_frames < 180                      # 200 sent, about 30 % lost
    assert sim.driver.tip_frames_missed == pytest.approx(200 - fb.tip_frames, abs=2)
    assert ("counter_gap", {"node": "tracker", "gap": 1}) in events


@pytest.fixture
def bridge():
    """A host driver and a hand-driven tracker bridge on one virtual channel, on a simulated clock."""
    channel = f"tip-tracker-{next(_channels)}"
    host_bus, bridge_bus = open_bus("virtual", channel), open_bus("virtual", channel)
    events: list[tuple[str, dict]] = []
    driver = HostDriver(host_bus, RobotParameters(), SimulatedClock(),
                        anomaly_hook=lambda t, kind, message, **extra: events.append((kind, extra)))
    codec = Codec()

    def send(xyz, status=TrackerStatus.OK, counter=0):  # type: ignore[no-untyped-def]
        x, y, z = xyz
        bridge_bus.send(codec.encode(TIP_POSITION_MESSAGE, {"X": x, "Y": y, "Z": z, "Status": int(status),
                                                            "Counter": counter}))

    send.bus = bridge_bus  # type: ignore[attr-defined]
    yield driver, send, events
    host_bus.shutdown()
    bridge_bus.shutdown()


def test_the_host_decodes_a_bridges_frames_and_counts_its_gaps(bridge):
    driver, send, events = bridge
    assert driver.feedback().tip_frames == 0
    send((0.01, -0.02, 0.09), counter=0)
    driver.poll()                                         # a known id: no ForeignFrameError
    driver.clock.advance(5_000_000)
    fb = driver.feedback()
    np.testing.assert_allclose(fb.tip_position_m, [0.01, -0.02, 0.09], atol=1e-12)
    assert fb.tip_frames == 1 and fb.tip_time_ns == 0 and not fb.tip_position_m.flags.writeable
    position, time_ns, frames = driver.tip_reading()
    np.testing.assert_array_equal(position, fb.tip_position_m)
    assert (time_ns, frames) == (0, 1) and position.flags.writeable   # the caller's own copy
    send((0.0, 0.0, 0.0), status=TrackerStatus.NOT_VISIBLE, counter=1)
    driver.poll()
    fb = driver.feedback()
    assert np.all(np.isnan(fb.tip_position_m)) and fb.tip_frames == 2 and fb.tip_time_ns == 5_000_000
    send((-0.1, 0.2, 0.25), counter=4)
    driver.poll()
    np.testing.assert_allclose(driver.feedback().tip_position_m, [-0.1, 0.2, 0.25], atol=1e-12)
    assert events == [("counter_gap", {"node": "tracker", "gap": 2})]
    assert driver.tip_frames_missed == 2
    assert driver.counters.unknown_frames == driver.counters.foreign_frames == 0


def test_liveness_never_asks_for_the_tracker(bridge):
    driver, send, _ = bridge
    # No drive here: liveness names the five drives and not the tracker, heard or not.
    driver.clock.advance(200_000_000)
    with pytest.raises(DriverTimeoutError, match="tendon0") as info:
        driver.check_liveness()
    assert "tracker" not in str(info.value)
    send((0.0, 0.0, 0.1))
    driver.poll()
    with pytest.raises(DriverTimeoutError) as info:
        driver.check_liveness()
    assert "tracker" not in str(info.value)


def test_a_stranger_next_to_the_trackers_id_is_still_foreign(bridge):
    from crhil.errors import ForeignFrameError

    driver, send, _ = bridge
    send((0.0, 0.0, 0.1))
    driver.poll()
    send.bus.send(can.Message(arbitration_id=TIP_ID + 1, data=bytes(8), is_extended_id=False))
    with pytest.raises(ForeignFrameError, match="0x191"):
        driver.poll()
