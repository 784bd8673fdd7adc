"""A fault during calibration ends it safely, in one clear line, and writes no calibration file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration import Calibration, CalibrationError, CalibrationSettings, run_calibration
from crhil.errors import CrhilError
from crhil.model import RobotParameters
from firmware_interface import DriveState, RigParameters, SimulatedOperator, SimulatedRig

NOMINAL = RobotParameters()


def _at(sim, t_s, action):
    """Run ``action()`` once, when the simulated clock reaches ``t_s``."""
    handle = []

    def fire(t_ns):
        sim.clock.cancel(handle[0])
        action()

    handle.append(sim.clock.every(round(t_s * 1e9), fire))


def _assert_at_rest(sim):
    sim.idle(0.5)  # the drives' own ramps and watchdogs finish
    truth = sim.control.truth()
    assert DriveState.ENABLED not in truth.states
    assert truth.tensions_n.max() < 0.05


def test_a_silent_drive_stops_the_routine_and_the_rig(tmp_path):
    with SimulatedRig(RigParameters(load_cell_noise_n=0.02), robot=NOMINAL) as sim:
        _at(sim, 3.0, lambda: sim.control.silence("tendon2"))
        with pytest.raises(CalibrationError) as err:
            run_calibration(sim.driver, sim.clock, ["stiffness"], operator=SimulatedOperator(sim.control),
                            base=Calibration.nominal(NOMINAL))
        assert sim.clock.now_ns() < 4.0e9  # stopped within a few control cycles of the silence
        _assert_at_rest(sim)
    message = str(err.value)
    assert "\n" not in message and err.value.exit_code == 3
    assert "routine stiffness" in message and "tendon2 silent" in message and "no calibration written" in message
    # The silent drive cannot confirm DISABLED, so every drive is e-stopped.
    assert "e-stopped the drives (tendon2 did not confirm DISABLED)" in message


def test_a_rebooting_drive_stops_the_routine():
    with SimulatedRig(RigParameters(load_cell_noise_n=0.02), robot=NOMINAL) as sim:
        _at(sim, 1.5, lambda: sim.control.reset("elongation"))
        with pytest.raises(CalibrationError, match=r"routine spool: .*elongation.*RESET|routine spool: .*elongation"
                           ) as err:
            run_calibration(sim.driver, sim.clock, ["spool"], operator=SimulatedOperator(sim.control),
                            base=Calibration.nominal(NOMINAL))
        _assert_at_rest(sim)
    assert err.value.exit_code == 3 and "\n" not in str(err.value)


class _OperatorWhoGivesUp:
    def __init__(self, control):
        self.inner = SimulatedOperator(control)

    def reference_load(self, request):
        if request.tendon == 1 and request.mass_kg is not None:
            raise CrhilError("operator: the reference mass is not at hand")
        self.inner.reference_load(request)


def test_an_operator_failure_during_the_gain_stops_safely():
    with SimulatedRig(RigParameters(load_cell_noise_n=0.02), robot=NOMINAL) as sim:
        with pytest.raises(CalibrationError, match="routine gain: operator: the reference mass is not at hand"):
            run_calibration(sim.driver, sim.clock, ["tare", "gain"], operator=_OperatorWhoGivesUp(sim.control),
                            base=Calibration.nominal(NOMINAL))
        _assert_at_rest(sim)


def test_a_sweep_beyond_the_limits_is_refused_before_anything_moves():
    # 50 N of pretension + 25 N of bend would exceed 70 N; the check is on the whole sweep.
    with SimulatedRig(RigParameters(load_cell_noise_n=0.02), robot=NOMINAL) as sim:
        with pytest.raises(CalibrationError, match=r"before anything moved: calibration pose: tendon \d tension 75 N is "
                                                   r"outside \[0, 70\] N") as err:
            run_calibration(sim.driver, sim.clock, ["stiffness"], operator=SimulatedOperator(sim.control),
                            base=Calibration.nominal(NOMINAL), settings=CalibrationSettings(
                                pretension_n=50.0, stiffness_tau_n=((25.0, 0.0), (0.0, 25.0))))
        assert err.value.exit_code == 2
        truth = sim.control.truth()
        assert truth.tensions_n.max() == 0.0 and DriveState.ENABLED not in truth.states


def test_cli_drive_fault_mid_run_writes_no_file_and_an_old_one_is_never_replaced(run_crhil, tmp_path):
    # The drives' own tension limit is 15 N, below the nominal robot's 70 N:
    # the stiffness sweep's 17 N setpoint trips SETPOINT_LIMIT.
    rig = tmp_path / "rig.toml"
    rig.write_text("[rig]\nload_cell_noise_n = 0.02\n[rig.robot]\nmax_tension_n = 15.0\n")
    fresh, old = tmp_path / "fresh.toml", tmp_path / "old.toml"
    old.write_text("# an earlier calibration\n")
    proc = run_crhil("calibrate", "all", "--sim", "--fast", "--rig", rig, "-o", fresh, timeout=300)
    assert proc.returncode == 3, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("crhil: error: calibration failed in routine stiffness")
    assert "SETPOINT_LIMIT" in lines[0] or "setpoint" in lines[0].lower()
    assert "no calibration written" in lines[0] and proc.stdout == ""
    # An existing output is refused before the rig moves, never replaced.
    proc = run_crhil("calibrate", "stiffness", "--sim", "--fast", "--rig", rig, "-o", old, timeout=300)
    assert proc.returncode == 2, proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert "-o" in line and "exists; crhil never replaces a file" in line
    assert not fresh.exists()
    assert old.read_text() == "# an earlier calibration\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.toml", "rig.toml"]  # no temporary left


def test_cli_refuses_sweeps_that_would_touch_a_known_obstacle(run_crhil, tmp_path, scenario1):
    out = tmp_path / "cal.toml"
    proc = run_crhil("calibrate", "spool", "--sim", "--fast", "--world", scenario1.source, "-o", out, timeout=120)
    assert proc.returncode == 2
    assert "obstacle 0" in proc.stderr and "free space" in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert not out.exists()


def test_cli_without_a_rig_on_the_bus_fails_cleanly(run_crhil, tmp_path):
    out = tmp_path / "cal.toml"
    proc = run_crhil("calibrate", "tare", "--interface", "virtual", "--channel", "nobody-here", "-o", out,
                     timeout=60)
    assert proc.returncode == 3
    assert "never heard" in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize(("args", "message"), [
    (["all", "--rig", "x.toml"], "--rig and --fast need --sim"),
    (["all", "--fast"], "--rig and --fast need --sim"),
    (["twist", "--sim"], "unknown calibration routine 'twist'"),
    (["tare", "--sim", "--reference-mass", "-1"], "--reference-mass: must lie in (0, 100] kg"),
    (["tare", "--sim", "--calibration", "missing.toml"], "missing.toml"),
])
def test_cli_bad_arguments_are_one_line(run_crhil, tmp_path, args, message):
    proc = run_crhil("calibrate", *args, "-o", tmp_path / "cal.toml", timeout=60, cwd=tmp_path)
    assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert not (tmp_path / "cal.toml").exists()


def test_cli_real_time_simulation_and_building_on_a_calibration(run_crhil, tmp_path):
    # In real time the drives' 250 ms watchdogs keep running while the host
    # builds the model and fits: the fit must not starve them.
    first = tmp_path / "spool.toml"
    proc = run_crhil("calibrate", "spool", "--sim", "-o", first, "--json", timeout=120)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["clock"] == "wall" and summary["routines"] == ["spool"] and 3 < summary["clock_s"] < 30
    both = tmp_path / "both.toml"
    proc = run_crhil("calibrate", "gain", "--sim", "--fast", "--calibration", first, "-o", both, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "gain" in proc.stdout and "wrote" in proc.stdout
    from calibration import load_calibration

    cal = load_calibration(both, NOMINAL)
    assert cal.routines == ("gain", "spool")
    np.testing.assert_allclose(cal.load_cell_gain, 1.0, atol=0.002)
    np.testing.assert_allclose(cal.spool_radius_m, 0.005, rtol=1e-3)
