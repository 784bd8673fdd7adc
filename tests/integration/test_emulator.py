"""The emulator's physics and sensors: branch following, snap-through, rig errors, calibration aid."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from crhil.clock import WallClock
from crhil.model import RobotParameters
from firmware_interface import (
    DriveState,
    Emulator,
    HostDriver,
    Plant,
    ReferenceLoad,
    RigParameters,
    SimulatedOperator,
    SimulatedRig,
    open_bus,
)
from firmware_interface.rig import STANDARD_GRAVITY_M_PER_S2


def test_plant_follows_its_branch_and_snaps_through(bar):
    # The bar's -x branch is a minimum; pulling the tendon harder folds it.
    start = bar.start
    plant = Plant(bar.robot, bar.world, tensions_n=np.array([start.tau[0], 0, 0, 0]),
                  length_m=start.tau[2], lambda_guess=np.array(start.lambda_guess))
    assert plant.state.tip_position_m[0] == pytest.approx(-0.00705, abs=1e-4)  # the -x branch
    assert plant.events == []
    tips = []
    for tension in np.arange(3.0, 12.0, 0.1):
        tips.append(plant.update(np.array([tension, 0, 0, 0]), start.tau[2]).tip_position_m[0])
    snaps = [e for e in plant.events if e.kind == "snap"]
    assert len(snaps) == 1 and snaps[0].cause == "fold"
    jump = np.abs(np.diff(tips))
    assert jump.max() > 0.015 and np.sort(jump)[-2] < 0.001  # one jump of centimetres, else smooth
    assert tips[-1] > 0.02
    # Hysteresis: coming back to the start actuation it stays on the branch it snapped to.
    for tension in np.arange(12.0, 2.95, -0.1):
        state = plant.update(np.array([tension, 0, 0, 0]), start.tau[2])
    assert len(plant.events) == 1
    assert state.tip_position_m[0] == pytest.approx(0.01361, abs=5e-4)  # the goal's branch
    assert state.converged


def test_a_rod_set_up_on_a_saddle_falls_to_a_minimum(scenario1):
    # Scenario 1's start is a saddle of the energy (Morse index 1): the rod
    # rolls round the ball onto the goal's branch, at the same actuation.
    from crhil.model import StaticsModel
    from crhil.model.stability import energy_j, stability

    start = scenario1.start
    plant = Plant(scenario1.robot, scenario1.world, tensions_n=np.array([start.tau[0], 0, 0, 0]),
                  length_m=start.tau[2], lambda_guess=np.array(start.lambda_guess))
    (snap,) = plant.events
    assert snap.kind == "snap" and snap.cause == "unstable: Morse index 1 (out-of-plane bending)"
    assert snap.tau_from == snap.tau_to == tuple(np.asarray(start.tau, dtype=float).tolist())
    assert plant.state.tip_position_m[0] == pytest.approx(0.0185, abs=5e-4)  # the goal's branch
    model = StaticsModel(scenario1.robot, scenario1.world)
    fallen = model.solve(plant.state.tau, plant.state.lam)
    saddle = model.solve(start.tau, start.lambda_guess)
    assert stability(model, fallen).morse_index == 0
    assert energy_j(model, fallen) < energy_j(model, saddle) - 0.01  # 0.086 J -> 0.061 J


def test_an_emulator_started_on_a_saddle_ends_on_the_minimum_within_a_few_cycles(scenario1):
    rig = RigParameters(world=scenario1.world, initial_length_m=0.08, load_cell_noise_n=0.0,
                        initial_tensions_n=(3.0, 0.0, 0.0, 0.0))
    with SimulatedRig(rig, lambda_guess=np.array(scenario1.start.lambda_guess)) as sim:
        sim.driver.enable()
        sim.run(0.02, lambda t: (np.array([3.0, 0, 0, 0]), 0.08))
        truth = sim.emulator.truth()
        assert truth.tip_position_m[0] == pytest.approx(0.0185, abs=5e-4)
        assert [e.cause for e in sim.emulator.plant_events] == ["unstable: Morse index 1 (out-of-plane bending)"]


def test_emulator_true_world_differs_from_the_hosts(bar):
    # The host plans in free space; the rig has the bar: the tip is where the true world puts it.
    rig = RigParameters(world=bar.world, initial_length_m=0.085, load_cell_noise_n=0.0)
    with SimulatedRig(rig, lambda_guess=np.array(bar.start.lambda_guess)) as sim:
        sim.driver.enable()
        sim.run(0.4, lambda t: (np.array([3.0, 0, 0, 0]), 0.085))
        truth = sim.emulator.truth()
        assert truth.tip_position_m[0] == pytest.approx(-0.00705, abs=2e-4)
        assert truth.plant_converged and sim.emulator.plant_events == ()


def test_load_cell_offset_gain_and_spool_radius_and_slack_show_in_feedback():
    rig = RigParameters(load_cell_offset_n=(0.3, -0.2, 0.0, 0.0), load_cell_gain=(1.05, 0.9, 1.0, 1.0),
                        spool_radius_m=(0.0055, 0.005, 0.005, 0.005), tendon_slack_m=(0.0, 0.0, 0.002, 0.0),
                        load_cell_noise_n=0.0)
    with SimulatedRig(rig) as sim:
        sim.driver.enable()
        sim.run(1.0, lambda t: (np.array([10.0, 10.0, 10.0, 0.0]), 0.08))
        fb, truth = sim.driver.feedback(), sim.emulator.truth()
        # The drives close their loops on their load cells: the readings reach
        # the setpoints, the true tensions are (setpoint - offset) / gain.
        np.testing.assert_allclose(fb.tensions_n[:3], 10.0, atol=0.006)
        np.testing.assert_allclose(truth.tensions_n[:3], [(10.0 - 0.3) / 1.05, (10.0 + 0.2) / 0.9, 10.0], atol=1e-3)
        # The firmware converts counts with the nominal radius: payout reads r_nom / r_true of the truth.
        assert fb.tendon_payouts_m[0] == pytest.approx(truth.spool_payout_m[0] * 0.005 / 0.0055, abs=2e-6)
        # The slack tendon wound in its 2 mm of slack before carrying load.
        assert truth.spool_payout_m[2] == pytest.approx(truth.tendon_excursions_m[2] - 0.002, abs=2e-6)
        assert fb.tendon_excursions_m[2] == pytest.approx(truth.tendon_excursions_m[2] - 0.002, abs=3e-6)
        # The untensioned tendon 3 still has its (zero) slack, tendon 1 none: payouts follow the geometry.
        assert fb.tendon_excursions_m[1] == pytest.approx(truth.tendon_excursions_m[1], abs=3e-6)


def test_reference_mass_for_load_cell_calibration_through_an_operator():
    rig = RigParameters(load_cell_offset_n=(0.0, 0.0, 0.4, 0.0), load_cell_gain=(1.0, 1.0, 1.1, 1.0),
                        load_cell_noise_n=0.0)
    with SimulatedRig(rig) as sim:
        operator = SimulatedOperator(sim.emulator)
        request = ReferenceLoad(tendon=2, mass_kg=2.0)
        assert "2.000 kg" in request.prompt() and request.force_n == pytest.approx(2.0 * STANDARD_GRAVITY_M_PER_S2)
        sim.run(0.1)
        assert sim.driver.feedback().tensions_n[2] == pytest.approx(0.4, abs=0.006)  # offset only
        operator.reference_load(request)
        sim.run(0.05)
        assert sim.driver.feedback().tensions_n[2] == pytest.approx(1.1 * request.force_n + 0.4, abs=0.006)
        operator.reference_load(ReferenceLoad(tendon=2, mass_kg=None))
        sim.run(0.05)
        assert sim.driver.feedback().tensions_n[2] == pytest.approx(0.4, abs=0.006)
        assert len(operator.requests) == 2


def test_zero_encoders_rereferences_payout_and_excursion():
    with SimulatedRig(RigParameters(load_cell_noise_n=0.0)) as sim:
        sim.driver.enable()
        sim.run(0.8, lambda t: (np.zeros(4), 0.09))
        assert sim.driver.feedback().tendon_payouts_m[0] == pytest.approx(0.01, abs=3e-6)
        assert sim.driver.feedback().tendon_excursions_m[0] == pytest.approx(0.0, abs=3e-6)
        sim.driver.zero_encoders()
        sim.run(0.8, lambda t: (np.zeros(4), 0.08))
        fb = sim.driver.feedback()
        assert fb.tendon_payouts_m[0] == pytest.approx(-0.01, abs=3e-6)
        assert fb.tendon_excursions_m[0] == pytest.approx(0.0, abs=3e-6)


def test_deterministic_on_the_simulated_clock():
    def run_once():
        with SimulatedRig(RigParameters(seed=11)) as sim:
            sim.emulator.set_drop_rate(0.05)
            sim.driver.enable()
            sim.run(0.3, lambda t: (np.array([2.0 + 1e-8 * t / 1e3, 0, 0, 1.0]), 0.08))
            return sim.driver.feedback().tensions_n.copy(), sim.emulator.counters

    (a, ca), (b, cb) = run_once(), run_once()
    np.testing.assert_array_equal(a, b)
    assert ca == cb


def test_real_time_thread_mode_on_the_wall_clock():
    clock = WallClock()
    host_bus, rig_bus = open_bus("virtual", "crhil-rt-test"), open_bus("virtual", "crhil-rt-test")
    try:
        with Emulator(rig_bus, clock, RigParameters(plant_rate_hz=100.0)) as emulator:
            driver = HostDriver(host_bus, RobotParameters(), clock, node_timeout_s=0.5)
            driver.enable(timeout_s=2.0)
            end = time.monotonic() + 0.4
            while time.monotonic() < end:
                driver.poll()
                driver.send_setpoints(np.array([4.0, 0, 0, 0]), 0.08)
                driver.heartbeat()
                clock.sleep_until(clock.now_ns() + 5_000_000)
            driver.poll()
            driver.check_liveness()
            assert emulator.truth().tensions_n[0] == pytest.approx(4.0, abs=0.05)
            assert all(n.state is DriveState.ENABLED for n in driver.feedback().nodes)
            driver.close()
    finally:
        host_bus.shutdown()
        rig_bus.shutdown()


class _StallingClock(WallClock):
    """The wall clock, whose next sleep after ``stall()`` overruns by ``stall_s`` (a descheduled emulator)."""

    def __init__(self, stall_s: float) -> None:
        super().__init__(spin_ns=0)
        self.stall_s = stall_s
        self._stall = threading.Event()
        self.stalled = threading.Event()

    def stall(self) -> None:
        self._stall.set()

    def sleep_until(self, t_ns: int) -> None:
        super().sleep_until(t_ns)
        if self._stall.is_set() and not self.stalled.is_set():
            time.sleep(self.stall_s)
            self.stalled.set()


def test_an_emulator_that_stalls_does_not_blame_the_host_for_the_gap():
    # The host keeps talking while the emulator's thread is held off for
    # longer than the watchdog timeout; the frames wait in the socket. Read
    # when the emulator resumes, they are the host's latest word: no drive
    # may fault for a silence the host never kept.
    rig = RigParameters(plant_rate_hz=100.0)
    clock = _StallingClock(stall_s=2 * rig.watchdog_timeout_s)
    host_bus, rig_bus = open_bus("virtual", "crhil-stall-test"), open_bus("virtual", "crhil-stall-test")
    try:
        with Emulator(rig_bus, clock, rig) as emulator:
            driver = HostDriver(host_bus, RobotParameters(), WallClock(), node_timeout_s=2.0)
            driver.enable(timeout_s=2.0)

            def talk(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    driver.poll()
                    driver.send_setpoints(np.array([4.0, 0, 0, 0]), 0.08)
                    driver.heartbeat()
                    # Well inside the watchdog, and sparse enough that no
                    # frame lands between the emulator's ticks after the stall.
                    time.sleep(0.025)

            talk(0.1)
            clock.stall()
            talk(clock.stall_s + 0.1)  # the host talks on through the stall
            assert clock.stalled.is_set()
            talk(0.2)
            driver.poll()
            states = [n.state for n in driver.feedback().nodes]
            assert all(s is DriveState.ENABLED for s in states), states
            assert emulator.counters.frames_received > 0
            driver.close()
    finally:
        host_bus.shutdown()
        rig_bus.shutdown()


def test_feedback_is_nan_until_heard_and_frozen():
    with SimulatedRig() as sim:
        fb = sim.driver.feedback()
        assert np.isnan(fb.tensions_n).all() and math.isnan(fb.elongation_m) and not fb.all_heard
        with pytest.raises(ValueError):
            fb.tensions_n[0] = 1.0
        sim.run(0.1, check=False)
        assert sim.driver.feedback().all_heard


def test_emulated_rig_snaps_through_when_the_host_pulls_past_the_fold(bar):
    rig = RigParameters(world=bar.world, load_cell_noise_n=0.0, initial_length_m=0.085,
                        initial_tensions_n=(3.0, 0.0, 0.0, 0.0))
    with SimulatedRig(rig, lambda_guess=np.array(bar.start.lambda_guess)) as sim:
        sim.driver.enable()
        start_ns = sim.clock.now_ns()

        def ramp(t_ns):  # 3 N -> 7 N at 10 N/s, within the robot's rate limit
            tension = min(3.0 + 10.0 * (t_ns - start_ns) * 1e-9, 7.0)
            return np.array([tension, 0.0, 0.0, 0.0]), 0.085

        sim.run(0.1, ramp)
        assert sim.emulator.truth().tip_position_m[0] < 0
        sim.run(0.4, ramp)
        events = sim.emulator.plant_events
        assert [(e.kind, e.cause) for e in events] == [("snap", "fold")]
        assert 4.5 < events[0].tau_to[0] < 5.2
        assert sim.emulator.truth().tip_position_m[0] > 0.013
