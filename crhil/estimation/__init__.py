"""State estimation: an EKF of (lambda, tau) on the manifold F(lambda, tau) = 0,
and the world it is in (``world``: obstacle offsets, stiffness scales and the
backbone's stiffness; ``joint``: the two together, as a run uses them).

Pure math: no CAN, files, clocks or threads. ``ManifoldEstimator``
computes filterpy's EKF equations itself (cheaper than through filterpy);
``crhil.estimation.reference`` keeps the filterpy implementation it is held
to. Callers see only crhil's values.
"""

from crhil.estimation.config import EstimatorConfig
from crhil.estimation.ekf import ManifoldEstimator
from crhil.estimation.result import STATUSES, EstimatorUpdate, GroupResult
from crhil.estimation.sensors import CHANNELS, GROUPS, EstimationError, SensorReading, tension_model
from crhil.estimation.simulation import SimulatedStep, line_path, simulate_motion

__all__ = [
    "CHANNELS",
    "GROUPS",
    "STATUSES",
    "EstimationError",
    "EstimatorConfig",
    "EstimatorUpdate",
    "GroupResult",
    "ManifoldEstimator",
    "SensorReading",
    "SimulatedStep",
    "line_path",
    "simulate_motion",
    "tension_model",
]
