"""The fits behind the routines: pure numpy and the statics model, no I/O.

Every fit returns its parameters with standard uncertainties, taken from
the covariance sigma^2 (J^T J)^-1 at the solution, sigma^2 being the
residual variance (sum of squared residuals over the degrees of freedom),
and its residual RMS, so a calibration file says how well each model fits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from crhil.errors import CrhilError
from crhil.model import RobotParameters, StaticsModel, World

# A parameter uncertainty cannot be smaller than the data's resolution
# allows; with noise-free quantized data the residual variance can be ~0.
# This floor [m] is about one encoder count (2 pi 5 mm / 65536).
EXCURSION_RESOLUTION_M = 0.5e-6
HINGE_GRID = 400
GAUSS_NEWTON_ITERATIONS = 20


class FitError(CrhilError):
    """A fit had too little or degenerate data, or did not converge."""


@dataclass(frozen=True, slots=True)
class LineFit:
    """y = intercept + slope * x."""

    slope: float
    intercept: float
    slope_std: float
    intercept_std: float
    residual_rms: float


@dataclass(frozen=True, slots=True)
class HingeFit:
    """Spool payout against true tension while the slack winds in.

    payout = a - slack * min(1, T / take_up) - c * max(0, T - take_up)
    (``c`` absorbs tendon stretch once taut).
    """

    slack_m: float
    slack_std_m: float
    take_up_tension_n: float
    plateau_slope_m_per_n: float
    residual_rms_m: float


@dataclass(frozen=True, slots=True)
class HomeFit:
    """Bending excursions d_ik = beta_i (l_k - offset): where they vanish is the true zero length."""

    offset_m: float
    offset_std_m: float
    slopes: np.ndarray
    residual_rms_m: float


@dataclass(frozen=True, slots=True)
class StiffnessFit:
    """Backbone stiffness identified from tendon excursions in free space.

    Attributes
    ----------
    bending_stiffness_n_m2, bending_stiffness_std_n_m2
        EI and its standard uncertainty [N m^2].
    tendon_offset_m, tendon_offset_std_m
        Identified tendon offset and uncertainty (None unless fitted).
    correlation
        Correlation of EI and the tendon offset estimates (None unless fitted).
    residuals_m
        (n, 4) [m] measured minus model excursions at the solution.
    iterations
        Gauss-Newton iterations.
    """

    bending_stiffness_n_m2: float
    bending_stiffness_std_n_m2: float
    tendon_offset_m: float | None
    tendon_offset_std_m: float | None
    correlation: float | None
    residuals_m: np.ndarray
    iterations: int

    @property
    def residual_rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_m**2)))

    @property
    def residual_max_m(self) -> float:
        return float(np.max(np.abs(self.residuals_m)))


def _covariance(jac: np.ndarray, residuals: np.ndarray, floor: float = 0.0) -> tuple[np.ndarray, float]:
    """Parameter covariance sigma^2 (J^T J)^-1 and the residual RMS."""
    m, p = jac.shape
    ssr = float(residuals @ residuals)
    dof = max(m - p, 1)
    variance = max(ssr / dof, floor**2)
    jtj = jac.T @ jac
    try:
        cov = variance * np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
    return cov, math.sqrt(ssr / m)


def fit_line(x: np.ndarray, y: np.ndarray, *, resolution: float = 0.0) -> LineFit:
    """Least-squares line through (x, y), both (k,), k >= 2 with distinct x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 2 or np.ptp(x) <= 0:
        raise FitError("a line fit needs at least two distinct points")
    jac = np.column_stack([np.ones_like(x), x])
    coef, *_ = np.linalg.lstsq(jac, y, rcond=None)
    r = y - jac @ coef
    cov, rms = _covariance(jac, r, resolution)
    return LineFit(slope=float(coef[1]), intercept=float(coef[0]), slope_std=math.sqrt(cov[1, 1]),
                   intercept_std=math.sqrt(cov[0, 0]), residual_rms=rms)


def fit_hinge(tensions_n: np.ndarray, payouts_m: np.ndarray) -> HingeFit:
    """Fit the slack take-up of one tendon: payouts (k,) [m] at true tensions (k,) [N].

    The take-up tension is found by a grid search with the three linear
    coefficients solved exactly at each candidate; the slack's uncertainty
    is conditional on the take-up tension found.
    """
    t, p = np.asarray(tensions_n, float), np.asarray(payouts_m, float)
    positive = np.sort(t[t > 0])
    if t.size < 5 or positive.size < 3:
        raise FitError("the slack fit needs at least five tension levels, three of them above zero")
    lo, hi = max(positive[0] * 0.5, 1e-3), positive[-2]
    def solve(take_up: float) -> tuple[float, np.ndarray, np.ndarray]:
        jac = np.column_stack([np.ones_like(t), -np.minimum(1.0, t / take_up), -np.maximum(0.0, t - take_up)])
        coef, *_ = np.linalg.lstsq(jac, p, rcond=None)
        r = p - jac @ coef
        return float(r @ r), coef, jac

    grid = np.geomspace(lo, hi, HINGE_GRID)
    take_up = float(grid[int(np.argmin([solve(float(k))[0] for k in grid]))])
    _, coef, jac = solve(take_up)
    r = p - jac @ coef
    cov, rms = _covariance(jac, r, EXCURSION_RESOLUTION_M)
    return HingeFit(slack_m=float(coef[1]), slack_std_m=math.sqrt(cov[1, 1]), take_up_tension_n=take_up,
                    plateau_slope_m_per_n=float(coef[2]), residual_rms_m=rms)


def fit_home_offset(lengths_m: np.ndarray, bend_excursions_m: np.ndarray) -> HomeFit:
    """Stage home offset from bending excursions at several reported lengths.

    In free space a constant tension bends the rod to a constant curvature,
    so each tendon's excursion change is exactly proportional to the true
    length: d_ik = beta_i (l_k - offset) with l_k the reported position.
    Gauss-Newton on (beta_0..3, offset).

    Parameters
    ----------
    lengths_m
        (k,) [m] reported stage positions, k >= 3.
    bend_excursions_m
        (k, 4) [m] excursion change bent minus straight at each length.
    """
    x = np.asarray(lengths_m, float)
    d = np.asarray(bend_excursions_m, float)
    k = x.size
    if k < 3 or d.shape != (k, 4) or np.ptp(x) <= 0:
        raise FitError("the homing fit needs at least three distinct lengths and (k, 4) excursions")
    # Start: per-tendon lines; offset from their weighted zero crossings.
    fits = [fit_line(x, d[:, i]) for i in range(4)]
    slopes = np.array([f.slope for f in fits])
    if np.max(np.abs(slopes)) <= 0:
        raise FitError("the bend produced no excursion change: are the tendons connected?")
    w = slopes**2
    offset = float(np.sum(w * np.array([-f.intercept / f.slope if f.slope else 0.0 for f in fits])) / np.sum(w))
    beta = slopes.copy()
    for _ in range(GAUSS_NEWTON_ITERATIONS):
        r = (d - np.outer(x - offset, beta)).T.reshape(-1)  # tendon-major
        jac = np.zeros((4 * k, 5))
        for i in range(4):
            jac[i * k:(i + 1) * k, i] = x - offset
            jac[i * k:(i + 1) * k, 4] = -beta[i]
        step, *_ = np.linalg.lstsq(jac, r, rcond=None)
        beta += step[:4]
        offset += float(step[4])
        if abs(step[4]) < 1e-12:
            break
    r = (d - np.outer(x - offset, beta)).T.reshape(-1)
    jac = np.zeros((4 * k, 5))
    for i in range(4):
        jac[i * k:(i + 1) * k, i] = x - offset
        jac[i * k:(i + 1) * k, 4] = -beta[i]
    cov, rms = _covariance(jac, r, EXCURSION_RESOLUTION_M)
    return HomeFit(offset_m=offset, offset_std_m=math.sqrt(cov[4, 4]), slopes=beta, residual_rms_m=rms)


def fit_stiffness(robot: RobotParameters, tau_n: np.ndarray, lengths_m: np.ndarray, excursions_m: np.ndarray,
                  *, fit_tendon_offset: bool = False, n_steps: int | None = None) -> StiffnessFit:
    """Least-squares EI (and optionally the tendon offset) from free-space tendon excursions.

    The model is the rod statics of ``robot`` in free space. EI enters
    through a compliance ratio psi = EI_nominal / EI; in free space only EI
    and EA carry load and both scale with E, and the statics are
    homogeneous in (C, tau), so the excursions with stiffness EI at
    tensions tau equal the nominal model's at psi * tau. Hence the exact
    Jacobian: d e / d psi = (d e / d tau_12) tau_12 with d e / d tau the
    manifold derivative E_x Phi from ``StaticsModel.measure`` and
    ``tangent_basis``. The tendon offset, which no such scaling reaches,
    gets a central difference. Free-space excursions see the tendon offset
    r and EI almost only as r^2 / EI (the axial strain is the only other
    trace), so fitting both is poorly conditioned: the returned correlation
    and uncertainties say how poorly.

    Parameters
    ----------
    robot
        Nominal robot (its EI is the starting point; its limits are ignored).
    tau_n
        (n, 2) [N] true net tensions (tau1, tau2) of each sweep point.
    lengths_m
        (n,) [m] true backbone length of each point.
    excursions_m
        (n, 4) [m] measured tendon excursions, relative to the straight rod at the same length.
    """
    tau = np.asarray(tau_n, float)
    lengths = np.asarray(lengths_m, float)
    y = np.asarray(excursions_m, float)
    n = tau.shape[0]
    if tau.shape != (n, 2) or lengths.shape != (n,) or y.shape != (n, 4):
        raise FitError("stiffness fit: tau (n, 2), lengths (n,) and excursions (n, 4) must agree")
    if n < 2 or not np.any(np.abs(tau) > 0):
        raise FitError("the stiffness fit needs at least two bent sweep points")
    # The fit may probe psi * tau beyond the robot's tension limit.
    base = replace(robot, max_tension_n=1e6)
    world = World()
    nominal_ei = float(base.stiffness_diag[0])
    r_nominal = base.tendon_offset_m

    def model_for(rho: float) -> StaticsModel:
        return StaticsModel(replace(base, tendon_offset_m=r_nominal * rho), world, n_steps=n_steps)

    def predict(model: StaticsModel, psi: float, want_jacobian: bool) -> tuple[np.ndarray, np.ndarray]:
        e = np.zeros((n, 4))
        jac = np.zeros((n, 4))
        for k in range(n):
            t = np.array([psi * tau[k, 0], psi * tau[k, 1], lengths[k]])
            eq = model.solve(t)
            if not eq.converged:
                raise FitError(f"the statics did not converge at tau = {t.tolist()} ({eq.status})")
            meas = model.measure(eq.lam, t)
            e[k] = meas.tendon_excursions_m
            if want_jacobian:
                de_dtau = meas.excursion_jacobian @ model.tangent_basis(eq.lam, t)  # (4, 3)
                jac[k] = de_dtau[:, :2] @ tau[k]
        return e, jac

    psi, rho = 1.0, 1.0
    iterations = 0
    h = 1e-5
    for iterations in range(1, GAUSS_NEWTON_ITERATIONS + 1):  # noqa: B007 (reported)
        model = model_for(rho)
        e, j_psi = predict(model, psi, True)
        columns = [j_psi.reshape(-1)]
        if fit_tendon_offset:
            e_plus, _ = predict(model_for(rho * (1 + h)), psi, False)
            e_minus, _ = predict(model_for(rho * (1 - h)), psi, False)
            columns.append(((e_plus - e_minus) / (2 * h * rho)).reshape(-1))
        jac = np.column_stack(columns)
        r = (y - e).reshape(-1)
        step, *_ = np.linalg.lstsq(jac, r, rcond=None)
        psi += float(step[0])
        if fit_tendon_offset:
            rho += float(step[1])
        if not (0.05 < psi < 20 and 0.05 < rho < 20):
            raise FitError("the stiffness fit diverged (the excursions do not look like a bending rod)")
        if abs(step[0]) < 1e-10 and (not fit_tendon_offset or abs(step[1]) < 1e-10):
            break
    model = model_for(rho)
    e, j_psi = predict(model, psi, True)
    columns = [j_psi.reshape(-1)]
    if fit_tendon_offset:
        e_plus, _ = predict(model_for(rho * (1 + h)), psi, False)
        e_minus, _ = predict(model_for(rho * (1 - h)), psi, False)
        columns.append(((e_plus - e_minus) / (2 * h * rho)).reshape(-1))
    jac = np.column_stack(columns)
    residuals = y - e
    cov, _ = _covariance(jac, residuals.reshape(-1), EXCURSION_RESOLUTION_M)
    ei = nominal_ei / psi
    ei_std = nominal_ei * math.sqrt(cov[0, 0]) / psi**2
    offset = offset_std = correlation = None
    if fit_tendon_offset:
        offset = r_nominal * rho
        offset_std = r_nominal * math.sqrt(cov[1, 1])
        # EI = EI_nom / psi decreases with psi: the sign flips.
        correlation = float(-cov[0, 1] / math.sqrt(cov[0, 0] * cov[1, 1]))
    return StiffnessFit(bending_stiffness_n_m2=ei, bending_stiffness_std_n_m2=ei_std, tendon_offset_m=offset,
                        tendon_offset_std_m=offset_std, correlation=correlation, residuals_m=residuals,
                        iterations=iterations)
