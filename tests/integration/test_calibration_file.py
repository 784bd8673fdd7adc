"""The calibration file and its corrections: format, refusal, and the per-cycle maths against the emulator."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from calibration import Calibration, exact_calibration, load_calibration, write_calibration
from calibration.fitting import fit_hinge, fit_home_offset, fit_stiffness
from crhil.errors import ConfigError
from crhil.model import RobotParameters, StaticsModel, World
from firmware_interface import RigParameters, SimulatedRig

NOMINAL = RobotParameters()
RIG = RigParameters(
    robot=replace(NOMINAL, youngs_modulus_pa=40e9),
    load_cell_offset_n=(0.3, -0.25, 0.12, -0.4), load_cell_gain=(1.03, 0.97, 1.05, 0.95),
    load_cell_noise_n=0.0, spool_radius_m=(0.0051, 0.0049, 0.00505, 0.00497),
    tendon_slack_m=(0.001, 0.002, 0.0, 0.0015))


def test_file_round_trips_exactly(tmp_path):
    cal = exact_calibration(RIG, NOMINAL)
    path = write_calibration(cal, tmp_path / "cal.toml")
    text = path.read_text()
    assert "schema_version = 1" in text and 'crhil_version = "0.1.0"' in text and "[stiffness]" in text
    back = load_calibration(path, NOMINAL)
    assert back.routines == ("tare", "gain", "slack", "spool", "homing", "stiffness")
    np.testing.assert_array_equal(back.load_cell_gain, cal.load_cell_gain)
    np.testing.assert_array_equal(back.encoder_scale, cal.encoder_scale)
    assert back.bending_stiffness_n_m2 == cal.bending_stiffness_n_m2
    assert back.records["spool"].values == cal.records["spool"].values
    assert back.records["tare"].version == 1 and back.created_utc == cal.created_utc
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic write leaves no temporary behind


def test_refuses_a_calibration_made_for_another_robot(tmp_path):
    path = write_calibration(exact_calibration(RIG, NOMINAL), tmp_path / "cal.toml")
    other = replace(NOMINAL, tendon_offset_m=0.012)
    with pytest.raises(ConfigError) as err:
        load_calibration(path, other)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and "robot.tendon_offset_m" in message
    assert "another robot configuration" in message
    with pytest.raises(ConfigError, match="robot.tendon_offset_m"):
        exact_calibration(RIG, NOMINAL).corrected_robot(other)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace("schema_version = 1", "schema_version = 2"), "schema_version = 2 is not supported"),
    (lambda t: t.replace("schema_version = 1\n", ""), "schema_version is missing"),
    (lambda t: t.replace("[tare]\n", "[tare]\noffset = 1.0\n"), "tare.offset is not a known key"),
    (lambda t: t.replace("[spool]\nversion = 1", "[spool]\nversion = 9"), "spool.version = 9 is newer"),
    (lambda t: t.replace("youngs_modulus_pa = 50000000000.0", "youngs_modulus_pa = 5.1e10", 1),
     "robot.youngs_modulus_pa = 51000000000.0 does not match"),
    (lambda t: t.split("[homing]")[0].replace('"homing", ', "").replace(', "homing"', ""),
     "routines = .* does not match the routine tables"),
    (lambda t: t.replace("[gain]\nversion = 1\n", "[gain]\nversion = 1\ngain = [1, 2]\n", 1)
     .replace("\ngain = [1.03", "\n#", 1), "gain.gain must be 4 numbers"),
    (lambda t: t[: len(t) // 2] + "[", "cannot|invalid|parse|TOML"),
])
def test_bad_files_fail_in_one_line_naming_file_and_key(tmp_path, edit, message):
    path = write_calibration(exact_calibration(RIG, NOMINAL), tmp_path / "cal.toml")
    path.write_text(edit(path.read_text()))
    with pytest.raises(ConfigError, match=message) as err:
        load_calibration(path, NOMINAL)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_nominal_calibration_changes_nothing():
    cal = Calibration.nominal(NOMINAL)
    t = np.array([3.0, 0.0, 0.0, 7.5])
    cmd, length = cal.setpoints_to_drive(t, 0.07)
    np.testing.assert_array_equal(cmd, t)
    assert length == 0.07
    tensions, excursions, elongation = cal.correct_feedback(t, np.array([1e-3, 0, -1e-3, 0]), 0.07,
                                                            payouts_m=np.array([3e-3, 2e-3, 1e-3, 2e-3]))
    np.testing.assert_allclose(excursions, [1e-3, 0, -1e-3, 0], atol=1e-15)
    assert cal.corrected_robot(NOMINAL) == NOMINAL


def test_setpoints_keep_the_net_tension_when_a_drive_cannot_go_low_enough():
    cal = exact_calibration(RIG, NOMINAL)
    offset, gain = np.array(RIG.load_cell_offset_n), np.array(RIG.load_cell_gain)
    # Above every floor: exactly gain * T + offset.
    t = np.array([12.0, 5.0, 3.0, 1.0])
    cmd, _ = cal.setpoints_to_drive(t, 0.08)
    np.testing.assert_allclose(cmd, gain * t + offset, atol=1e-12)
    # Tendon 3 (offset -0.4 N) cannot hold less than 0.4 / 0.95 N: its antagonist 1 is raised to match.
    cmd, _ = cal.setpoints_to_drive(np.array([10.0, 6.0, 0.0, 0.0]), 0.08)
    true = (cmd - offset) / gain
    assert np.all(cmd >= 0)
    floor3 = 0.4 / 0.95
    assert true[3] == pytest.approx(floor3) and true[1] - true[3] == pytest.approx(6.0)
    assert true[0] - true[2] == pytest.approx(10.0) and true[2] == pytest.approx(0.0, abs=1e-12)


def test_corrected_robot_has_the_identified_stiffness():
    robot = exact_calibration(RIG, NOMINAL).corrected_robot(NOMINAL)
    assert robot.stiffness_diag[0] == pytest.approx(RIG.robot.stiffness_diag[0], rel=1e-12)
    assert robot.max_tension_n == NOMINAL.max_tension_n and robot.shear_modulus_pa == NOMINAL.shear_modulus_pa


def test_exact_calibration_gives_the_true_tensions_excursions_and_length_on_the_emulator():
    """setpoints_to_drive and correct_feedback invert the emulated rig's errors (slack included)."""
    cal = exact_calibration(RIG, NOMINAL)
    wanted = np.array([14.0, 0.0, 0.0, 6.0])  # tendons 1 and 2 slack (zero tension)
    with SimulatedRig(RIG, robot=NOMINAL) as sim:
        sim.run(0.1)
        sim.driver.enable()
        ramp = lambda t_ns: cal.setpoints_to_drive(wanted * min(1.0, (t_ns - start) * 1e-9 / 0.5), 0.07)  # noqa: E731
        start = sim.clock.now_ns()
        sim.run(1.2, ramp)
        fb, truth = sim.driver.feedback(), sim.control.truth()
    tensions, excursions, length = cal.correct_feedback(fb.tensions_n, fb.tendon_excursions_m, fb.elongation_m,
                                                        payouts_m=fb.tendon_payouts_m)
    # Tendon 1 cannot hold less than its floor (offset -0.25 N): the pair 1/3 is lifted by it, tau2 kept.
    # (Setpoints travel in 0.01 N steps: the true tensions land within half a step / gain.)
    floor1 = 0.25 / 0.97
    np.testing.assert_allclose(truth.tensions_n, [14.0, floor1, 0.0, 6.0 + floor1], atol=6e-3)
    np.testing.assert_allclose(truth.tau[:2], [14.0, -6.0], atol=1e-2)
    np.testing.assert_allclose(tensions, truth.tensions_n, atol=2e-3)
    np.testing.assert_allclose(excursions, truth.tendon_excursions_m, atol=3e-6)
    assert length == pytest.approx(truth.length_m, abs=1e-6)
    # Without the calibration the same feedback is off by the rig's errors.
    raw = Calibration.nominal(NOMINAL).correct_feedback(fb.tensions_n, fb.tendon_excursions_m, fb.elongation_m,
                                                        payouts_m=fb.tendon_payouts_m)[1]
    assert np.max(np.abs(raw - truth.tendon_excursions_m)) > 1e-4


# -- the fits on model data -------------------------------------------------------


def _excursions(robot, taus, lengths):
    model = StaticsModel(robot, World(), n_steps=64)
    rows = []
    for (t1, t2), length in zip(taus, lengths, strict=True):
        eq = model.solve([t1, t2, length])
        rows.append(model.measure(eq.lam, eq.tau).tendon_excursions_m)
    return np.array(rows)


def _quantize(values, step=2 * math.pi * 0.005 / 65536):
    return np.round(np.asarray(values) / step) * step


@pytest.mark.parametrize("factor", [0.8, 1.2])
def test_stiffness_fit_recovers_ei_off_by_twenty_percent(factor):
    taus = np.array([(15, 0), (30, 0), (0, 30), (-20, 0), (0, -30), (10, -10)], float)
    lengths = np.full(len(taus), 0.06)
    true = replace(NOMINAL, youngs_modulus_pa=NOMINAL.youngs_modulus_pa * factor)
    rng = np.random.default_rng(1)
    y = _quantize(_excursions(true, taus, lengths) + rng.normal(0, 2e-6, (len(taus), 4)))
    fit = fit_stiffness(NOMINAL, taus + rng.normal(0, 0.003, taus.shape), lengths, y)
    ei = true.stiffness_diag[0]
    assert fit.bending_stiffness_n_m2 == pytest.approx(ei, rel=2e-3)
    # The reported uncertainty is honest: the error is within a few standard deviations.
    assert abs(fit.bending_stiffness_n_m2 - ei) < 5 * fit.bending_stiffness_std_n_m2 + 1e-4 * ei
    assert 1e-6 < fit.residual_rms_m < 1e-5 and fit.tendon_offset_m is None


def test_joint_tendon_offset_fit_reports_its_poor_conditioning():
    taus = np.array([(15, 0), (30, 0), (0, 30), (-30, 0), (0, -30)], float)
    lengths = np.full(len(taus), 0.06)
    y = _quantize(_excursions(replace(NOMINAL, youngs_modulus_pa=45e9), taus, lengths))
    fit = fit_stiffness(NOMINAL, taus, lengths, y, fit_tendon_offset=True)
    assert fit.correlation is not None and abs(fit.correlation) > 0.99
    assert fit.tendon_offset_std_m > 1e-5  # tens of micrometres at best: r and EI trade off as r^2 / EI
    ratio = (fit.tendon_offset_m / NOMINAL.tendon_offset_m) ** 2 / (fit.bending_stiffness_n_m2 / (0.9 * NOMINAL.stiffness_diag[0]))
    assert ratio == pytest.approx(1.0, rel=1e-3)  # what free space does determine


def test_home_offset_fit_finds_where_bending_excursions_vanish():
    offset = 1.7e-3
    reported = np.array([0.035, 0.055, 0.075, 0.095])
    d = _quantize(_excursions(NOMINAL, [(10, 10)] * 4, reported - offset))
    fit = fit_home_offset(reported, d)
    assert fit.offset_m == pytest.approx(offset, abs=15e-6)
    assert abs(fit.offset_m - offset) < 4 * fit.offset_std_m


def test_hinge_fit_finds_slack_and_take_up_tension():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.5, 2.0, 3.0])
    slack, take_up = 1.8e-3, 0.45
    p = _quantize(0.01 - slack * np.minimum(1, t / take_up))
    fit = fit_hinge(t, p)
    assert fit.slack_m == pytest.approx(slack, abs=2e-6)
    assert fit.take_up_tension_n == pytest.approx(take_up, rel=0.02)
