"""Quasi-static motions with noisy sensing, from the statics model as ground truth.

For tests and benchmarks of the estimator without a rig or an emulator: tau
follows a commanded path plus the drives' tracking error, the true lambda is
found by continuation (``crhil.model.branches.follow`` from the previous one), and the
sensors see the true tensions, excursions and length plus Gaussian noise.
The "true" model may have a different world from the estimator's, to
emulate model mismatch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crhil.errors import CrhilError
from crhil.estimation.config import EstimatorConfig
from crhil.estimation.sensors import SensorReading
from crhil.model import StaticsModel, branches


@dataclass(frozen=True, slots=True)
class SimulatedStep:
    """One estimator cycle of a simulated motion.

    Attributes
    ----------
    commanded_delta_tau
        (3,) [N, N, m] the setpoint change since the previous step.
    tau
        (3,) [N, N, m] true actuation.
    lam
        (6,) [N m, N] true lambda (a converged equilibrium of the true model).
    excursion_m
        (4,) [m] true tendon excursions.
    reading
        What the sensors report (truth + noise).
    """

    commanded_delta_tau: np.ndarray
    tau: np.ndarray
    lam: np.ndarray
    excursion_m: np.ndarray
    reading: SensorReading


def line_path(start_tau: np.ndarray, end_tau: np.ndarray, n_steps: int) -> np.ndarray:
    """Commanded tau from start to end in ``n_steps`` equal steps, (n_steps + 1, 3)."""
    s = np.linspace(0.0, 1.0, n_steps + 1)[:, None]
    a, b = np.asarray(start_tau, dtype=float), np.asarray(end_tau, dtype=float)
    return a + s * (b - a)


def simulate_motion(
    model: StaticsModel,
    commanded_tau: np.ndarray,
    start_lam: np.ndarray,
    rng: np.random.Generator,
    *,
    config: EstimatorConfig | None = None,
    tracking_noise: bool = True,
) -> list[SimulatedStep]:
    """Follow ``commanded_tau`` by continuation and sense it.

    Parameters
    ----------
    model
        The true statics (may differ from the estimator's).
    commanded_tau
        (n + 1, 3) [N, N, m] setpoints; row 0 is where the robot starts.
    start_lam
        (6,) guess of the true lambda at row 0 (picks the branch).
    rng
        Source of the tracking and sensor noise.
    config
        Its sigmas generate the noise, so the estimator's noise model is
        exactly right; pass another config to test a mismatched one.
    tracking_noise
        Whether the true tau random-walks off the setpoints with the drive
        sigmas of ``config`` (the estimator's process model) or follows them.

    Returns
    -------
    list[SimulatedStep]
        n + 1 steps; step 0 is the start (its commanded change is zero).

    Raises
    ------
    CrhilError
        If continuation loses the equilibrium (the path is not valid).
    """
    cfg = config if config is not None else EstimatorConfig()
    commanded = np.asarray(commanded_tau, dtype=float)
    robot = model.robot
    tau = commanded[0].copy()
    lam = np.asarray(start_lam, dtype=float)
    steps: list[SimulatedStep] = []
    drive_std = np.array([cfg.drive_tension_std_n, cfg.drive_tension_std_n, cfg.drive_length_std_m])
    for k in range(len(commanded)):
        delta = commanded[k] - commanded[k - 1] if k > 0 else np.zeros(3)
        tau_from = tau
        if k > 0:
            tau = tau + delta
            if tracking_noise:
                tau = tau + rng.normal(size=3) * (drive_std + cfg.drive_rate_fraction * np.abs(delta))
            tau = np.clip(tau, robot.tau_lower, robot.tau_upper)
        # One warm-started solve from the last lambda per step (the first from the guess).
        moved = branches.follow(model, branches.Point(lam, tau_from), tau)
        if moved.outcome is not branches.Outcome.REACHED:
            status = moved.last.status if moved.last is not None else moved.reason
            raise CrhilError(f"continuation lost the equilibrium at step {k}, tau {tau.tolist()}: {status}")
        lam = moved.states[-1].lam
        excursion = model.measure(lam, tau).tendon_excursions_m
        reading = SensorReading(
            robot.tendon_tensions(tau) + rng.normal(size=4) * cfg.tension_std_n,
            excursion + rng.normal(size=4) * cfg.excursion_std_m,
            float(tau[2] + rng.normal() * cfg.length_std_m),
        )
        steps.append(SimulatedStep(delta, tau.copy(), lam.copy(), excursion, reading))
    return steps
