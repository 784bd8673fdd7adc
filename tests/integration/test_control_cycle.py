"""The control cycle on its own: the drives' feedback in, checked setpoints out, every refusal before a frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crhil.clock import SimulatedClock
from crhil.execution.control import ActiveTrajectory, ControlCycle, CycleStop
from crhil.model import RobotParameters
from crhil.trajectory import MotionState, plan_trajectory
from firmware_interface import HostDriver, open_bus
from firmware_interface.protocol import Codec, HostState


class _Log:
    def __init__(self) -> None:
        self.records: list[tuple[str, int, dict]] = []

    def write(self, topic, t_ns, payload) -> None:  # type: ignore[no-untyped-def]
        self.records.append((topic, t_ns, payload))


@pytest.fixture()
def rig(request):
    channel = f"control-cycle-{request.node.name}"
    host, drives = open_bus("virtual", channel), open_bus("virtual", channel)
    robot = RobotParameters()
    clock = SimulatedClock()
    driver = HostDriver(host, robot, clock)
    log = _Log()
    cycle = ControlCycle(driver=driver, robot=robot, clock=clock, log=log,
                         start=MotionState.at_rest(np.array([0.0, 0.0, 0.06])))
    yield cycle, drives, log, robot
    host.shutdown()
    drives.shutdown()


def _drain(bus) -> list:  # type: ignore[no-untyped-def]
    codec, out = Codec(), []
    while (frame := bus.recv(timeout=0.0)) is not None:
        out.append(codec.decode(frame))
    return out


def _feedback(bus, tensions, length_m=0.06, state=2, counter=0) -> None:  # type: ignore[no-untyped-def]
    codec = Codec()
    for i, t in enumerate(tensions):
        bus.send(codec.encode(f"TendonFeedback{i}", {"Tension": t, "Payout": 0.001 * i, "State": state,
                                                      "Counter": counter}))
    bus.send(codec.encode("ElongationFeedback", {"Position": length_m, "State": state, "Counter": counter}))


def test_a_cycle_reads_checks_samples_and_sends_one_setpoint_and_a_heartbeat(rig) -> None:
    cycle, drives, log, robot = rig
    _feedback(drives, [1.0, 2.0, 3.0, 4.0])
    tensions, excursions, length = cycle.read()
    assert tensions.tolist() == [1.0, 2.0, 3.0, 4.0] and length == pytest.approx(0.06)
    assert cycle.max_tension_n == 4.0
    traj = plan_trajectory(np.array([[0.0, 0.0, 0.06], [5.0, -3.0, 0.065]]), robot)
    active = ActiveTrajectory(traj, 0)
    setpoint = cycle.follow(active, int(traj.duration_s * 1e9))
    frames = _drain(drives)
    assert [f.name for f in frames] == ["TensionSetpoint", "ElongationSetpoint", "HostHeartbeat"]
    sent = [frames[0].signals[f"Tension{i}"] for i in range(4)]
    assert sent == pytest.approx(setpoint.tensions_n.tolist(), abs=0.005)
    assert frames[1].signals["Length"] == pytest.approx(0.065, abs=1e-6)
    assert frames[2].signals["HostState"] == HostState.RUNNING
    topics = [t for t, _, _ in log.records]
    assert topics == ["/feedback", "/setpoints"]
    # The state a ramp-down would start from is the setpoint sent.
    assert cycle.state().position == pytest.approx(setpoint.tau)


@pytest.mark.parametrize("tensions, length", [
    ([1.0, 2.0, math.nan, 0.0], 0.06),
    ([1.0, -0.01, 0.0, 0.0], 0.06),
    ([1.0, 2.0, 0.0, 70.01], 0.06),
    ([1.0, 2.0, 0.0, 0.0], 0.0249),
    ([1.0, 2.0, 0.0, 0.0], math.inf),
])
def test_a_setpoint_outside_the_limits_stops_the_cycle_before_any_frame(rig, tensions, length) -> None:
    cycle, drives, log, robot = rig

    class Setpoint:
        time_s = 0.0
        tau = np.array([0.0, 0.0, 0.06])
        velocity = acceleration = np.zeros(3)
        tensions_n = np.array(tensions)
        elongation_m = length

    assert robot.max_tension_n == 70.0 and robot.min_length_m == 0.025
    with pytest.raises(CycleStop) as stop:
        cycle.send(Setpoint())
    assert stop.value.reason == "limit_breach" and "outside the robot's limits" in stop.value.message
    assert _drain(drives) == [] and cycle.limit_violations == 1 and cycle.last_setpoint is None


def test_an_overload_and_a_non_finite_reading_stop_the_cycle(rig) -> None:
    cycle, drives, _, robot = rig
    _feedback(drives, [1.0, 2.0, robot.max_tension_n + 1.5, 0.0])
    with pytest.raises(CycleStop) as stop:
        cycle.read()
    assert stop.value.reason == "limit_breach" and cycle.limit_violations == 1
    _feedback(drives, [1.0, 2.0, 3.0, 0.0], length_m=0.06, counter=1)
    cycle.read()
    cycle.driver._tensions[1] = math.nan  # a corrupt reading (the drives' frames cannot carry NaN)
    with pytest.raises(CycleStop) as stop:
        cycle.read()
    assert stop.value.reason == "bad_feedback"
