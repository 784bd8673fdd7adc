"""A simulated rig for calibration dry runs: emulator, host driver and simulated operator.

``fast=True`` puts both on one ``SimulatedClock`` (``SimulatedRig``): as fast
as the CPU allows and deterministic. ``fast=False`` runs the emulator in its
real-time thread on the wall clock, as a rig would.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calibration.file import ROUTINE_ORDER, ROUTINE_VERSIONS, Calibration, RoutineRecord, utc_now
from crhil.clock import Clock, WallClock
from crhil.model import RobotParameters
from firmware_interface.driver import HostDriver
from firmware_interface.operator import SimulatedOperator
from firmware_interface.rig import RigParameters
from firmware_interface.simrig import InProcessRig, SimControl, SimulatedRig


class SimulatedCalibrationRig:
    """The emulated rig ``rig``, driven by a host that knows only the nominal ``robot``.

    Attributes
    ----------
    driver, clock
        The host driver and the shared clock.
    control
        The rig's ``SimControl`` (ground truth, injection).
    operator
        ``SimulatedOperator`` hanging the reference masses through ``control``.
    """

    def __init__(self, rig: RigParameters, robot: RobotParameters, *, fast: bool = True) -> None:
        self.rig = rig
        self._sim: SimulatedRig | None = None
        self._inproc: InProcessRig | None = None
        if fast:
            self._sim = SimulatedRig(rig, robot=robot)
            self.clock: Clock = self._sim.clock
            self.control: SimControl = self._sim.control
            self.driver = self._sim.driver
        else:
            self.clock = WallClock()
            self._inproc = InProcessRig(rig, self.clock, prefix="crhil-calibrate").start()
            self.control = self._inproc.control
            self.driver = HostDriver(self._inproc.host_bus, robot, self.clock)
        self.operator = SimulatedOperator(self.control)

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            return
        self.driver.close()
        if self._inproc is not None:
            self._inproc.close()

    def __enter__(self) -> SimulatedCalibrationRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def exact_calibration(rig: RigParameters, robot: RobotParameters) -> Calibration:
    """The calibration perfect routines would find on the emulated ``rig`` (for tests).

    Load-cell offsets and gains, encoder scales (nominal / true spool
    radius), slack (in encoder metres) and take-up tension, and the true
    EI come straight from ``rig``; uncertainties and residuals are zero
    and the sweep descriptions empty. ``robot`` is the nominal robot the
    host plans with. The emulator has no stage home offset, so that stays zero.
    """
    scale = np.array([rig.nominal_spool_radius_m / r for r in rig.spool_radius_m])
    zeros = [0.0] * 4
    ei = float(rig.robot.stiffness_diag[0])
    inertia = math.pi * robot.backbone_radius_m**4 / 4.0
    values: dict[str, dict[str, Any]] = {
        "tare": {"offset_n": list(rig.load_cell_offset_n), "offset_std_n": zeros, "noise_std_n": zeros,
                 "samples": 0, "duration_s": 0.0},
        "gain": {"gain": list(rig.load_cell_gain), "gain_std": zeros, "reference_mass_kg": 0.0,
                 "empty_reading_n": zeros, "loaded_reading_n": zeros, "samples": 0},
        "slack": {"slack_encoder_m": [float(s * k) for s, k in zip(rig.tendon_slack_m, scale, strict=True)],
                  "slack_encoder_std_m": zeros, "take_up_tension_n": [rig.slack_taut_tension_n] * 4,
                  "residual_rms_m": zeros, "levels_n": []},
        "spool": {"encoder_scale": scale.tolist(), "encoder_scale_std": zeros,
                  "spool_radius_m": list(rig.spool_radius_m), "spool_radius_std_m": zeros, "residual_rms_m": zeros,
                  "lengths_m": [], "pretension_n": 0.0},
        "homing": {"offset_m": 0.0, "offset_std_m": 0.0, "residual_rms_m": 0.0, "lengths_m": [],
                   "bend_tension_n": 0.0},
        "stiffness": {"bending_stiffness_n_m2": ei, "bending_stiffness_std_n_m2": 0.0,
                      "nominal_bending_stiffness_n_m2": float(robot.stiffness_diag[0]),
                      "youngs_modulus_pa": ei / inertia, "youngs_modulus_std_pa": 0.0,
                      "tendon_offset_m": rig.robot.tendon_offset_m, "tendon_offset_std_m": 0.0,
                      "correlation": 0.0, "residual_rms_m": 0.0, "residual_max_m": 0.0, "length_m": 0.0,
                      "pretension_n": 0.0, "baseline_drift_m": 0.0, "tau_n": []},
    }
    calibration = Calibration.nominal(robot, nominal_spool_radius_m=rig.nominal_spool_radius_m)
    for name in ROUTINE_ORDER:
        calibration = calibration.with_record(RoutineRecord(name=name, version=ROUTINE_VERSIONS[name],
                                                            date_utc=utc_now(), values=values[name]))
    return calibration
