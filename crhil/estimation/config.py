"""Noise parameters, gates and thresholds of the manifold EKF, as one frozen value.

Every standard deviation is one sigma of a zero-mean Gaussian in SI units.
The process noise terms ``drive_tension_std_n``, ``drive_length_std_m`` and
``model_*`` are given *per update at* ``reference_dt_s`` (100 Hz). They are
random walks: the increments over disjoint intervals are independent, so
their variances add, and the variance over an interval dt is q dt (q the
variance per second). Per update that is Q(dt) = Q_ref dt / dt_ref, a sigma
of sigma_ref sqrt(dt / dt_ref); the estimator, told its ``dt_s``, applies it
(see :meth:`EstimatorConfig.process_scale`), so over a second the
covariance grows the same at any rate. ``drive_rate_fraction`` is not
rescaled: it is a fraction of the commanded change, which itself shrinks
with dt (a drive's gain error, not a random walk).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from crhil.errors import ConfigError


@dataclass(frozen=True, slots=True, kw_only=True)
class EstimatorConfig:
    """Noise model and gating of :class:`~crhil.estimation.ManifoldEstimator`.

    Attributes
    ----------
    tension_std_n
        Load-cell noise, each of the four tendons [N]. 0.05 N is a typical
        strain-gauge cell of a 100 N range after the amplifier's filter.
    excursion_std_m
        Tendon excursion from the motor encoder [m]: 1 um, the order of one
        encoder count at the capstan (the quantisation alone is
        resolution / sqrt(12); the rest covers backlash).
    length_std_m
        Elongation (l) encoder [m], 1 um likewise.
    residual_moment_std_nm, residual_force_std_n
        The constraint F(lambda, tau) = 0 as a pseudo-measurement: how far
        from the model's manifold the estimate may sit [N m, N]. This is the
        model-error budget; the defaults are about ten times below what one
        tension sigma changes in F, so on a good model the estimate stays on
        the manifold, and a wrong model shows up as constraint NIS.
    drive_tension_std_n, drive_length_std_m
        Per-update disagreement between the commanded and the actual change
        of tau1, tau2 [N] and l [m] (drive tracking error), the part that
        does not scale with the motion.
    drive_rate_fraction
        Further per-update tau noise, as a fraction of the commanded change.
    model_moment_std_nm, model_force_std_n
        Per-update random walk of lambda off the tangent [N m, N]: unmodelled
        drift (creep, a slowly moving contact) and what is left of the
        tangent predictor's second-order error after the corrector. Ten
        times smaller values make the covariance overconfident where the
        manifold bends (NEES up to 50 on scenario 2); the sensor gates do
        not widen with it (they are tested given the constraint).
    prior_moment_std_nm, prior_force_std_n
        Spread of lambda when the estimator is started without a covariance
        [N m, N]. The first updates pull lambda onto the manifold; a prior on
        the wrong branch is not pulled across (see ``relocalize_after``).
    prior_tension_std_n, prior_length_std_m
        Spread of tau at start [N, m].
    gate_probability
        A measurement group is rejected when its NIS exceeds the chi-square
        quantile of this probability for the group's dimension.
    relocalize_after
        Consecutive rejections of the excursion group (the one that tells
        branches apart) after which the estimator decides its lambda is on
        the wrong branch and relocalises (a few statics solves, once).
    stuck_motion_sigmas
        A channel is tested for being stuck once the model predicts it has
        moved by this many of its sigmas since the last test.
    stuck_ratio
        ... and it fails the test when it moved by less than this fraction
        of the predicted change.
    stuck_tests
        Consecutive failed tests that flag a channel stuck (one failure can
        be a spike that happened to cancel a cycle's motion). Flagged
        channels are never used again by this estimator (see
        ``ManifoldEstimator.clear_flags``).
    reference_dt_s
        The update period the per-update process noise above is tuned for
        [s] (0.01 s: 100 Hz).
    """

    tension_std_n: float = 0.05
    excursion_std_m: float = 1.0e-6
    length_std_m: float = 1.0e-6
    residual_moment_std_nm: float = 5.0e-5
    residual_force_std_n: float = 5.0e-3
    drive_tension_std_n: float = 0.01
    drive_length_std_m: float = 1.0e-6
    drive_rate_fraction: float = 0.05
    model_moment_std_nm: float = 1.0e-4
    model_force_std_n: float = 1.0e-2
    prior_moment_std_nm: float = 0.5
    prior_force_std_n: float = 10.0
    prior_tension_std_n: float = 0.1
    prior_length_std_m: float = 1.0e-4
    gate_probability: float = 0.9999
    relocalize_after: int = 3
    stuck_motion_sigmas: float = 20.0
    stuck_ratio: float = 0.1
    stuck_tests: int = 3
    reference_dt_s: float = 0.01

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("relocalize_after", "stuck_tests"):
                if not (isinstance(value, int) and value >= 1):
                    raise ConfigError(f"estimator.{f.name} must be a positive integer, got {value!r}")
                continue
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ConfigError(f"estimator.{f.name} must be a positive number, got {value!r}")
        if not self.gate_probability < 1.0:
            raise ConfigError(f"estimator.gate_probability must be below 1, got {self.gate_probability!r}")
        if not self.stuck_ratio < 1.0:
            raise ConfigError(f"estimator.stuck_ratio must be below 1, got {self.stuck_ratio!r}")

    def process_scale(self, dt_s: float) -> float:
        """The factor on the per-update process noise *sigmas* for updates ``dt_s`` apart.

        sqrt(dt_s / reference_dt_s): a random walk's variance grows linearly
        in time (see the module docstring).
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ConfigError(f"estimator update period dt_s must be a positive number of seconds, got {dt_s!r}")
        return math.sqrt(dt_s / self.reference_dt_s)

    def as_dict(self) -> dict[str, float | int]:
        """The parameters as a plain dict (for run logs)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}
