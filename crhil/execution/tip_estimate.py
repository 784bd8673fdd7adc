"""The final tip as the estimator knows it: its position and its 1-sigma.

On a rig there is no ground truth: all a run can know of where its tip
ended is the estimator's final (lambda, tau) and covariance, pushed
through the model. The tip's covariance is found by central differences
of the model's tip along the principal axes of the (lambda, tau)
covariance, one sigma each way: for a linear tip map that is exactly
J P J^T, and on the rod's curved map it is the secant over the spread
the filter claims (the unscented transform's idea without its weights),
which a tangent at the mean would understate where the tip bends away.
Axes with no variance contribute nothing and cost no evaluation (the
filter's covariance lies near the 3-dimensional manifold of equilibria).

Pure math: the model and numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crhil.model import StaticsModel
from crhil.model.configuration import Configuration

# Principal variances below this fraction of the largest are numerically zero.
_RELATIVE_EIGEN_FLOOR = 1e-12


@dataclass(frozen=True, slots=True)
class TipEstimate:
    """Where the estimate puts the tip, and how sure it is.

    Attributes
    ----------
    tip_m : (3,) [m]
        The model's tip at the estimated (lambda, tau).
    covariance_m2 : (3, 3) [m^2]
        The tip's covariance from the estimate's (lambda, tau) covariance.
    """

    tip_m: np.ndarray
    covariance_m2: np.ndarray

    @property
    def sigma_m(self) -> float:
        """The largest 1-sigma semi-axis of the tip's ellipsoid [m]: the error
        bound ``error + 3 sigma`` then holds along every direction."""
        return float(np.sqrt(max(float(np.max(np.linalg.eigvalsh(self.covariance_m2))), 0.0)))

    def error_to_m(self, goal_tip_m: np.ndarray) -> float:
        """Distance of the estimated tip from ``goal_tip_m`` (3,) [m]."""
        return float(np.linalg.norm(self.tip_m - np.asarray(goal_tip_m, dtype=float)))


def estimate_tip(model: StaticsModel, lam: np.ndarray, tau: np.ndarray, covariance: np.ndarray) -> TipEstimate:
    """The tip of (lambda, tau) and its covariance, from the (9, 9) covariance of (lambda, tau).

    Parameters
    ----------
    model
        The model the estimate lives in.
    lam : (6,) [N m, N]
    tau : (3,) [N, N, m]
    covariance : (n, n), n >= 9
        Raw units squared; its leading 9 x 9 block is that of (lambda, tau).
        A filter that also carries world parameters keeps them after those
        9; their share of the tip's uncertainty is not counted here.
    """
    x = Configuration(lam, tau).x
    p = np.asarray(covariance, dtype=float)[:9, :9]
    p = 0.5 * (p + p.T)

    def tip(point: np.ndarray) -> np.ndarray:
        at = Configuration.from_x(point)
        return np.asarray(model.measure(at.lam, at.tau).tip_position_m, dtype=float)

    centre = tip(x)
    values, vectors = np.linalg.eigh(p)
    floor = _RELATIVE_EIGEN_FLOOR * max(float(np.max(values, initial=0.0)), 0.0)
    tip_cov = np.zeros((3, 3))
    for value, vector in zip(values, vectors.T, strict=True):
        if not value > floor:
            continue
        step = np.sqrt(value) * vector
        column = 0.5 * (tip(x + step) - tip(x - step))  # d tip along one sigma of this axis
        tip_cov += np.outer(column, column)
    return TipEstimate(tip_m=centre, covariance_m2=tip_cov)
