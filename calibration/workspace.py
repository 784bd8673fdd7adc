"""Keeping the calibration sweeps away from known obstacles.

The routines fit free-space models, and a sweep that pushes the rod into an
elastic object would both corrupt the fit and load the object. Before
anything moves, every pose of the requested routines is solved with the
nominal model, and with a 30 % softer backbone (the stiffness is what is
being identified, so the real rod may bend more), and its backbone must stay
``CLEARANCE_MARGIN_M`` outside every known obstacle's field.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from calibration.routines import CalibrationSettings
from crhil.errors import ConfigError
from crhil.model import RobotParameters, StaticsModel, World

CLEARANCE_MARGIN_M = 0.002
SOFTER_FACTOR = 0.7


def routine_poses(robot: RobotParameters, settings: CalibrationSettings, name: str,
                  current_length_m: float) -> list[tuple[float, float, float]]:
    """The net actuations tau (tau1, tau2, l) a routine visits (co-contraction does not bend the rod)."""
    s = settings
    if name in ("tare", "gain", "slack"):
        return [(0.0, 0.0, current_length_m)]
    if name == "spool":
        return [(0.0, 0.0, length) for length in s.spool_lengths_m]
    if name == "homing":
        b = s.homing_bend_n
        return [(0.0, 0.0, length) for length in s.homing_lengths_m] + [(b, b, length) for length in s.homing_lengths_m]
    if name == "stiffness":
        return [(0.0, 0.0, s.stiffness_length_m)] + [(t1, t2, s.stiffness_length_m) for t1, t2 in s.stiffness_tau_n]
    raise ConfigError(f"unknown calibration routine {name!r}")


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    denom = float(ab @ ab)
    if denom == 0.0:
        return np.linalg.norm(points - a, axis=1)
    t = np.clip((points - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def check_workspace(robot: RobotParameters, world: World, settings: CalibrationSettings,
                    routines: Sequence[str], current_length_m: float) -> None:
    """ConfigError naming the routine, pose and obstacle if a sweep would enter an obstacle's field."""
    if not world.obstacles:
        return
    models = [StaticsModel(r, World()) for r in
              (robot, replace(robot, youngs_modulus_pa=robot.youngs_modulus_pa * SOFTER_FACTOR))]
    for name in routines:
        for tau in routine_poses(robot, settings, name, current_length_m):
            for model in models:
                eq = model.solve(np.array(tau))
                points = model.shape(eq.lam, eq.tau).positions_m
                for k, obstacle in enumerate(world.obstacles):
                    d = _segment_distance(points, np.array(obstacle.start_m), np.array(obstacle.end_m))
                    if float(d.min()) < obstacle.field_radius_m + CLEARANCE_MARGIN_M:
                        raise ConfigError(
                            f"the {name} sweep at tau = ({tau[0]:g} N, {tau[1]:g} N, {tau[2]:g} m) would bring the "
                            f"rod within {d.min() * 1e3:.1f} mm of obstacle {k} (field radius "
                            f"{obstacle.field_radius_m * 1e3:g} mm): calibrate in free space (clear the "
                            "workspace) or move the sweeps")
