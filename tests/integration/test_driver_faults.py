"""Watchdog, liveness, faults, injected transport faults and malformed frames."""

from __future__ import annotations

import can
import numpy as np
import pytest

from crhil.errors import DriverFaultError, DriverTimeoutError, ForeignFrameError, LimitError
from firmware_interface import Codec, DriveState, FaultCode, RigParameters, SimulatedRig, open_bus
from firmware_interface.driver import TX

HOLD = (np.array([5.0, 0.0, 5.0, 0.0]), 0.08)


def hold(t_ns):
    return HOLD


@pytest.fixture
def sim():
    with SimulatedRig(RigParameters(watchdog_timeout_s=0.25)) as s:
        s.driver.enable()
        s.run(0.2, hold)
        yield s


def _step_until(sim, predicate, limit_s, step_ns=100_000):
    end = sim.clock.now_ns() + round(limit_s * 1e9)
    while sim.clock.now_ns() < end:
        if predicate():
            return sim.clock.now_ns()
        sim.clock.advance(step_ns)
    return None


def test_watchdog_trips_within_its_timeout_when_the_host_goes_quiet(sim):
    last_host_frame_ns = sim.clock.now_ns()  # run() sends its last frames right before its last sleep
    last_host_frame_ns -= 2_000_000
    tripped = _step_until(sim, lambda: FaultCode.WATCHDOG in sim.control.truth().faults, 1.0)
    assert tripped is not None
    timeout_ns = round(sim.rig.watchdog_timeout_s * 1e9)
    assert timeout_ns <= tripped - last_host_frame_ns <= timeout_ns + 2 * sim.rig.tick_ns
    assert set(sim.control.truth().faults) == {FaultCode.WATCHDOG}
    # Safe state: tensions ramp to zero; the host hears the fault frame with node and code.
    sim.idle(0.2)
    assert sim.control.truth().tensions_n.max() < 1e-6
    with pytest.raises(DriverFaultError) as info:
        sim.driver.poll()
    assert info.value.code == FaultCode.WATCHDOG and info.value.node == "tendon0"
    assert "also" in str(info.value) and "elongation" in str(info.value)
    # Each fault is raised once; the state stays visible in feedback.
    sim.driver.poll()
    assert all(n.state is DriveState.FAULT and n.fault_code == FaultCode.WATCHDOG
               for n in sim.driver.feedback().nodes)


def test_watchdog_tolerates_a_python_stall_of_tens_of_ms(sim):
    sim.idle(0.08)             # the host stalls 80 ms
    sim.run(0.2, hold)         # and catches up: no fault, no timeout
    assert sim.control.truth().faults == (0,) * 5
    assert all(n.state is DriveState.ENABLED for n in sim.driver.feedback().nodes)


def test_faulted_drive_needs_clear_before_enable(sim):
    sim.idle(0.4)
    with pytest.raises(DriverFaultError):
        sim.driver.poll()
    with pytest.raises(DriverFaultError, match="clear the fault"):
        sim.driver.enable()
    sim.driver.clear_faults()
    sim.driver.enable()
    sim.run(0.1, hold)
    assert all(s is DriveState.ENABLED for s in sim.control.truth().states)


def test_host_detects_a_silent_node_within_its_timeout(sim):
    sim.control.silence("tendon2")
    silenced_ns = sim.clock.now_ns()
    detected = None
    for _ in range(200):
        try:
            sim.run(0.002, hold)
        except DriverTimeoutError as exc:
            detected = sim.clock.now_ns()
            message = str(exc)
            break
    assert detected is not None
    timeout_ns = sim.driver.node_timeout_ns
    assert timeout_ns < detected - silenced_ns <= timeout_ns + 4_000_000
    assert "tendon2" in message and "tendon1" not in message and "elongation" not in message
    # The node comes back: liveness recovers.
    sim.control.silence("tendon2", False)
    sim.idle(0.003)
    sim.run(0.05, hold)


def test_never_heard_nodes_time_out():
    with SimulatedRig() as sim:
        sim.control.stop()  # the rig never boots
        sim.idle(0.2)
        with pytest.raises(DriverTimeoutError, match="never heard"):
            sim.driver.check_liveness()
        with pytest.raises(DriverTimeoutError, match="ENABLED"):
            sim.driver.enable(timeout_s=0.1)


def _inject(sim, name, signals):
    bus = open_bus("virtual", sim.channel)
    try:
        bus.send(Codec().encode(name, signals))
    finally:
        bus.shutdown()


def test_drive_limit_fault_reaches_the_host_with_node_and_code(sim):
    # Someone else on the bus commands 90 N: inside the DBC, outside the drive's 70 N.
    _inject(sim, "TensionSetpoint", {"Tension0": 5.0, "Tension1": 90.0, "Tension2": 5.0, "Tension3": 0.0,
                                     "Counter": 200})
    sim.clock.advance(3_000_000)
    with pytest.raises(DriverFaultError) as info:
        sim.driver.poll()
    assert (info.value.node, info.value.code) == ("tendon1", FaultCode.SETPOINT_LIMIT)
    assert "limit" in info.value.reason
    assert sim.control.truth().tensions_n[1] < 1e-6
    assert sim.driver.counters.foreign_frames == 1


def test_elongation_limit_fault(sim):
    _inject(sim, "ElongationSetpoint", {"Length": 0.15, "Counter": 0})
    sim.clock.advance(3_000_000)
    with pytest.raises(DriverFaultError) as info:
        sim.driver.poll()
    assert (info.value.node, info.value.code) == ("elongation", FaultCode.SETPOINT_LIMIT)
    assert sim.control.truth().length_m == pytest.approx(0.08, abs=1e-6)


def test_driver_reset_is_reported_as_a_fault(sim):
    sim.control.reset("tendon3")
    with pytest.raises(DriverFaultError) as info:
        sim.run(0.2, hold)
    assert (info.value.node, info.value.code) == ("tendon3", FaultCode.RESET)
    assert "boot count 0 -> 1" in str(info.value)
    assert sim.control.truth().states[3] is DriveState.DISABLED


def test_estop_is_immediate_and_not_reported_back_as_a_fault(sim):
    sim.driver.estop()
    sim.run(0.05)
    assert all(s is DriveState.ESTOP for s in sim.control.truth().states)
    assert sim.control.truth().tensions_n.max() < 0.05
    sim.driver.clear_faults()
    sim.driver.enable()


def test_stuck_load_cell_freezes_the_reading_only(sim):
    sim.control.stick_sensor(0)
    sim.run(0.01, hold)
    before = sim.driver.feedback().tensions_n[0]
    assert before == pytest.approx(5.0, abs=0.03)
    sim.run(0.3, lambda t: (np.array([15.0, 0.0, 5.0, 0.0]), 0.08))
    assert sim.control.truth().tensions_n[0] == pytest.approx(15.0, abs=0.01)
    assert sim.driver.feedback().tensions_n[0] == pytest.approx(before, abs=1e-9)
    sim.control.stick_sensor(0, False)
    sim.run(0.01, lambda t: (np.array([15.0, 0.0, 5.0, 0.0]), 0.08))
    assert sim.driver.feedback().tensions_n[0] == pytest.approx(15.0, abs=0.05)


def test_transport_delay_delays_the_response(sim):
    def first_response(delay_s):
        sim.control.set_delay(delay_s)
        sim.run(0.1, hold)
        start = sim.clock.now_ns()
        for _ in range(100):
            sim.run(0.002, lambda t: (np.array([8.0, 0.0, 5.0, 0.0]), 0.08))
            if sim.driver.feedback().tensions_n[0] > 5.1:
                return (sim.clock.now_ns() - start) / 1e9
        return None

    quick = first_response(0.0)
    sim.run(0.2, hold)
    slow = first_response(0.02)
    assert quick is not None and slow is not None
    assert slow - quick >= 0.035  # 20 ms each way


def test_unknown_and_wrong_length_frames_are_counted_and_ignored(sim):
    bus = open_bus("virtual", sim.channel)
    try:
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x00" * 8, is_extended_id=True))
        bus.send(can.Message(arbitration_id=0x180, data=b"\xff" * 8, is_extended_id=False))  # long feedback
        bus.send(can.Message(arbitration_id=0x700, data=b"", is_extended_id=False))  # empty status
    finally:
        bus.shutdown()
    sim.run(0.1, hold)
    host, emu = sim.driver.counters, sim.control.counters()
    assert host.unknown_frames == 2 and host.malformed_frames == 2
    assert emu.unknown_frames == 2 and emu.malformed_frames == 2


def test_a_frame_with_the_hosts_own_id_is_a_stranger_even_when_malformed(sim):
    # Only the host sends 0x100: a short one from someone else is counted and raised, not ignored.
    bus = open_bus("virtual", sim.channel)
    try:
        bus.send(can.Message(arbitration_id=0x100, data=b"\xff\xff\xff", is_extended_id=False))
    finally:
        bus.shutdown()
    with pytest.raises(ForeignFrameError, match="0x100 \\(TensionSetpoint, 3 bytes\\), which only this host sends"):
        sim.run(0.1, hold)
    assert sim.driver.counters.malformed_frames == 1
    # Nothing else changed: still enabled, still tracking, no fault.
    assert sim.control.truth().faults == (0,) * 5
    np.testing.assert_allclose(sim.control.truth().tensions_n, HOLD[0], atol=1e-3)


def test_five_percent_drops_never_command_out_of_limits_and_liveness_stays_right():
    rig = RigParameters(seed=3)
    sent = []

    def hook(t_ns, direction, frame):
        if direction == TX:
            sent.append(frame)

    with SimulatedRig(rig, frame_hook=hook) as sim:
        sim.control.set_drop_rate(0.05)
        sim.driver.enable()
        rng = np.random.default_rng(7)
        walk = np.array([10.0, 10.0, 10.0, 10.0, 0.08])
        refused = 0
        for _ in range(1000):  # 2 s at 500 Hz, setpoints random-walking into the limits and beyond
            walk += rng.normal(0.0, [2.0, 2.0, 2.0, 2.0, 0.002])
            try:
                sim.driver.send_setpoints(walk[:4], walk[4])
            except LimitError:
                refused += 1
                walk[:4] = np.clip(walk[:4], 0.0, 70.0)
                walk[4] = np.clip(walk[4], 0.025, 0.1)
            sim.driver.heartbeat()
            sim.clock.advance(2_000_000)
            sim.driver.poll()            # no fault: the drives never saw a bad setpoint
            sim.driver.check_liveness()  # no false timeout despite lost frames
        assert refused > 20
        codec = Codec()
        for frame in sent:
            d = codec.decode(frame)
            if d.name == "TensionSetpoint":
                assert all(0.0 <= d.signals[f"Tension{i}"] <= 70.0 for i in range(4))
            elif d.name == "ElongationSetpoint":
                assert 0.025 <= d.signals["Length"] <= 0.1
        truth = sim.control.truth()
        assert truth.faults == (0,) * 5 and truth.tensions_n.max() <= 70.0
        emu = sim.control.counters()
        assert emu.dropped_received > 0 and emu.dropped_sent > 0
        # The host's count of missing feedback frames matches what was really dropped.
        missed = sum(n.frames_missed for n in sim.driver.feedback().nodes)
        feedback_sent = 5 * 1000
        assert 0.03 * feedback_sent < missed < 0.07 * feedback_sent
        assert missed <= emu.dropped_sent
        # A node that really dies is still found within the timeout under the same drops.
        sim.control.silence("elongation")
        with pytest.raises(DriverTimeoutError, match="elongation"):
            for _ in range(100):
                sim.driver.heartbeat()
                sim.driver.send_setpoints(np.clip(walk[:4], 0, 70), float(np.clip(walk[4], 0.025, 0.1)))
                sim.clock.advance(2_000_000)
                sim.driver.poll()
                sim.driver.check_liveness()
