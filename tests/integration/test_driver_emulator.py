"""Host driver <-> emulator on the virtual bus: enable, tracking, units, limits, frame accounting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crhil.errors import LimitError
from crhil.model import RobotParameters
from firmware_interface import Codec, DriveState, RigParameters, SimulatedRig, open_bus
from firmware_interface.driver import RX, TX


@pytest.fixture
def sim():
    with SimulatedRig(RigParameters(load_cell_noise_n=0.0)) as s:
        yield s


def test_enable_track_setpoints_with_correct_units(sim):
    drv, emu = sim.driver, sim.emulator
    drv.enable()
    assert all(n.state is DriveState.ENABLED for n in drv.feedback().nodes)
    target = np.array([6.0, 2.5, 0.0, 0.0])

    def setpoints(t_ns):
        return target, 0.07

    sim.run(1.5, setpoints)
    fb, truth = drv.feedback(), emu.truth()
    # Tensions reached, in newtons, both as the rig really pulls and as the load cells report.
    np.testing.assert_allclose(truth.tensions_n, target, atol=1e-3)
    np.testing.assert_allclose(fb.tensions_n, target, atol=0.006)
    # The stage moved 10 mm at its rate limit and reports metres to the micrometre.
    assert truth.length_m == pytest.approx(0.07, abs=2e-6)
    assert fb.elongation_m == pytest.approx(0.07, abs=2e-6)
    # Excursions from the encoders are the model's tendon excursions (nominal rig: no slack, exact
    # spools), to encoder and DBC resolution.
    np.testing.assert_allclose(fb.tendon_excursions_m, truth.tendon_excursions_m, atol=3e-6)
    assert truth.tendon_excursions_m[0] < -1e-3 < 1e-3 < truth.tendon_excursions_m[2]
    # The plant bends towards the pulled tendons (0 deg = +x, 90 deg = +y).
    assert truth.tip_position_m[0] > 0.003 and truth.tip_position_m[1] > 0.001
    np.testing.assert_allclose(truth.tau, [6.0, 2.5, 0.07], atol=1e-3)
    for node in fb.nodes:
        assert node.last_seen_ns is not None and sim.clock.now_ns() - node.last_seen_ns <= 2_000_000
        assert node.frames_missed == 0


def test_tension_loop_is_lagged_and_rate_limited():
    rig = RigParameters(load_cell_noise_n=0.0, tension_rate_limit_n_per_s=100.0, tension_time_constant_s=0.02)
    with SimulatedRig(rig) as sim:
        sim.driver.enable()
        seen = []

        def step(t_ns):
            seen.append((t_ns, sim.emulator.truth().tensions_n[1]))
            return np.array([0.0, 20.0, 0.0, 0.0]), 0.08

        sim.run(0.6, step)
        t = np.array([s[0] for s in seen]) * 1e-9
        tension = np.array([s[1] for s in seen])
        rate = np.diff(tension) / np.diff(t)
        assert rate.max() <= 100.0 * 1.001          # never faster than the rate limit
        assert tension[len(t) // 4] < 20.0 * 0.9     # still ramping after 0.15 s
        assert tension[-1] == pytest.approx(20.0, abs=0.05)


def test_frame_hook_sees_every_frame_and_counts_agree(sim):
    log = []
    sim.driver.frame_hook = lambda t_ns, direction, frame: log.append((t_ns, direction, frame.arbitration_id))
    sim.driver.enable()
    sim.run(0.3, lambda t: (np.array([1.0, 1.0, 1.0, 1.0]), 0.08))
    sim.clock.advance(1_000_000)  # let the emulator drain what the host sent last
    sim.driver.poll()
    host, emu = sim.driver.counters, sim.emulator.counters
    assert sum(d == TX for _, d, _ in log) == host.frames_sent == emu.frames_received
    assert sum(d == RX for _, d, _ in log) == host.frames_received == emu.frames_sent
    assert host.unknown_frames == host.malformed_frames == emu.unknown_frames == emu.malformed_frames == 0
    times = [t for t, _, _ in log]
    assert times == sorted(times)


def _listener(sim):
    return open_bus("virtual", sim.channel)


@pytest.mark.parametrize("tensions,length,match", [
    ([70.01, 0, 0, 0], 0.08, "tendon 0"),
    ([0, -0.01, 0, 0], 0.08, "tendon 1"),
    ([0, 0, math.nan, 0], 0.08, "tendon 2"),
    ([0, 0, 0, math.inf], 0.08, "tendon 3"),
    ([1, 1, 1, 1], 0.1000001, "elongation"),
    ([1, 1, 1, 1], 0.0249, "elongation"),
    ([1, 1, 1], 0.08, "shape"),
])
def test_out_of_limit_setpoints_raise_before_anything_is_sent(sim, tensions, length, match):
    spy = _listener(sim)
    try:
        sent = sim.driver.counters.frames_sent
        with pytest.raises(LimitError, match=match):
            sim.driver.send_setpoints(np.array(tensions, dtype=float), length)
        assert sim.driver.counters.frames_sent == sent
        assert spy.recv(timeout=0.0) is None
    finally:
        spy.shutdown()


def test_strict_dbc_encoding_backs_up_a_robot_with_wider_limits():
    # A robot file claiming 150 N passes crhil's own check but not the DBC's 100 N range.
    wide = RobotParameters(max_tension_n=150.0)
    with SimulatedRig(robot=wide) as sim:
        spy = _listener(sim)
        try:
            with pytest.raises(LimitError, match="TensionSetpoint"):
                sim.driver.send_setpoints(np.array([120.0, 0, 0, 0]), 0.08)
            assert spy.recv(timeout=0.0) is None
        finally:
            spy.shutdown()


def test_limit_edges_are_accepted_and_reach_the_drive(sim):
    sim.driver.enable()
    sim.run(0.05, lambda t: (np.array([70.0, 0.0, 0.0, 0.0]), 0.1))
    assert sim.emulator.truth().faults == (0, 0, 0, 0, 0)


def test_disable_ramps_tensions_to_zero(sim):
    sim.driver.enable()
    sim.run(0.3, lambda t: (np.array([10.0, 0, 0, 0]), 0.08))
    sim.driver.disable(timeout_s=0.5)
    sim.run(0.2)
    assert sim.emulator.truth().tensions_n.max() < 1e-3
    assert all(n.state is DriveState.DISABLED for n in sim.driver.feedback().nodes)


def test_codec_is_shared_so_units_live_only_in_the_dbc():
    # The host decodes what the emulator encodes with the same Codec: tension in N, payout in m.
    codec = Codec()
    frame = codec.encode("TendonFeedback1", {"Tension": 12.34, "Payout": -0.000123, "State": 2, "Counter": 3})
    assert codec.decode(frame).signals == pytest.approx({"Tension": 12.34, "Payout": -0.000123, "State": 2,
                                                         "Counter": 3})


def test_the_virtual_bus_delivers_copies_to_python_cans_own_virtual_buses():
    import can

    ours, theirs = open_bus("virtual", "lean-bus-test"), can.Bus(interface="virtual", channel="lean-bus-test")
    try:
        sent = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytearray(b"\x01\x02\x03"))
        ours.send(sent)
        sent.data[0] = 0xFF  # the sender's buffer, reused: what was sent stays sent
        got = theirs.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02\x03"
        assert got.is_rx and got.dlc == 3 and got.channel == "lean-bus-test"
        assert ours.recv(timeout=0) is None  # no echo of its own frame
        theirs.send(can.Message(arbitration_id=0x7FF, data=b"\x09"))
        back = ours.recv(timeout=0)
        assert back is not None and back.arbitration_id == 0x7FF and bytes(back.data) == b"\x09"
        # Filters still apply on the drain (the lean path is only for an unfiltered bus).
        ours.set_filters([{"can_id": 0x100, "can_mask": 0x7FF}])
        theirs.send(can.Message(arbitration_id=0x7FF, data=b""))
        assert ours.recv(timeout=0) is None
    finally:
        ours.shutdown()
        theirs.shutdown()
