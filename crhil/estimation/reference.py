"""The estimator's filter arithmetic on filterpy: the reference the lean path is held to.

``FilterpyManifoldEstimator`` is :class:`~crhil.estimation.ManifoldEstimator`
with its two filter steps computed by filterpy's ``ExtendedKalmanFilter``:
the predict (x + Phi u, P + Q with F = I) and the Joseph-form update
(``scipy.linalg.inv`` of S, filterpy's copies of x, P and z). Everything
else - the model call, the corrector, the gating, the stuck test and the
relocalisation - is the estimator's own, inherited, so the two cannot
drift apart; on the same samples they agree to rounding. A test holds them
together (``tests/unit/test_estimation_reference.py``), and
``python -m crhil.bench.estimation`` times both on the same samples.

It is not used at run time. See :mod:`crhil.estimation.ekf` for the model.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from crhil.estimation.ekf import ManifoldEstimator
from crhil.estimation.sensors import N_ROWS


class _ManifoldFilter(ExtendedKalmanFilter):  # type: ignore[misc]
    """filterpy's EKF whose prediction moves along the manifold tangent.

    ``u`` is the commanded tau change in scaled units, (3, 1); ``tangent``
    the scaled chart basis (9, 3). F stays the identity: the derivative of
    Phi(x) dtau in x is second order in the step.
    """

    def __init__(self) -> None:
        super().__init__(dim_x=9, dim_z=N_ROWS)
        self.tangent = np.zeros((9, 3))

    def predict_x(self, u: np.ndarray = 0) -> None:  # type: ignore[assignment]
        self.x = self.x + self.tangent @ u  # type: ignore[has-type]


class FilterpyManifoldEstimator(ManifoldEstimator):
    """The manifold EKF with filterpy's predict and update (the reference; see the module docstring).

    Same parameters as :class:`~crhil.estimation.ManifoldEstimator`.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._filter = _ManifoldFilter()
        super().__init__(*args, **kwargs)

    def _move(self, u_s: np.ndarray, q: np.ndarray) -> None:
        f = self._filter
        f.x = self._x.reshape(9, 1).copy()
        f.P = self._p
        f.Q = q
        f.tangent = self._tangent
        f.predict(u=u_s.reshape(3, 1))
        self._x = f.x[:, 0].copy()
        self._p = f.P

    def _correct(self, h_used: np.ndarray, y_used: np.ndarray, pht: np.ndarray, s: np.ndarray) -> None:
        # filterpy's update with the stacked, whitened rows: z = y, h(x) = 0 at the
        # prediction, so x += K y. Its Joseph form keeps P symmetric.
        f = self._filter
        m = len(y_used)
        f.x = self._x.reshape(9, 1).copy()
        f.P = self._p
        f.update(y_used.reshape(m, 1), lambda _x: h_used, lambda _x: np.zeros((m, 1)), R=np.eye(m))
        self._x = f.x[:, 0].copy()
        self._p = f.P
