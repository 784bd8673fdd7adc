"""An extended Kalman filter on the manifold F(lambda, tau) = 0 (filterpy inside).

State
    x = (lambda, tau) in R^9: lambda = C u(0) [N m, N] and tau = (t1, t2, l)
    [N, N, m]. tau stays in the state although the drives command it: the
    load cells and the elongation encoder measure it with noise, the
    commanded change is not the actual one, and the excursions (encoders,
    ~1 um) pin tau better than the load cells do. A reduced lambda-only state
    would have to trust tau, and would lose that.

Scaling
    Inside, filterpy works on the dimensionless x_s = x / d with d one
    tension sigma's worth of each unit (moments sigma_T r_t, forces and
    tensions sigma_T, length sigma_l), and on measurements divided by their
    own sigmas (so R = I). Raw units would mix 1e-12 m^2 with 1 N^2 in one
    innovation covariance.

Process model (``predict``)
    x_pred = x + Phi dtau_cmd, Phi = [-F_lambda^-1 F_tau; I] (the chart
    basis), with Q = Phi Q_tau Phi^T + Q_model: the drives' tracking error
    moves the state along the manifold, model drift off it. filterpy's EKF
    predicts linearly; ``_ManifoldFilter.predict_x`` replaces that. The
    random-walk parts of Q are scaled to the update period ``dt_s`` (Q ∝ dt,
    see ``crhil.estimation.config``). Phi is
    taken from the previous update's model evaluation (at that update's
    predicted state), so prediction costs no model call; the staleness is
    second order in the step.

Measurements
    Tensions T(tau), excursions e(lambda, tau) and l, with exact Jacobians
    (``StaticsModel.measure``).

Constraint: a pseudo-measurement, not a projection
    F(lambda, tau) = 0 enters as the measurement z = 0 of h = F with noise
    ``residual_*_std`` and Jacobian [F_lambda F_tau]. That is free: the one
    ``measure`` call per update returns F and [F_lambda F_tau] together with
    the excursions. A Newton projection (``StaticsModel.solve`` after each
    update plus projecting P onto the tangent) would cost a second, dearer
    model call per cycle, and would force the estimate onto the *model's*
    manifold even when the rig disagrees with the model; the soft
    constraint lets a wrong model show as constraint NIS and a drift off
    the chart, which is what the chart monitor needs to see. One Gauss-Newton
    step per cycle toward F = 0 suffices because the prediction moves along
    the tangent and lands within second-order distance of the manifold.

Gating
    Each sensor group's NIS at the prediction is held to a chi-square
    quantile. A failed group is retried without the one channel that
    explains it (a single spike costs one channel, not four); else it is
    rejected for the update. A channel the model says has moved by many
    sigmas while its reading did not is flagged stuck and never used again.
    Persistent rejection of the excursions - the group that tells scenario
    1's branches apart - means lambda itself is wrong (a wrong branch): the
    estimator re-solves the statics at its tau from a few seeds and moves to
    the equilibrium the excursions fit best (relocalisation).

Cost and rate
    One ``StaticsModel.measure`` per update, at the predicted state, gives
    the excursions, F, [F_lambda F_tau] (the constraint row, the corrector
    and next cycle's Phi) in one call; the rest is 15 x 9 linear algebra.
    A tension crossing zero costs nothing extra; a relocalisation costs a
    few solves, once. Measured on this (shared, 2-core) machine by
    ``crhil.bench.estimation.run_estimator_bench``: ~1.1 ms median per
    update, of which ~0.4-0.5 ms is ``measure`` and ~0.25-0.35 ms the filter
    itself. It runs off the control cycle, in the executor's supervisor
    (``crhil.execution.supervisor``), at 50 Hz by default (every 10th cycle
    of the 500 Hz loop, with the commanded tau change summed over the
    skipped cycles), told its period ``dt_s``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from crhil.errors import ConfigError
from crhil.estimation.config import EstimatorConfig
from crhil.estimation.result import (
    ACCEPTED,
    PARTIAL,
    REJECTED,
    UNAVAILABLE,
    EstimatorUpdate,
    GroupResult,
)
from crhil.estimation.sensors import (
    CHANNELS,
    GROUP_ROWS,
    GROUPS,
    N_ROWS,
    N_SENSOR_ROWS,
    SENSOR_GROUPS,
    EstimationError,
    SensorReading,
    tension_model,
)
from crhil.model import Measurement, StaticsModel

_TAU = slice(6, 9)
_EYE3 = np.eye(3)
_GROUP_INDEX = {name: np.arange(sl.start, sl.stop) for name, sl in GROUP_ROWS.items()}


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


def _vector(value: np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise EstimationError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.isfinite(array.sum()):
        raise EstimationError(f"{name} must be finite, got {array.tolist()}")
    return array


class ManifoldEstimator:
    """EKF of the robot's configuration (lambda, tau) on F(lambda, tau) = 0.

    Parameters
    ----------
    model
        The statics model the plan used (robot and world).
    lam
        (6,) [N m, N] initial lambda (for instance the plan's start
        equilibrium, or a guess on either branch).
    tau
        (3,) [N, N, m] initial tau.
    covariance
        (9, 9) initial covariance in raw units; None uses the prior sigmas
        of ``config``.
    config
        Noise, gates and thresholds.
    branch_hints
        (6,) lambdas [N m, N] on the branches the robot may be on (the plan's
        chart centres, or a problem's ``lambda_guess``es): seeds for
        :meth:`_relocalize` when the excursions keep failing their gate.
    dt_s
        Time between updates [s]; the random-walk process noise is scaled to
        it (Q ∝ dt_s). None: ``config.reference_dt_s``, the period the
        config's per-update sigmas are tuned for.

    Notes
    -----
    Not thread-safe; one instance per control loop. Call :meth:`update`
    once per estimator cycle with the commanded tau change since the
    previous call (summed over skipped control cycles when it runs at a
    lower rate than the loop).
    """

    def __init__(
        self,
        model: StaticsModel,
        *,
        lam: np.ndarray,
        tau: np.ndarray,
        covariance: np.ndarray | None = None,
        config: EstimatorConfig | None = None,
        branch_hints: Sequence[np.ndarray] = (),
        dt_s: float | None = None,
    ) -> None:
        self.model = model
        self._branch_hints = tuple(_vector(h, (6,), "branch hint") for h in branch_hints)
        self.config = cfg = config if config is not None else EstimatorConfig()
        self.dt_s = float(cfg.reference_dt_s if dt_s is None else dt_s)
        try:
            walk = cfg.process_scale(self.dt_s)
        except ConfigError as exc:
            raise EstimationError(str(exc)) from None
        sigma_t = cfg.tension_std_n
        moment = sigma_t * model.robot.tendon_offset_m
        self._scale = np.array([moment] * 3 + [sigma_t] * 3 + [sigma_t, sigma_t, cfg.length_std_m])
        self._sigma = np.array(
            [cfg.tension_std_n] * 4 + [cfg.excursion_std_m] * 4 + [cfg.length_std_m]
            + [cfg.residual_moment_std_nm] * 3 + [cfg.residual_force_std_n] * 3
        )
        # Whitening of H: H_s = H * d[None, :] / sigma[:, None].
        self._h_scale = self._scale[None, :] / self._sigma[:, None]
        self._outer_scale = np.outer(self._scale, self._scale)
        self._tangent_scale = self._scale[6:][None, :] / self._scale[:, None]
        self._drive_std = walk * np.array([cfg.drive_tension_std_n, cfg.drive_tension_std_n, cfg.drive_length_std_m])
        # Entries of the 15 x 15 innovation covariance inside one group's block.
        self._block_mask = np.zeros((N_ROWS, N_ROWS), dtype=bool)
        for sl in GROUP_ROWS.values():
            self._block_mask[sl, sl] = True
        self._prior_std = np.array(
            [cfg.prior_moment_std_nm] * 3 + [cfg.prior_force_std_n] * 3
            + [cfg.prior_tension_std_n] * 2 + [cfg.prior_length_std_m]
        )
        self._model_var_s = np.concatenate([
            (walk * np.array([cfg.model_moment_std_nm] * 3 + [cfg.model_force_std_n] * 3) / self._scale[:6]) ** 2,
            np.zeros(3),
        ])
        self._model_q_s = np.diag(self._model_var_s)
        self._gates = {k: float(chi2.ppf(cfg.gate_probability, k)) for k in range(1, 7)}
        self._filter = _ManifoldFilter()
        self._h = np.zeros((N_ROWS, 9))
        self._h[8, 8] = 1.0
        self.reset(lam=lam, tau=tau, covariance=covariance)

    # -- state -------------------------------------------------------------

    def reset(self, *, lam: np.ndarray, tau: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """Restart from (lambda, tau); keeps the stuck flags (the sensors did not heal)."""
        lam = _vector(lam, (6,), "lam")
        tau = _vector(tau, (3,), "tau")
        if covariance is None:
            p_s = np.diag((self._prior_std / self._scale) ** 2)
        else:
            cov = _vector(covariance, (9, 9), "covariance")
            if not np.allclose(cov, cov.T, rtol=1e-9, atol=0.0) or np.any(np.linalg.eigvalsh(cov) <= 0.0):
                raise EstimationError("covariance must be symmetric positive definite")
            p_s = cov / np.outer(self._scale, self._scale)
        f = self._filter
        f.x = (np.concatenate([lam, tau]) / self._scale).reshape(9, 1)
        f.P = p_s
        residual, f_lam, f_tau = self.model.residual_jacobian(lam, tau)
        f.tangent = self._scaled_tangent((f_lam, f_tau))
        # F at the current estimate, linearised: what the next prediction should keep.
        self._expected_residual = residual
        self._cycle = 0
        self._excursion_rejections = 0
        self._ref_z = np.full(N_SENSOR_ROWS, np.nan)
        self._ref_h = np.full(N_SENSOR_ROWS, np.nan)
        self._still_tests = np.zeros(N_SENSOR_ROWS, dtype=int)
        if not hasattr(self, "_flagged"):
            self._flagged = np.zeros(N_SENSOR_ROWS, dtype=bool)
        self._last: EstimatorUpdate | None = None

    def clear_flags(self) -> None:
        """Trust every channel again (after the operator fixed a sensor)."""
        self._flagged[:] = False
        self._ref_z[:] = np.nan
        self._still_tests[:] = 0

    @property
    def flagged(self) -> tuple[str, ...]:
        """Channels flagged stuck, in ``CHANNELS`` order."""
        return tuple(CHANNELS[i] for i in np.flatnonzero(self._flagged)) if self._flagged.any() else ()

    @property
    def x(self) -> np.ndarray:
        """Current estimate (lambda, tau), (9,) [N m, N, N, N, m]."""
        return self._filter.x[:, 0] * self._scale

    @property
    def covariance(self) -> np.ndarray:
        """(9, 9) current covariance, raw units squared."""
        return self._filter.P * self._outer_scale

    @property
    def last(self) -> EstimatorUpdate | None:
        return self._last

    def _scaled_tangent(self, f_jacobians: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        f_lam, f_tau = f_jacobians
        return self._tangent_from(np.linalg.solve(f_lam, f_tau))

    def _tangent_from(self, f_lam_inv_f_tau: np.ndarray) -> np.ndarray:
        """Phi = [-F_lambda^-1 F_tau; I] in scaled units, from F_lambda^-1 F_tau (6, 3)."""
        phi = np.empty((9, 3))
        phi[:6] = -f_lam_inv_f_tau
        phi[6:] = _EYE3
        return phi * self._tangent_scale

    # -- one cycle -----------------------------------------------------------

    def update(self, reading: SensorReading, commanded_delta_tau: np.ndarray) -> EstimatorUpdate:
        """Predict with the commanded tau change, then correct with ``reading``.

        Parameters
        ----------
        reading
            This cycle's feedback; NaN channels are left out.
        commanded_delta_tau
            (3,) [N, N, m] commanded change of tau since the previous update.

        Returns
        -------
        EstimatorUpdate
            The posterior, NIS and status per group, flags.
        """
        if not isinstance(reading, SensorReading):
            raise EstimationError(f"reading must be a SensorReading, got {type(reading).__name__}")
        dtau = _vector(commanded_delta_tau, (3,), "commanded_delta_tau")
        cfg = self.config
        f = self._filter
        scale = self._scale
        self._cycle += 1

        tau_before = self._predict(dtau)
        x_pred = f.x[:, 0] * scale
        lam, tau = x_pred[:6], x_pred[6:]
        # A tension through zero changes which tendon pulls: Phi jumps there.
        crossed = [i for i in (0, 1) if tau_before[i] * tau[i] < 0.0]

        # The one model evaluation of the update.
        meas = self.model.measure(lam, tau)
        tensions, tension_jac = tension_model(tau)
        h = np.concatenate([tensions, meas.tendon_excursions_m, tau[2:3], meas.residual])
        big_h = self._h
        big_h[0:4, 6:8] = tension_jac
        big_h[4:8] = meas.excursion_jacobian
        big_h[9:15] = meas.jacobian
        # A sum is NaN or inf if any term is: one reduction instead of a mask.
        if not np.isfinite(h.sum() + big_h.sum()):
            return self._finish(x_pred, meas.residual, self._unavailable_groups(), ())

        jac = meas.jacobian
        f_lam = jac[:, :6]
        if crossed:
            tangent_s = self._scaled_tangent((f_lam, jac[:, 6:]))
            self._cross_kink(crossed, tangent_s, tau)
            x_pred = f.x[:, 0] * scale
            h[4:8] = meas.tendon_excursions_m + meas.excursion_jacobian @ (x_pred - np.concatenate([lam, tau]))
            h[9:15] = meas.residual + meas.jacobian @ (x_pred - np.concatenate([lam, tau]))
            # Re-linearised: measure what drift the corrector still has to remove.
            meas_residual = h[9:15].copy()
        else:
            meas_residual = meas.residual
            tangent_s = None

        # Corrector: the tangent step is first order, and its residual (the
        # manifold's curvature, or a tension crossing zero, where Phi jumps)
        # is a bias, not noise. One Newton step in lambda at fixed tau, on the
        # Jacobian just evaluated, removes it before the measurements see it;
        # only the residual change the prediction caused is removed, so an
        # estimate that sits off the model's manifold on purpose stays there.
        drift = meas_residual - self._expected_residual
        try:
            if tangent_s is None:
                # One factorisation of F_lambda for next cycle's Phi and this corrector.
                sol = np.linalg.solve(f_lam, np.column_stack([jac[:, 6:], drift]))
                tangent_s = self._tangent_from(sol[:, :3])
                dlam = -sol[:, 3]
            else:
                dlam = -np.linalg.solve(f_lam, drift)
        except np.linalg.LinAlgError:
            # F_lambda singular: a fold. Keep last cycle's Phi and skip the corrector.
            tangent_s = f.tangent if tangent_s is None else tangent_s
            dlam = np.zeros(6)
        if np.isfinite(dlam.sum()):
            f.x[:6, 0] += dlam / scale[:6]
            x_pred = f.x[:, 0] * scale
            h[4:8] += meas.excursion_jacobian[:, :6] @ dlam
            h[9:15] = self._expected_residual

        z_sensor = reading.stacked()
        y = np.concatenate([z_sensor, np.zeros(6)]) - h
        y_s = y / self._sigma
        h_s = big_h * self._h_scale

        newly = self._check_stuck(z_sensor, h[:N_SENSOR_ROWS])
        usable = np.ones(N_ROWS, dtype=bool)
        usable[:N_SENSOR_ROWS] = np.isfinite(z_sensor) & ~self._flagged

        y_c, s_c = self._innovations(h_s, y_s)
        results, rows = self._gate(y, y_c, s_c, usable)

        if results["excursion"].status == REJECTED:
            self._excursion_rejections += 1
        elif results["excursion"].status != UNAVAILABLE:
            self._excursion_rejections = 0

        self._accept_references(z_sensor, h[:N_SENSOR_ROWS], results)
        idx = np.flatnonzero(rows)
        h_used = h_s[idx]
        y_used = y_s[idx].reshape(-1, 1)
        # filterpy's update with our stacked, whitened rows: z = y, h(x) = 0 at the
        # prediction, so x += K y. Its Joseph form keeps P symmetric.
        f.update(y_used, lambda _x: h_used, lambda _x: np.zeros((len(idx), 1)), R=np.eye(len(idx)))
        f.tangent = tangent_s
        x_post = f.x[:, 0] * scale
        self._expected_residual = h[9:15] + meas.jacobian @ (x_post - x_pred)
        groups = tuple(results[name] for name in GROUPS)
        relocalized = False
        if self._excursion_rejections >= cfg.relocalize_after:
            self._excursion_rejections = 0
            relocalized = self._relocalize(z_sensor[4:8], usable[4:8])
            x_post = f.x[:, 0] * scale
        return self._finish(x_post, meas.residual, groups, newly, relocalized)

    def predict(self, commanded_delta_tau: np.ndarray) -> None:
        """Only the prediction of an update: move along the tangent by the
        commanded tau change and grow the covariance by one period's process noise.

        Parameters
        ----------
        commanded_delta_tau
            (3,) [N, N, m] commanded change of tau over the period.
        """
        self._predict(_vector(commanded_delta_tau, (3,), "commanded_delta_tau"))

    # -- pieces of an update -------------------------------------------------

    def _predict(self, dtau: np.ndarray) -> np.ndarray:
        """Predict along the tangent; returns the prior tau1, tau2 (2,) [N]."""
        f = self._filter
        scale = self._scale
        tau_var_s = ((self._drive_std + self.config.drive_rate_fraction * np.abs(dtau)) / scale[_TAU]) ** 2
        phi_s = f.tangent
        f.Q = (phi_s * tau_var_s) @ phi_s.T + self._model_q_s
        tau_before: np.ndarray = f.x[6:8, 0] * scale[6:8]
        f.predict(u=(dtau / scale[_TAU]).reshape(3, 1))
        return tau_before


    def _innovations(self, h_s: np.ndarray, y_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whitened innovations and their covariance, sensors given the constraint.

        The sensor groups are tested as they would be after fusing F = 0
        first: the process noise off the manifold (``model_*``), which the
        constraint removes at once, must not widen their gates. The stacked
        update that follows is the same as fusing sequentially.

        Returns
        -------
        y_c
            (15,) sensor rows conditioned on the constraint, constraint rows plain.
        s_c
            (15, 15) whose diagonal blocks are the matching covariances.
        """
        p = self._filter.P
        h_f = h_s[9:15]
        ph_f = p @ h_f.T
        s_f = h_f @ ph_f + np.eye(6)
        gain = np.linalg.solve(s_f, ph_f.T).T
        p_c = p - gain @ ph_f.T
        h_z = h_s[:9]
        y_c = y_s.copy()
        y_c[:9] -= h_z @ (gain @ y_s[9:15])
        s_c = np.zeros((N_ROWS, N_ROWS))
        s_c[:9, :9] = h_z @ p_c @ h_z.T + np.eye(9)
        s_c[9:, 9:] = s_f
        return y_c, s_c

    def _gate(
        self, y: np.ndarray, y_s: np.ndarray, s_full: np.ndarray, usable: np.ndarray
    ) -> tuple[dict[str, GroupResult], np.ndarray]:
        """Test each sensor group; the constraint is always fused."""
        results: dict[str, GroupResult] = {}
        rows = np.zeros(N_ROWS, dtype=bool)
        all_usable = bool(usable.all())
        # Every group's NIS from one solve: the group blocks of S, block-diagonal,
        # unusable rows replaced by identity rows with zero innovation.
        blocks = np.where(self._block_mask, s_full, 0.0)
        y_b = y_s.copy()
        if not all_usable:
            bad = ~usable
            blocks[bad, :] = 0.0
            blocks[:, bad] = 0.0
            blocks[bad, bad] = 1.0
            y_b[bad] = 0.0
        terms = y_b * np.linalg.solve(blocks, y_b)
        for name in GROUPS:
            sl = GROUP_ROWS[name]
            if all_usable:
                idx = _GROUP_INDEX[name]
                excluded: tuple[str, ...] = ()
            else:
                idx = _GROUP_INDEX[name][usable[sl]]
                excluded = tuple(CHANNELS[i] for i in range(sl.start, sl.stop) if i < N_SENSOR_ROWS and not usable[i])
            if len(idx) == 0:
                results[name] = GroupResult(name, UNAVAILABLE, np.nan, 0, np.nan, y[sl].copy(), excluded)
                continue
            nis = float(terms[sl].sum())
            if name == "constraint":
                rows[idx] = True
                results[name] = GroupResult(name, ACCEPTED, nis, len(idx), np.inf, y[sl].copy(), excluded)
                continue
            gate = self._gates[len(idx)]
            status, used = ACCEPTED, idx
            if nis > gate:
                status, used = REJECTED, idx[:0]
                if len(idx) > 1:
                    # One bad channel (a spike) should not cost the group: drop the
                    # channel whose removal lowers the NIS most, if that passes.
                    best = min((_nis(y_s, s_full, np.delete(idx, k)), k) for k in range(len(idx)))
                    if best[0] <= self._gates[len(idx) - 1]:
                        status, used = PARTIAL, np.delete(idx, best[1])
                        excluded = (*excluded, CHANNELS[idx[best[1]]])
            rows[used] = True
            results[name] = GroupResult(name, status, nis, len(idx), gate, y[sl].copy(), excluded)
        return results, rows

    def _cross_kink(self, crossed: list[int], tangent_s: np.ndarray, tau_pred: np.ndarray) -> None:
        """Redo the part of the prediction past a tension's zero with the far side's Phi.

        The part p past zero moved lambda by Phi_old p but should have by
        Phi_new p; and since p grows one for one with the prior tension, the
        transition Jacobian is I + (Phi_new - Phi_old) e_tau^T, which the
        covariance must see too (else it keeps the near side's correlation
        between tension and lambda, and the update moves along the wrong
        tangent).
        """
        f = self._filter
        q = f.Q
        jump = np.eye(9)
        for i in crossed:
            col = 6 + i
            diff = tangent_s[:, i] - f.tangent[:, i]
            f.x[:, 0] += diff * (tau_pred[i] / self._scale[col])
            jump[:, col] += diff
        f.P = jump @ (f.P - q) @ jump.T + q

    def _relocalize(self, excursion_m: np.ndarray, usable: np.ndarray) -> bool:
        """Find the equilibrium branch the excursions agree with; True if it moved.

        The linearised update cannot cross between branches (they are far
        apart and separated by a fold or the obstacle), so this solves the
        statics at the estimated tau from each seed - the current lambda, the
        free-space start Lambda(0) = 0 and the caller's ``branch_hints`` -
        and keeps the stable, collision-free equilibrium whose predicted
        excursions fit the readings best. A few solves, once; not a per-cycle cost.
        """
        if not np.any(usable):
            return False
        model = self.model
        robot = model.robot
        x = self.x
        tau = np.clip(x[6:], robot.tau_lower, robot.tau_upper)
        sigma = self.config.excursion_std_m
        best: tuple[float, np.ndarray, Measurement] | None = None
        current_misfit = np.inf
        seen: list[np.ndarray] = []
        for k, seed in enumerate([x[:6], None, *self._branch_hints]):
            eq = model.solve(tau, seed)
            # A shape through an obstacle's solid is no place the rod can be.
            if not eq.valid or any(np.allclose(eq.lam, other, rtol=0.0, atol=1e-6) for other in seen):
                continue
            seen.append(eq.lam)
            meas = model.measure(eq.lam, tau)
            misfit = float(np.sum(((excursion_m - meas.tendon_excursions_m)[usable] / sigma) ** 2))
            if k == 0:
                current_misfit = misfit
            if best is None or misfit < best[0]:
                best = (misfit, eq.lam, meas)
        if best is None or best[0] >= current_misfit:
            return False
        _, lam, meas = best
        f = self._filter
        scale = self._scale
        p_tau = f.P[6:, 6:].copy()
        tangent_s = self._scaled_tangent((meas.jacobian[:, :6], meas.jacobian[:, 6:]))
        # On the new branch lambda is what tau makes it: its covariance is tau's
        # mapped through the tangent, plus the drift allowance.
        f.x = (np.concatenate([lam, tau]) / scale).reshape(9, 1)
        f.P = tangent_s @ p_tau @ tangent_s.T + np.diag(self._model_var_s)
        f.tangent = tangent_s
        self._expected_residual = meas.residual
        # The jump is no evidence that a sensor stood still.
        self._ref_z[:] = np.nan
        self._still_tests[:] = 0
        return True

    def _check_stuck(self, z: np.ndarray, h: np.ndarray) -> tuple[str, ...]:
        """Flag channels that stood still while the model says they moved."""
        cfg = self.config
        fresh = np.isfinite(z) & np.isnan(self._ref_z)
        self._ref_z[fresh] = z[fresh]
        self._ref_h[fresh] = h[fresh]
        moved_h = np.abs(h - self._ref_h)
        due = np.isfinite(z) & ~self._flagged & (moved_h > cfg.stuck_motion_sigmas * self._sigma[:N_SENSOR_ROWS])
        still = due & (np.abs(z - self._ref_z) < cfg.stuck_ratio * moved_h)
        # One still sample can be a spike that cancelled a cycle's motion; a
        # stuck channel stays still test after test (its reference stays put).
        self._still_tests[still] += 1
        stuck = still & (self._still_tests >= cfg.stuck_tests)
        self._due = due & ~still
        if not stuck.any():
            return ()
        self._flagged |= stuck
        return tuple(CHANNELS[i] for i in np.flatnonzero(stuck))

    def _accept_references(self, z: np.ndarray, h: np.ndarray, results: dict[str, GroupResult]) -> None:
        """Channels that passed a stuck test move their reference, unless their
        group was rejected (a spike must not become the reference)."""
        due = self._due.copy()
        for name in SENSOR_GROUPS:
            if not results[name].fused:
                due[GROUP_ROWS[name]] = False
        self._ref_z[due] = z[due]
        self._ref_h[due] = h[due]
        self._still_tests[due] = 0

    def _unavailable_groups(self) -> tuple[GroupResult, ...]:
        return tuple(
            GroupResult(n, UNAVAILABLE, np.nan, 0, np.nan, np.full(GROUP_ROWS[n].stop - GROUP_ROWS[n].start, np.nan), ())
            for n in GROUPS
        )

    def _finish(
        self,
        x: np.ndarray,
        residual: np.ndarray,
        groups: tuple[GroupResult, ...],
        newly: tuple[str, ...],
        relocalized: bool = False,
    ) -> EstimatorUpdate:
        result = EstimatorUpdate(
            cycle=self._cycle,
            lam=x[:6].copy(),
            tau=x[6:].copy(),
            covariance=self.covariance,
            groups=groups,
            flagged=self.flagged,
            newly_flagged=newly,
            relocalized=relocalized,
            predicted_residual=np.asarray(residual, dtype=float).copy(),
        )
        self._last = result
        return result


def _nis(y_s: np.ndarray, s_full: np.ndarray, idx: np.ndarray) -> float:
    y = y_s[idx]
    return float(y @ np.linalg.solve(s_full[np.ix_(idx, idx)], y))
