"""The estimator knows its rate: the random-walk process noise is scaled to its update period."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.estimation import EstimatorConfig, ManifoldEstimator
from crhil.estimation.sensors import EstimationError
from crhil.model import StaticsModel


@pytest.fixture(scope="module")
def start(scenario2):  # type: ignore[no-untyped-def]
    model = StaticsModel(scenario2.robot, scenario2.world)
    eq = model.solve(np.array(scenario2.start.tau), scenario2.start.lambda_guess)
    assert eq.rank_valid
    return model, eq


def _growth_over(model, eq, dt_s: float, seconds: float = 1.0) -> np.ndarray:  # type: ignore[no-untyped-def]
    est = ManifoldEstimator(model, lam=eq.lam, tau=eq.tau, dt_s=dt_s)
    p0 = est.covariance
    for _ in range(round(seconds / dt_s)):
        est.predict(np.zeros(3))
    return est.covariance - p0


def test_covariance_growth_per_second_does_not_depend_on_the_update_period(start) -> None:
    model, eq = start
    reference = _growth_over(model, eq, 0.01)
    assert np.all(np.diag(reference) > 0.0)
    for dt_s in (0.002, 0.005, 0.02, 0.05):
        np.testing.assert_allclose(_growth_over(model, eq, dt_s), reference, rtol=1e-9,
                                   atol=1e-12 * np.abs(reference).max())


def test_at_the_reference_period_one_update_adds_the_configured_sigmas(start) -> None:
    """dt_s = reference_dt_s (100 Hz) is the tuning as written: lambda's walk is model_*_std squared."""
    model, eq = start
    cfg = EstimatorConfig()
    est = ManifoldEstimator(model, lam=eq.lam, tau=eq.tau, dt_s=cfg.reference_dt_s)
    p0 = est.covariance
    est.predict(np.zeros(3))
    growth = est.covariance - p0
    # tau's own variance grows by the drive sigmas squared (its tangent rows are the identity).
    np.testing.assert_allclose(np.diag(growth)[6:], [cfg.drive_tension_std_n ** 2] * 2 + [cfg.drive_length_std_m ** 2],
                               rtol=1e-9)
    # Twice the period: twice the variance (Q ∝ dt, a random walk), not twice the sigma.
    est2 = ManifoldEstimator(model, lam=eq.lam, tau=eq.tau, dt_s=2 * cfg.reference_dt_s)
    q0 = est2.covariance
    est2.predict(np.zeros(3))
    np.testing.assert_allclose(est2.covariance - q0, 2.0 * growth, rtol=1e-9, atol=1e-12 * np.abs(growth).max())


@pytest.mark.parametrize("dt_s", [0.0, -0.01, float("nan"), float("inf")])
def test_an_update_period_that_is_not_a_positive_time_is_refused(start, dt_s: float) -> None:
    model, eq = start
    with pytest.raises(EstimationError, match="dt_s"):
        ManifoldEstimator(model, lam=eq.lam, tau=eq.tau, dt_s=dt_s)
