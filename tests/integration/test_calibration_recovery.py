"""Each routine recovers the emulated rig's known, non-nominal parameters.

The main run goes through the console script, ``crhil calibrate all --sim
--rig RIG.toml --fast``, on a rig whose load cells, spools, slack and
backbone (EI 20 % low) are all off, with load-cell noise of 0.02 N and
16-bit spool encoders. EI 20 % high and a stage home offset (which the
emulator has no key for; a bus shim between the stage and the bus adds it)
run single routines through the Python API.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from calibration import Calibration, CalibrationSettings, load_calibration, run_calibration
from crhil.clock import SimulatedClock
from crhil.model import RobotParameters
from firmware_interface import (
    Codec,
    Emulator,
    HostDriver,
    LocalSimControl,
    RigParameters,
    SimulatedOperator,
    SimulatedRig,
    open_bus,
)
from firmware_interface.protocol import FrameStatus

NOMINAL = RobotParameters()
RIG_TOML = """\
[rig]
load_cell_offset_n = [0.3, -0.25, 0.12, -0.4]
load_cell_gain = [1.03, 0.97, 1.05, 0.955]
load_cell_noise_n = 0.02
spool_radius_m = [0.0051, 0.0049, 0.00505, 0.00497]
nominal_spool_radius_m = 0.005
tendon_slack_m = [0.001, 0.002, 0.0, 0.0015]
slack_taut_tension_n = 0.5
seed = 7

[rig.robot]
youngs_modulus_pa = 40.0e9
"""
OFFSET = np.array([0.3, -0.25, 0.12, -0.4])
GAIN = np.array([1.03, 0.97, 1.05, 0.955])
RADIUS = np.array([0.0051, 0.0049, 0.00505, 0.00497])
SLACK = np.array([0.001, 0.002, 0.0, 0.0015])
TRUE_EI = 40.0e9 * np.pi * 1e-12 / 4


@pytest.fixture(scope="module")
def calibrated(run_crhil, tmp_path_factory):
    d = tmp_path_factory.mktemp("calibrate")
    (d / "rig.toml").write_text(RIG_TOML)
    out = d / "calibration.toml"
    proc = run_crhil("calibrate", "all", "--sim", "--rig", d / "rig.toml", "--fast", "-o", out, "--json",
                     timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    # The benchmark figure the issue asks for (not an assertion on speed).
    print(f"\ncrhil calibrate all --sim --fast: {summary['clock_s']:.1f} s simulated, {summary['wall_s']:.1f} s wall; "
          f"per routine {summary['routine_clock_s']}")
    return summary, load_calibration(out, NOMINAL)


def test_all_routines_run_and_fit_within_a_minute_of_simulated_time(calibrated):
    summary, cal = calibrated
    assert summary["routines"] == ["tare", "gain", "slack", "spool", "homing", "stiffness"]
    assert cal.routines == tuple(summary["routines"])
    assert summary["clock"] == "simulated" and summary["clock_s"] < 60.0


def test_tare_recovers_the_load_cell_offsets(calibrated):
    cal = calibrated[1]
    np.testing.assert_allclose(cal.load_cell_offset_n, OFFSET, atol=0.05)
    np.testing.assert_allclose(cal.load_cell_offset_n, OFFSET, atol=0.02)  # in fact
    noise = np.array(cal.records["tare"].values["noise_std_n"])
    np.testing.assert_allclose(noise, 0.02, rtol=0.35)  # the noise is measured too


def test_gain_recovers_the_load_cell_gains(calibrated):
    cal = calibrated[1]
    np.testing.assert_allclose(cal.load_cell_gain, GAIN, rtol=0.005)
    np.testing.assert_allclose(cal.load_cell_gain, GAIN, rtol=0.001)


def test_spool_recovers_the_spool_radii(calibrated):
    cal = calibrated[1]
    np.testing.assert_allclose(cal.spool_radius_m, RADIUS, rtol=0.005)
    np.testing.assert_allclose(cal.spool_radius_m, RADIUS, rtol=0.0005)
    std = np.array(cal.records["spool"].values["spool_radius_std_m"])
    assert np.all(std > 0) and np.all(np.abs(cal.spool_radius_m - RADIUS) < 6 * std + 1e-7)


def test_slack_recovers_each_tendons_slack_and_take_up(calibrated):
    cal = calibrated[1]
    np.testing.assert_allclose(cal.tendon_slack_m, SLACK, atol=20e-6)  # 1 % of 2 mm
    slack_tendons = SLACK > 0
    np.testing.assert_allclose(cal.slack_take_up_tension_n[slack_tendons], 0.5, atol=0.1)


def test_homing_finds_no_offset_on_a_rig_without_one(calibrated):
    v = calibrated[1].records["homing"].values
    assert abs(v["offset_m"]) < 25e-6 and 0 < v["offset_std_m"] < 25e-6


def test_stiffness_recovers_ei_twenty_percent_low(calibrated):
    cal = calibrated[1]
    v = cal.records["stiffness"].values
    assert cal.bending_stiffness_n_m2 == pytest.approx(TRUE_EI, rel=0.02)
    assert cal.bending_stiffness_n_m2 == pytest.approx(TRUE_EI, rel=0.002)
    assert v["residual_rms_m"] < 20e-6 and v["bending_stiffness_std_n_m2"] > 0
    assert cal.corrected_robot(NOMINAL).youngs_modulus_pa == pytest.approx(40e9, rel=0.002)


def test_calibration_brings_open_loop_motion_to_the_model(calibrated):
    """Commanding a pose on the mis-parameterized rig: the tip lands where the model says only when calibrated."""
    from crhil.model import StaticsModel, World

    cal = calibrated[1]
    # The same rig as RIG_TOML.
    rig = RigParameters(robot=replace(NOMINAL, youngs_modulus_pa=40e9), load_cell_offset_n=tuple(OFFSET),
                        load_cell_gain=tuple(GAIN), spool_radius_m=tuple(RADIUS), tendon_slack_m=tuple(SLACK),
                        load_cell_noise_n=0.02, seed=7)
    tau = np.array([12.0, -6.0, 0.07])
    wanted = NOMINAL.tendon_tensions(tau)

    def tip_error(calibration: Calibration) -> float:
        model = StaticsModel(calibration.corrected_robot(NOMINAL), World())
        eq = model.solve(tau)
        with SimulatedRig(rig, robot=NOMINAL) as sim:
            sim.run(0.1)
            sim.driver.enable()
            start = sim.clock.now_ns()
            sim.run(1.5, lambda t: calibration.setpoints_to_drive(
                wanted * min(1.0, (t - start) * 1e-9 / 0.8), tau[2]))
            tip = sim.control.truth().tip_position_m
        return float(np.linalg.norm(tip - eq.tip_position_m))

    without, with_cal = tip_error(Calibration.nominal(NOMINAL)), tip_error(cal)
    print(f"\nopen-loop tip error at tau = {tau.tolist()}: {without * 1e3:.2f} mm uncalibrated, "
          f"{with_cal * 1e3:.3f} mm calibrated")
    assert with_cal < 0.1e-3 < 2e-3 < without


def test_stiffness_recovers_ei_twenty_percent_high():
    true = replace(NOMINAL, youngs_modulus_pa=60e9)
    rig = RigParameters(robot=true, load_cell_noise_n=0.02, seed=11)
    with SimulatedRig(rig, robot=NOMINAL) as sim:
        run = run_calibration(sim.driver, sim.clock, ["stiffness"], operator=SimulatedOperator(sim.control),
                              base=Calibration.nominal(NOMINAL))
    assert run.calibration.bending_stiffness_n_m2 == pytest.approx(true.stiffness_diag[0], rel=0.02)
    assert run.calibration.bending_stiffness_n_m2 == pytest.approx(true.stiffness_diag[0], rel=0.002)
    assert run.calibration.routines == ("stiffness",)


class StageOffsetBus:
    """The stage's position encoder homed ``offset_m`` off: it reports true + offset and moves to setpoint - offset.

    Sits between the emulator and its bus (the emulator has no home-offset
    parameter), rewriting the stage's frames with the real codec.
    """

    def __init__(self, bus, offset_m: float) -> None:
        self.bus, self.offset_m, self.codec = bus, offset_m, Codec()

    def recv(self, timeout=None):
        frame = self.bus.recv(timeout)
        if frame is not None:
            decoded = self.codec.decode(frame)
            if decoded.status is FrameStatus.OK and decoded.name == "ElongationSetpoint":
                s = dict(decoded.signals)
                s["Length"] = s["Length"] - self.offset_m
                frame = self.codec.encode("ElongationSetpoint", s)
        return frame

    def send(self, frame, timeout=None):
        decoded = self.codec.decode(frame)
        if decoded.status is FrameStatus.OK and decoded.name == "ElongationFeedback":
            s = dict(decoded.signals)
            s["Position"] = s["Position"] + self.offset_m
            frame = self.codec.encode("ElongationFeedback", s)
        self.bus.send(frame)


@pytest.mark.parametrize("offset_m", [1.5e-3, -0.8e-3])
def test_homing_recovers_a_stage_home_offset(offset_m):
    clock = SimulatedClock()
    channel = f"calibration-home-{os.getpid()}-{offset_m}"
    host_bus, rig_bus = open_bus("virtual", channel), open_bus("virtual", channel)
    rig = RigParameters(load_cell_noise_n=0.02, spool_radius_m=(0.0051, 0.0049, 0.005, 0.005), seed=5)
    emulator = Emulator(StageOffsetBus(rig_bus, offset_m), clock, rig).start()
    try:
        with HostDriver(host_bus, NOMINAL, clock) as driver:
            run = run_calibration(driver, clock, ["homing"], operator=SimulatedOperator(LocalSimControl(emulator)),
                                  base=Calibration.nominal(NOMINAL), settings=CalibrationSettings())
    finally:
        emulator.close()
        host_bus.shutdown()
        rig_bus.shutdown()
    v = run.calibration.records["homing"].values
    assert run.calibration.elongation_offset_m == pytest.approx(offset_m, abs=25e-6)
    assert abs(v["offset_m"] - offset_m) < 5 * v["offset_std_m"] + 2e-6
    # Applied, it puts the rod at the true length asked for.
    assert run.calibration.setpoints_to_drive(np.zeros(4), 0.05)[1] == pytest.approx(0.05 + v["offset_m"])
