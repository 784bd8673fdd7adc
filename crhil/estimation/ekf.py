"""An extended Kalman filter on the manifold F(lambda, tau) = 0.

State
    x = (lambda, tau) in R^9: lambda = C u(0) [N m, N] and tau = (t1, t2, l)
    [N, N, m]. tau stays in the state although the drives command it: the
    load cells and the elongation encoder measure it with noise, the
    commanded change is not the actual one, and the excursions (encoders,
    ~1 um) pin tau better than the load cells do. A reduced lambda-only state
    would have to trust tau, and would lose that.

Scaling
    Inside, the filter works on the dimensionless x_s = x / d with d one
    tension sigma's worth of each unit (moments sigma_T r_t, forces and
    tensions sigma_T, length sigma_l), and on measurements divided by their
    own sigmas (so R = I). Raw units would mix 1e-12 m^2 with 1 N^2 in one
    innovation covariance.

Process model (``predict``)
    x_pred = x + Phi dtau_cmd, Phi = [-F_lambda^-1 F_tau; I] (the chart
    basis), with Q = Phi Q_tau Phi^T + Q_model: the drives' tracking error
    moves the state along the manifold, model drift off it. The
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

Arithmetic: filterpy's, without filterpy
    The predict and the update are filterpy's ``ExtendedKalmanFilter``
    equations (P + Q with F = I; S = H P H^T + R, K = P H^T S^-1, the
    Joseph form (I - K H) P (I - K H)^T + K R K^T) in the same order,
    written out with LAPACK called directly: filterpy's ``scipy.linalg.inv``
    (its checks and condition estimate), its copies of x, P and z, and
    numpy.linalg's per-call wrappers cost more than the 15 x 9 algebra. S
    is still inverted as ``scipy.linalg.inv`` does (getrf + getri, the same
    bits): from the wide default prior cond(S) ~ 1e9, and a solve in its
    place, although nearer the exact gain, moves the first estimates by
    ~1e-3 sigma. One S serves the gate too (its covariances given the
    constraint are S's Schur complement). The filterpy implementation is
    kept as the reference
    (:class:`crhil.estimation.reference.FilterpyManifoldEstimator`, this
    class with only ``_move`` and ``_correct`` done by filterpy); on the
    same samples the two take the same decisions and agree to ~1e-11 sigma
    (``tests/unit/test_estimation_reference.py``).

The compiled kernel
    That numpy path (``compiled=False``; the reference's, always) is the
    definition. By default the common update runs in C instead
    (:mod:`crhil.estimation.kernel`): the prediction, the model's compiled
    ``measure`` called from C (no Python plumbing), the corrector, S, the
    gate's values, the stuck test and the all-rows Joseph update, each one
    ctypes call on one block of doubles. Python keeps every decision and
    falls back to numpy for what the kernel does not cover: a tension
    crossing zero, a partial or rejected group, a missing or flagged
    channel (the gate and the correction), non-finite model values, and
    any update whose previous trace(S) exceeded ``kernel.TRACE_LIMIT``
    (cond(S) <= trace(S) since S >= I: the kernel's different rounding is
    only safe on a well-conditioned S, so the first update from the wide
    prior and the next, decided on the first's S, are numpy's, bit for
    bit). On the same samples the kernel and the numpy path take the same
    decisions and agree to ~1e-11 sigma
    (``tests/unit/test_estimation_kernel.py``).

Cost and rate
    One model evaluation per update, at the predicted state, gives the
    excursions, F, [F_lambda F_tau] (the constraint row, the corrector and
    next cycle's Phi) in one call; the rest is 15 x 9 linear algebra. A
    tension crossing zero costs a numpy update; a relocalisation costs a
    few solves, once. ``python -m crhil.bench.estimation`` times it beside
    the filterpy reference on the same samples; on this shared 2-core
    machine, load 3.5-4.5, side by side: ~190 us median per update (numpy
    path: ~400 us), of which ~120 us is the model's compiled ``measure``
    called from the kernel (24 RK4 steps with 9 sensitivity directions;
    ~150 us through ``StaticsModel.measure``'s Python call) and ~65 us the
    filter, gating and result (numpy: ~230 us; filterpy's: ~320 us). It runs
    off the control cycle, in the executor's supervisor
    (``crhil.execution.supervisor``), at 50 Hz by default (every 10th cycle
    of the 500 Hz loop, with the commanded tau change summed over the
    skipped cycles), told its period ``dt_s``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.linalg import lapack
from scipy.stats import chi2

from crhil.errors import ConfigError
from crhil.estimation.config import EstimatorConfig
from crhil.estimation.kernel import TRACE_LIMIT, Kernel, new_kernel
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
)
from crhil.model import Measurement, StaticsModel, branches
from crhil.model.parameters import tendon_tensions
from crhil.model.stability import Check
from crhil.model.statics import backend_for

_TAU = slice(6, 9)
_EYE3 = np.eye(3)
_EYE9 = np.eye(9)
_EYE15 = np.eye(N_ROWS)
_GROUP_INDEX = {name: np.arange(sl.start, sl.stop) for name, sl in GROUP_ROWS.items()}
_ALL_ROWS = np.arange(N_ROWS)
_ALL_USABLE = np.ones(N_SENSOR_ROWS, dtype=bool)
_ALL_USABLE.flags.writeable = False
_SENSOR_SLICES = tuple(GROUP_ROWS[name] for name in SENSOR_GROUPS)
_SENSOR_STARTS = np.array([sl.start for sl in _SENSOR_SLICES])
_dgesv = lapack.dgesv
_dgetrf = lapack.dgetrf
_dgetri = lapack.dgetri
_sum = np.add.reduce
_count = np.count_nonzero


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b by LU with partial pivoting (LAPACK dgesv, as numpy.linalg.solve).

    Raises ``numpy.linalg.LinAlgError`` where numpy.linalg.solve would (an
    exactly singular ``a``), at a tenth of its cost on these small systems.
    """
    _, _, x, info = _dgesv(a, b)
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return x  # type: ignore[no-any-return]


def _inverse(a: np.ndarray) -> np.ndarray:
    """a^-1 by LU (LAPACK dgetrf + dgetri): what ``scipy.linalg.inv`` computes
    for a general matrix, bit for bit, without its checks and condition estimate."""
    lu, piv, info = _dgetrf(a)
    if info == 0:
        inv, info = _dgetri(lu, piv)
    if info != 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return inv  # type: ignore[no-any-return]


def _vector(value: np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise EstimationError(f"{name} must have shape {shape}, got {array.shape}")
    if not math.isfinite(_sum(array, None)):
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
    compiled
        Do the common update's arithmetic in C (:mod:`crhil.estimation.kernel`)
        where a compiler is available; False: numpy only. A subclass that
        overrides ``_move`` or ``_correct`` (the filterpy reference) always
        runs on numpy, through its own steps.
    check
        Which equilibria :meth:`_relocalize` may move to; None: the energy
        check (a minimum: a rod does not stay on a saddle, so readings that
        fit one are no evidence the robot is there).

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
        compiled: bool = True,
        check: Check | None = None,
    ) -> None:
        self.model = model
        self.check = Check(explain=False) if check is None else check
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
        self._scale_tau = self._scale[_TAU].copy()
        self._sigma = np.array(
            [cfg.tension_std_n] * 4 + [cfg.excursion_std_m] * 4 + [cfg.length_std_m]
            + [cfg.residual_moment_std_nm] * 3 + [cfg.residual_force_std_n] * 3
        )
        self._sensor_sigma = self._sigma[:N_SENSOR_ROWS].copy()
        # Whitening of H: H_s = H * d[None, :] / sigma[:, None].
        self._h_scale = self._scale[None, :] / self._sigma[:, None]
        self._outer_scale = np.outer(self._scale, self._scale)
        self._tangent_scale = self._scale[6:][None, :] / self._scale[:, None]
        # Phi's scaled rows: lambda's (negated, for -F_lambda^-1 F_tau) and tau's (constant).
        self._neg_tangent_head = -self._tangent_scale[:6]
        self._tangent_tail = np.zeros((9, 3))
        self._tangent_tail[6:] = _EYE3 * self._tangent_scale[6:]
        self._drive_std = walk * np.array([cfg.drive_tension_std_n, cfg.drive_tension_std_n, cfg.drive_length_std_m])
        # Entries of the sensors' 9 x 9 innovation covariance inside one group's block.
        self._block_mask = np.zeros((N_SENSOR_ROWS, N_SENSOR_ROWS), dtype=bool)
        for sl in _SENSOR_SLICES:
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
        # Each sensor group with every channel: name, rows, dof, gate.
        self._whole_groups = tuple(
            (name, sl, sl.stop - sl.start, self._gates[sl.stop - sl.start])
            for name, sl in zip(SENSOR_GROUPS, _SENSOR_SLICES, strict=True)
        )
        self._stuck_motion = cfg.stuck_motion_sigmas * self._sensor_sigma
        # Work rows of one update, reused: the stacked prediction h (15,), its
        # Jacobian H (15, 9) (the length row and the tension rows' zeros are
        # constant) and the readings with the constraint's zeros (15,).
        self._h = np.zeros(N_ROWS)
        self._big_h = np.zeros((N_ROWS, 9))
        self._big_h[8, 8] = 1.0
        self._tension_slopes: tuple[float, float] | None = None  # those in _big_h's tension rows
        self._z = np.zeros(N_ROWS)
        # Right-hand sides, in LAPACK's order, of the corrector's solve [F_tau drift]
        # (6, 4) and of the gate's [S_fs y_f] (6, 10).
        self._corrector_rhs = np.zeros((6, 4), order="F")
        self._gate_rhs = np.zeros((N_ROWS - N_SENSOR_ROWS, N_SENSOR_ROWS + 1), order="F")
        cls = type(self)
        own_steps = cls._move is ManifoldEstimator._move and cls._correct is ManifoldEstimator._correct
        self._kernel = new_kernel() if compiled and own_steps else None
        if self._kernel is not None:
            f = self._kernel.fields
            f["scale"][:] = self._scale
            f["sigma"][:] = self._sigma
            f["h_scale"][:] = self._h_scale
            f["drive_std"][:] = self._drive_std
            f["rate_fraction"][:] = cfg.drive_rate_fraction
            f["model_var"][:] = self._model_var_s
            f["neg_head"][:] = self._neg_tangent_head
            f["tail"][:] = self._tangent_tail[6:]
            f["stuck_motion"][:] = self._stuck_motion
            f["stuck_ratio"][:] = cfg.stuck_ratio
            f["stuck_tests"][:] = cfg.stuck_tests
            # The model's own compiled measure, called from the kernel (not through a
            # wrapper or a subclass's measure, which stay Python calls).
            if type(model) is StaticsModel and model.compiled:
                address = backend_for(model.layout).entry_address("measure")
                if address is not None:
                    self._kernel.use_model(address, model.params)
            # The stuck test's state lives in the kernel's block, seen here through views.
            self._ref_z, self._ref_h, self._still_tests = f["ref_z"], f["ref_h"], f["still"]
        else:
            self._ref_z = np.empty(N_SENSOR_ROWS)
            self._ref_h = np.empty(N_SENSOR_ROWS)
            self._still_tests = np.zeros(N_SENSOR_ROWS, dtype=int)
        self._flagged = np.zeros(N_SENSOR_ROWS, dtype=bool)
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
        # Scaled state (9,), covariance (9, 9) and chart basis Phi (9, 3).
        self._x = np.concatenate([lam, tau]) / self._scale
        self._p = p_s
        residual, f_lam, f_tau = self.model.residual_jacobian(lam, tau)
        self._tangent = self._scaled_tangent((f_lam, f_tau))
        self._q = np.zeros((9, 9))
        # F at the current estimate, linearised: what the next prediction should keep.
        self._expected_residual = residual
        self._cycle = 0
        self._excursion_rejections = 0
        self._ref_z[:] = np.nan
        self._ref_h[:] = np.nan
        self._still_tests[:] = 0
        self._last: EstimatorUpdate | None = None
        # trace(S) of the last update: the kernel's rounding is safe only below TRACE_LIMIT.
        self._trace = math.inf
        # The state arrays whose values the kernel's block holds (set when it wrote them).
        self._in_block: tuple[np.ndarray | None, ...] = (None,) * 4

    def use_world(self, model: StaticsModel, *, lam: np.ndarray, tau: np.ndarray, covariance: np.ndarray) -> None:
        """Estimate in another world of the same layout (the world filter's estimate), from
        (lambda, tau) with ``covariance``: the kernel calls the new world's parameters."""
        if model.layout != self.model.layout:
            raise EstimationError("use_world needs a model of the same layout")
        self.model = model
        if self._kernel is not None and self._kernel.calls_model:
            address = backend_for(model.layout).entry_address("measure")
            if address is not None:
                self._kernel.use_model(address, model.params)
        cycle, rejections, trace = self._cycle, self._excursion_rejections, self._trace
        self.reset(lam=lam, tau=tau, covariance=covariance)
        # The run goes on: a branch the excursions keep refusing is still refused, and a
        # covariance of the same size as before keeps S as well conditioned (the kernel's case).
        self._cycle, self._excursion_rejections, self._trace = cycle, rejections, trace

    def drive_std(self, dtau: np.ndarray) -> np.ndarray:
        """One update's drive tracking sigma (3,) [N, N, m] for a commanded change ``dtau``:
        the part that does not scale with the motion plus ``drive_rate_fraction`` of it."""
        return self._drive_std + self.config.drive_rate_fraction * np.abs(dtau)

    def set_excursion_std(self, std_m: np.ndarray) -> None:
        """The excursions' noise (4,) [m] from the next update on (the encoders' own by default).

        The world's estimator sets it to what the world's uncertainty leaves
        of an excursion the model predicts, beside the encoder's noise: a
        world known to millimetres predicts the excursions to tens of
        micrometres, and fused at 1 um they would pull tau and lambda to
        explain what only the world can. The stuck test keeps the encoders'
        own sigma.
        """
        std = _vector(std_m, (4,), "excursion std")
        if not np.all(std > 0.0):
            raise EstimationError(f"excursion std must be positive, got {std.tolist()}")
        self._sigma[4:8] = std
        self._h_scale[4:8] = self._scale[None, :] / std[:, None]
        if self._kernel is not None:
            f = self._kernel.fields
            f["sigma"][:] = self._sigma
            f["h_scale"][:] = self._h_scale

    def unflag(self, names: Sequence[str]) -> None:
        """Trust the named channels again, their stuck tests restarted (a flag the model's error
        raised, not the sensor's)."""
        for name in names:
            i = CHANNELS.index(name)
            self._flagged[i] = False
            self._ref_z[i] = np.nan
            self._still_tests[i] = 0

    def clear_flags(self) -> None:
        """Trust every channel again (after the operator fixed a sensor)."""
        self._flagged[:] = False
        self._ref_z[:] = np.nan
        self._still_tests[:] = 0

    @property
    def flagged(self) -> tuple[str, ...]:
        """Channels flagged stuck, in ``CHANNELS`` order."""
        return tuple(CHANNELS[i] for i in np.flatnonzero(self._flagged)) if _count(self._flagged) else ()

    @property
    def x(self) -> np.ndarray:
        """Current estimate (lambda, tau), (9,) [N m, N, N, N, m]."""
        return self._x * self._scale  # type: ignore[no-any-return]

    @property
    def covariance(self) -> np.ndarray:
        """(9, 9) current covariance, raw units squared."""
        return self._p * self._outer_scale  # type: ignore[no-any-return]

    @property
    def last(self) -> EstimatorUpdate | None:
        return self._last

    def _scaled_tangent(self, f_jacobians: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Phi = [-F_lambda^-1 F_tau; I] in scaled units (``branches.tangent``, scaled)."""
        f_lam, f_tau = f_jacobians
        phi = self._tangent_tail.copy()
        # -a * d is a * -d, bit for bit: the same Phi as ``_tangent_from``'s.
        np.multiply(branches.tangent(f_lam, f_tau), self._tangent_scale[:6], out=phi[:6])
        return phi

    def _tangent_from(self, f_lam_inv_f_tau: np.ndarray) -> np.ndarray:
        """Phi = [-F_lambda^-1 F_tau; I] in scaled units, from F_lambda^-1 F_tau (6, 3) that the
        corrector's one factorisation of F_lambda already solved (``branches.tangent``'s sign is in
        the scale)."""
        phi = self._tangent_tail.copy()
        # -a * d is a * -d, bit for bit.
        np.multiply(f_lam_inv_f_tau, self._neg_tangent_head, out=phi[:6])
        return phi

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
        scale = self._scale
        self._cycle += 1
        # The compiled kernel while S is well conditioned (see crhil.estimation.kernel).
        kernel = self._kernel if self._trace <= TRACE_LIMIT else None

        if kernel is not None:
            f = kernel.fields
            if not (self._x is self._in_block[0] and self._p is self._in_block[1]
                    and self._tangent is self._in_block[2] and self._expected_residual is self._in_block[3]):
                # The state moved on numpy since the kernel last wrote it: copy it in.
                f["x"][:] = self._x
                f["p"][:] = self._p
                f["tangent"][:] = self._tangent
                f["expected"][:] = self._expected_residual
            f["dtau"][:] = dtau
            # Bit i: tension i crossed zero in the prediction (Phi jumps there: numpy's case).
            crossing = kernel.predict()
            meas: Measurement | None = None
            if not crossing:
                z = f["z"]
                z[0:4] = reading.tension_n
                z[4:8] = reading.excursion_m
                z[8] = reading.length_m
                # The one model evaluation of the update.
                if kernel.calls_model:
                    # Called from the kernel: its outputs land in the block.
                    status = kernel.measure_prepare()
                else:
                    meas = self.model.measure(f["x_pred"][:6].copy(), f["x_pred"][6:].copy())
                    f["residual"][:] = meas.residual
                    f["jac"][:] = meas.jacobian
                    f["exc"][:] = meas.tendon_excursions_m
                    f["exc_jac"][:] = meas.excursion_jacobian
                    status = kernel.prepare()
                if status == 2:  # S_ff singular (it cannot be, S >= I): the gate on numpy
                    self._x = f["x"].copy()
                    self._p = f["p"].copy()
                if status == 0 or status == 2:
                    # (views of the block: read only during this update, which copies what it keeps)
                    return self._correct_and_finish(
                        f["residual"], f["jac"], f["x_pred"], f["h"], f["y"], f["y_s"], f["h_s"], f["s"],
                        None, f["tangent_new"].copy(), z, kernel if status == 0 else None,
                    )
                if meas is None:
                    meas = Measurement(f["residual"].copy(), f["jac"].copy(), f["exc"].copy(),
                                       f["exc_jac"].copy(), f["tip"][0:3].copy())
            # A case the kernel leaves to numpy: continue from its prediction.
            x_pred = f["x_pred"].copy()
            self._x = f["x"].copy()
            self._p = f["p"].copy()
            self._q = f["q"].copy()
            if meas is None:
                meas = self.model.measure(x_pred[:6], x_pred[6:])
            return self._update_from(meas, reading, x_pred, [i for i in (0, 1) if crossing >> i & 1])

        t1_before, t2_before = self._predict(dtau)
        x_pred = self._x * scale
        lam, tau = x_pred[:6], x_pred[6:]
        t1, t2 = float(tau[0]), float(tau[1])
        # A tension through zero changes which tendon pulls: Phi jumps there.
        crossed = [i for i, prior, now in ((0, t1_before, t1), (1, t2_before, t2)) if prior * now < 0.0]
        # The one model evaluation of the update.
        meas = self.model.measure(lam, tau)
        return self._update_from(meas, reading, x_pred, crossed)

    def _update_from(
        self, meas: Measurement, reading: SensorReading, x_pred: np.ndarray, crossed: list[int]
    ) -> EstimatorUpdate:
        """The update after the prediction and the model call, on numpy."""
        scale = self._scale
        tau = x_pred[6:]
        t1, t2 = float(tau[0]), float(tau[1])
        jac = meas.jacobian
        exc_jac = meas.excursion_jacobian
        h = self._h
        big_h = self._big_h
        # The load cells, T(tau) (``sensors.tension_model``), written in place; their
        # Jacobian's slopes change only where a tension changes sign.
        h[0:4] = tendon_tensions(tau)
        slopes = (1.0 if t1 > 0.0 else 0.5 if t1 == 0.0 else 0.0, 1.0 if t2 > 0.0 else 0.5 if t2 == 0.0 else 0.0)
        if slopes != self._tension_slopes:
            for axis, pos in enumerate(slopes):
                big_h[axis, 6 + axis] = pos
                big_h[axis + 2, 6 + axis] = -(1.0 - pos)
            self._tension_slopes = slopes
        h[4:8] = meas.tendon_excursions_m
        h[8] = tau[2]
        h[9:15] = meas.residual
        big_h[4:8] = exc_jac
        big_h[9:15] = jac
        # A sum is NaN or inf if any term is: one reduction instead of a mask.
        if not math.isfinite(_sum(h) + _sum(big_h, None)):
            return self._finish(x_pred, meas.residual, self._unavailable_groups(), ())

        f_lam = jac[:, :6]
        if crossed:
            tangent_s = self._scaled_tangent((f_lam, jac[:, 6:]))
            self._cross_kink(crossed, tangent_s, tau)
            x_moved = self._x * scale
            shift = x_moved - x_pred
            x_pred = x_moved
            h[4:8] = meas.tendon_excursions_m + exc_jac @ shift
            h[9:15] = meas.residual + jac @ shift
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
                rhs = self._corrector_rhs
                rhs[:, :3] = jac[:, 6:]
                rhs[:, 3] = drift
                sol = _solve(f_lam, rhs)
                tangent_s = self._tangent_from(sol[:, :3])
                dlam = -sol[:, 3]
            else:
                dlam = -_solve(f_lam, drift)
        except np.linalg.LinAlgError:
            # F_lambda singular: a fold. Keep last cycle's Phi and skip the corrector.
            tangent_s = self._tangent if tangent_s is None else tangent_s
            dlam = np.zeros(6)
        if math.isfinite(_sum(dlam)):
            self._x[:6] += dlam / scale[:6]
            x_pred = self._x * scale
            h[4:8] += exc_jac[:, :6] @ dlam
            h[9:15] = self._expected_residual

        z = self._z
        z[0:4] = reading.tension_n
        z[4:8] = reading.excursion_m
        z[8] = reading.length_m
        y = z - h
        y_s = y / self._sigma
        h_s = big_h * self._h_scale
        # H P H^T + R of every row: the gate's covariances and, when every row is
        # fused (the common case), the update's S.
        pht = self._p @ h_s.T
        s_all = h_s @ pht
        s_all += _EYE15  # + R = I, as filterpy adds it (off the diagonal x + 0.0 is x)
        return self._correct_and_finish(meas.residual, jac, x_pred, h, y, y_s, h_s, s_all, pht, tangent_s,
                                        z[:N_SENSOR_ROWS], None)

    def _correct_and_finish(
        self,
        residual: np.ndarray,
        jacobian: np.ndarray,
        x_pred: np.ndarray,
        h: np.ndarray,
        y: np.ndarray,
        y_s: np.ndarray,
        h_s: np.ndarray,
        s_all: np.ndarray,
        pht: np.ndarray | None,
        tangent_s: np.ndarray,
        z_sensor: np.ndarray,
        kernel: Kernel | None,
    ) -> EstimatorUpdate:
        """Stuck test, gate, correction and result, from the model's F (6,) and [F_lambda
        F_tau] (6, 9) at the prediction ``x_pred`` (9,, after the corrector) and the stacked
        rows (``h`` (15,), ``y``, ``y_s``, whitened ``h_s`` (15, 9), ``s_all`` = H_s P H_s^T
        + I (15, 15), ``pht`` = P H_s^T or None); ``kernel``: the compiled kernel holding
        these rows and the gate's values, or None (numpy)."""
        cfg = self.config
        scale = self._scale
        h_sensor = h[:N_SENSOR_ROWS]
        if kernel is not None:
            f = kernel.fields
            f["flagged"][:] = self._flagged
            code = kernel.stuck()
            newly: tuple[str, ...] = ()
            if code & 511:
                newly = tuple(CHANNELS[i] for i in range(N_SENSOR_ROWS) if code >> i & 1)
                self._flagged |= f["flagged"] != 0.0
            all_usable = bool(code >> 9)
            self._trace = float(f["trace"][0])
            usable = _ALL_USABLE if all_usable else np.isfinite(z_sensor) & ~self._flagged
        else:
            finite = np.isfinite(z_sensor)
            newly = self._check_stuck(z_sensor, h_sensor, finite)
            all_usable = False
            self._trace = float(s_all.trace())
            usable = finite & ~self._flagged

        if all_usable:
            assert kernel is not None
            results, rows = self._gate_decide(y, usable, f["y_c"], f["s_c"], f["group_nis"].tolist(),
                                              float(f["nis_f"][0]))
        else:
            results, rows = self._gate_decide(y, usable, *self._gate_values(y_s, s_all, usable))

        excursion = results["excursion"].status
        if excursion == REJECTED:
            self._excursion_rejections += 1
        elif excursion != UNAVAILABLE:
            self._excursion_rejections = 0

        if kernel is not None and rows is None and kernel.correct() == 0:
            # (the kernel moved the references too, as _accept_references does)
            f = kernel.fields
            self._x = f["x"].copy()
            self._p = f["p"].copy()
            self._tangent = tangent_s
            self._expected_residual = f["expected"].copy()
            self._in_block = (self._x, self._p, self._tangent, self._expected_residual)
            x_post = f["x_post"].copy()
        else:
            if kernel is not None:
                self._due = kernel.fields["due"] != 0.0
            self._accept_references(z_sensor, h_sensor, None if rows is None else results)
            if kernel is not None:
                self._x = f["x"].copy()
                self._p = f["p"].copy()
            if rows is None:
                if pht is None:
                    pht = self._p @ h_s.T
                self._correct(h_s, y_s, pht, s_all)
            else:
                p = self._p
                idx = np.flatnonzero(rows)
                h_used = h_s[idx]
                pht = p @ h_used.T
                s_used = h_used @ pht
                s_used.flat[:: len(idx) + 1] += 1.0
                self._correct(h_used, y_s[idx], pht, s_used)
            self._tangent = tangent_s
            x_post = self._x * scale
            self._expected_residual = h[9:15] + jacobian @ (x_post - x_pred)
        groups = tuple(results[name] for name in GROUPS)
        relocalized = False
        if self._excursion_rejections >= cfg.relocalize_after:
            self._excursion_rejections = 0
            relocalized = self._relocalize(z_sensor[4:8].copy(), usable[4:8])
            x_post = self._x * scale
        return self._finish(x_post, residual, groups, newly, relocalized)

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

    def _predict(self, dtau: np.ndarray) -> tuple[float, float]:
        """Predict along the tangent (filterpy's predict with F = I); returns the prior tau1, tau2 [N]."""
        scale_tau = self._scale_tau
        tau_var_s = (self.drive_std(dtau) / scale_tau) ** 2
        phi_s = self._tangent
        q = (phi_s * tau_var_s) @ phi_s.T + self._model_q_s
        x = self._x
        t1_before, t2_before = float(x[6]) * float(scale_tau[0]), float(x[7]) * float(scale_tau[1])
        self._move(dtau / scale_tau, q)
        self._q = q
        return t1_before, t2_before

    def _move(self, u_s: np.ndarray, q: np.ndarray) -> None:
        """filterpy's predict with F = I and B = Phi: x += Phi u, P += Q (u (3,) scaled)."""
        # As filterpy's x + B u with a column u: the first update's S (cond ~ 1e9 from the
        # wide prior) is evaluated here, and must not differ from filterpy's by a bit.
        self._x = self._x + (self._tangent @ u_s.reshape(3, 1))[:, 0]
        self._p = self._p + q

    def _correct(self, h_used: np.ndarray, y_used: np.ndarray, pht: np.ndarray, s: np.ndarray) -> None:
        """filterpy's EKF update with the stacked, whitened rows (R = I).

        z = y and h(x) = 0 at the prediction, so x += K y; the Joseph form
        (I - K H) P (I - K H)^T + K K^T keeps P symmetric. ``pht`` is P H^T
        (9, m) and ``s`` = H P H^T + I (m, m), computed as filterpy does; K =
        P H^T S^-1 with S inverted as filterpy does (``_inverse``): the first
        updates from a wide prior have cond(S) ~ 1e9, where any other way
        to form K differs from filterpy's by ~1e-3 sigma in x.
        """
        gain = pht @ _inverse(s)
        self._x = self._x + gain @ y_used
        i_kh = _EYE9 - gain @ h_used
        self._p = i_kh @ self._p @ i_kh.T + gain @ gain.T

    def _gate(
        self, y: np.ndarray, y_s: np.ndarray, s_all: np.ndarray, usable: np.ndarray
    ) -> tuple[dict[str, GroupResult], np.ndarray | None]:
        """Test each sensor group given the constraint; the constraint is always fused.

        The sensor groups are tested as they would be after fusing F = 0
        first: the process noise off the manifold (``model_*``), which the
        constraint removes at once, must not widen their gates. The stacked
        update that follows is the same as fusing sequentially. Given the
        constraint rows f, the sensor rows s have the innovation
        y_s - S_sf S_ff^-1 y_f and its covariance S_ss - S_sf S_ff^-1 S_fs
        (one solve with S_ff).

        Parameters
        ----------
        y
            (15,) raw innovations (kept in the results).
        y_s
            (15,) whitened innovations.
        s_all
            (15, 15) their covariance H P H^T + I.
        usable
            (9,) sensor channels that reported and are not flagged.

        Returns
        -------
        results
            Per group name.
        rows
            (15,) the rows to fuse, or None for all of them.
        """
        return self._gate_decide(y, usable, *self._gate_values(y_s, s_all, usable))

    def _gate_values(
        self, y_s: np.ndarray, s_all: np.ndarray, usable: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, list[float], float]:
        """The gate's arithmetic (see :meth:`_gate`): the sensor rows' innovation
        y_c (9,) and covariance s_c (9, 9) given the constraint, each sensor
        group's NIS over its usable channels and the constraint's NIS."""
        n = N_SENSOR_ROWS
        s_sf = s_all[:n, n:]
        rhs = self._gate_rhs
        rhs[:, :n] = s_all[n:, :n]
        rhs[:, n] = y_s[n:]
        sol = _solve(s_all[n:, n:], rhs)
        s_c = s_all[:n, :n] - s_sf @ sol[:, :n]
        y_c = y_s[:n] - s_sf @ sol[:, n]
        nis_f = float(y_s[n:] @ sol[:, n])
        # The sensor groups' NIS from one solve: the group blocks of S_c,
        # block-diagonal, unusable rows replaced by identity rows with zero innovation.
        blocks = np.where(self._block_mask, s_c, 0.0)
        if _count(usable) == n:
            y_b = y_c
        else:
            y_b = y_c.copy()
            bad = ~usable
            blocks[bad, :] = 0.0
            blocks[:, bad] = 0.0
            blocks[bad, bad] = 1.0
            y_b[bad] = 0.0
        group_nis = np.add.reduceat(y_b * _solve(blocks, y_b), _SENSOR_STARTS).tolist()
        return y_c, s_c, group_nis, nis_f

    def _gate_decide(
        self, y: np.ndarray, usable: np.ndarray, y_c: np.ndarray, s_c: np.ndarray,
        group_nis: list[float], nis_f: float,
    ) -> tuple[dict[str, GroupResult], np.ndarray | None]:
        """The gate's decisions from :meth:`_gate_values`' values (see :meth:`_gate`)."""
        n = N_SENSOR_ROWS
        all_usable = _count(usable) == n
        y_kept = y.copy()
        if all_usable and all(nis <= gate for nis, (_, _, _, gate) in zip(group_nis, self._whole_groups, strict=True)):
            # The common case, every group accepted whole: what the loop below returns for it.
            whole = {name: GroupResult(name, ACCEPTED, nis, dof, gate, y_kept[sl], ())
                     for nis, (name, sl, dof, gate) in zip(group_nis, self._whole_groups, strict=True)}
            whole["constraint"] = GroupResult("constraint", ACCEPTED, nis_f, N_ROWS - n, np.inf, y_kept[n:], ())
            return whole, None
        results: dict[str, GroupResult] = {}
        # None while every row so far is fused (the common case: no index arrays).
        rows: np.ndarray | None = None if all_usable else np.zeros(N_ROWS, dtype=bool)
        for name, sl, nis in zip(SENSOR_GROUPS, _SENSOR_SLICES, group_nis, strict=True):
            if all_usable:
                idx = _GROUP_INDEX[name]
                excluded: tuple[str, ...] = ()
            else:
                idx = _GROUP_INDEX[name][usable[sl]]
                excluded = tuple(CHANNELS[i] for i in range(sl.start, sl.stop) if not usable[i])
            if len(idx) == 0:
                results[name] = GroupResult(name, UNAVAILABLE, np.nan, 0, np.nan, y_kept[sl], excluded)
                continue
            gate = self._gates[len(idx)]
            status, used = ACCEPTED, idx
            if nis > gate:
                status, used = REJECTED, idx[:0]
                if len(idx) > 1:
                    # One bad channel (a spike) should not cost the group: drop the
                    # channel whose removal lowers the NIS most, if that passes.
                    best = min((_nis(y_c, s_c, np.delete(idx, k)), k) for k in range(len(idx)))
                    if best[0] <= self._gates[len(idx) - 1]:
                        status, used = PARTIAL, np.delete(idx, best[1])
                        excluded = (*excluded, CHANNELS[idx[best[1]]])
                if rows is None:
                    # From here on, mark the fused rows (the groups before were fused whole).
                    rows = _ALL_ROWS < sl.start
            if rows is not None:
                rows[used] = True
            results[name] = GroupResult(name, status, nis, len(idx), gate, y_kept[sl], excluded)
        if rows is not None:
            rows[n:] = True
        results["constraint"] = GroupResult("constraint", ACCEPTED, nis_f, N_ROWS - n, np.inf, y_kept[n:], ())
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
        q = self._q
        jump = np.eye(9)
        for i in crossed:
            col = 6 + i
            diff = tangent_s[:, i] - self._tangent[:, i]
            self._x += diff * (tau_pred[i] / self._scale[col])
            jump[:, col] += diff
        self._p = jump @ (self._p - q) @ jump.T + q

    def _relocalize(self, excursion_m: np.ndarray, usable: np.ndarray) -> bool:
        """Find the equilibrium branch the excursions agree with; True if it moved.

        The linearised update cannot cross between branches (they are far
        apart and separated by a fold or the obstacle), so this solves the
        statics at the estimated tau from each seed - the current lambda, the
        free-space start Lambda(0) = 0 and the caller's ``branch_hints`` -
        and keeps the equilibrium ``check`` accepts whose predicted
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
        # A shape through an obstacle's solid, or a saddle of the energy,
        # is no place the rod can be: ``check`` decides which count.
        found = branches.equilibria_at(model, tau, [x[:6], None, *self._branch_hints], self.check)
        for k, eq in found.items():
            meas = model.measure(eq.lam, tau)
            misfit = float(np.sum(((excursion_m - meas.tendon_excursions_m)[usable] / sigma) ** 2))
            if k == 0:
                current_misfit = misfit
            if best is None or misfit < best[0]:
                best = (misfit, eq.lam, meas)
        if best is None or best[0] >= current_misfit:
            return False
        _, lam, meas = best
        scale = self._scale
        p_tau = self._p[6:, 6:].copy()
        tangent_s = self._scaled_tangent((meas.jacobian[:, :6], meas.jacobian[:, 6:]))
        # On the new branch lambda is what tau makes it: its covariance is tau's
        # mapped through the tangent, plus the drift allowance.
        self._x = np.concatenate([lam, tau]) / scale
        self._p = tangent_s @ p_tau @ tangent_s.T + np.diag(self._model_var_s)
        self._tangent = tangent_s
        self._expected_residual = meas.residual
        self._trace = math.inf  # the covariance is new: the next update runs on numpy
        # The jump is no evidence that a sensor stood still.
        self._ref_z[:] = np.nan
        self._still_tests[:] = 0
        return True

    def _check_stuck(self, z: np.ndarray, h: np.ndarray, finite: np.ndarray) -> tuple[str, ...]:
        """Flag channels that stood still while the model says they moved (``finite``: z reported)."""
        cfg = self.config
        ref_z = self._ref_z
        fresh = finite & np.isnan(ref_z)
        if _count(fresh):
            ref_z[fresh] = z[fresh]
            self._ref_h[fresh] = h[fresh]
        moved_h = np.abs(h - self._ref_h)
        due = (moved_h > self._stuck_motion) & finite & ~self._flagged
        if not _count(due):
            self._due = due
            return ()
        still = due & (np.abs(z - ref_z) < cfg.stuck_ratio * moved_h)
        if not _count(still):
            self._due = due
            return ()
        # One still sample can be a spike that cancelled a cycle's motion; a
        # stuck channel stays still test after test (its reference stays put).
        self._still_tests[still] += 1
        stuck = still & (self._still_tests >= cfg.stuck_tests)
        self._due = due & ~still
        if not _count(stuck):
            return ()
        self._flagged |= stuck
        return tuple(CHANNELS[i] for i in np.flatnonzero(stuck))

    def _accept_references(
        self, z: np.ndarray, h: np.ndarray, results: dict[str, GroupResult] | None
    ) -> None:
        """Channels that passed a stuck test move their reference, unless their
        group was rejected (a spike must not become the reference); ``results``
        None: every group was fused whole."""
        due = self._due
        if not _count(due):
            return
        if results is not None:
            due = due.copy()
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
            predicted_residual=np.array(residual, dtype=float),
        )
        self._last = result
        return result


def _nis(y_s: np.ndarray, s_full: np.ndarray, idx: np.ndarray) -> float:
    y = y_s[idx]
    return float(y @ np.linalg.solve(s_full[np.ix_(idx, idx)], y))
