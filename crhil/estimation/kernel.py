"""The manifold EKF's common update as three compiled C routines.

:class:`~crhil.estimation.ManifoldEstimator` spends most of an update that
is not its model call on a hundred-odd numpy operations on 9- and 15-row
arrays, each costing a microsecond or two of dispatch for a few hundred
flops. This module does the same arithmetic in C, in one block of doubles
shared with numpy views (one ctypes call per step, no per-call pointer
plumbing):

``predict``
    The tangent prediction: Q = Phi diag(var) Phi^T + Q_model, x += Phi u,
    P += Q, and the predicted state in raw units.
``prepare``
    After the model call: the stacked prediction h and its Jacobian, the
    corrector (one LU of F_lambda for the corrector step and next cycle's
    Phi), the whitened innovations, H_s, S = H_s P H_s^T + I, and the gate
    of every group given the constraint (for the case that every channel
    is usable).
``stuck``
    The stuck test of every channel (``ManifoldEstimator._check_stuck``),
    on the references kept in the block (the estimator's own arrays are
    views of it, so its numpy path sees the same state).
``correct``
    The references of the channels that passed a stuck test move
    (``_accept_references``, every group fused); then the Joseph-form update with every row fused (K S = P H^T solved by LU
    with partial pivoting), and F at the posterior, linearised.

Everything that decides (crossing a tension's zero, the stuck test, the
gate thresholds, a partial or rejected group, relocalisation) stays in
Python, in the estimator, which falls back to its numpy path for any case
these routines do not cover.

Why the numpy path stays for ill-conditioned S
    The products and solves here round differently from numpy's BLAS and
    LAPACK calls. That is harmless while S is well conditioned, and S = H P
    H^T + I has every eigenvalue >= 1, so cond(S) <= trace(S): the
    estimator uses these routines only while the previous update's
    trace(S) is at most ``TRACE_LIMIT`` (rounding amplified by at most
    1e5). From the wide default prior the first update has trace(S) ~ 3e9,
    where a different rounding moves the estimate by ~1e-3 sigma; that
    update and the next (decided on the first's S), and the first after a
    reset or a relocalisation, run on the numpy path, as before.

Built once per machine into the compiled-model cache by
:func:`crhil.model.native.build` (strict IEEE flags, keyed by the source);
without a C compiler (or with ``CRHIL_NO_COMPILE``) the estimator runs on
numpy only.
"""

from __future__ import annotations

import ctypes
import warnings

import numpy as np

from crhil.model import native
from crhil.model.compiled import _compiler as find_compiler  # the model's lookup: CC, cc, gcc, clang

TRACE_LIMIT = 1.0e5

# The block's fields, in order: name and shape (doubles, row-major).
_FIELDS: tuple[tuple[str, tuple[int, ...]], ...] = (
    # constants, set once per estimator
    ("scale", (9,)), ("sigma", (15,)), ("h_scale", (15, 9)), ("drive_std", (3,)), ("rate_fraction", (1,)),
    ("model_var", (9,)), ("neg_head", (6, 3)), ("tail", (3, 3)),
    ("stuck_motion", (9,)), ("stuck_ratio", (1,)), ("stuck_tests", (1,)),
    # the stuck test's state: references, consecutive still tests, flags (0/1), due (0/1)
    ("ref_z", (9,)), ("ref_h", (9,)), ("still", (9,)), ("flagged", (9,)), ("due", (9,)),
    # state, in and out
    ("x", (9,)), ("p", (9, 9)), ("tangent", (9, 3)), ("q", (9, 9)), ("expected", (6,)),
    # one update's inputs
    ("dtau", (3,)), ("residual", (6,)), ("jac", (6, 9)), ("exc", (4,)), ("exc_jac", (4, 9)), ("z", (9,)),
    # the model's measure outputs as it writes them (column-major), and its tip
    ("jac_cm", (9, 6)), ("exc_jac_cm", (9, 4)), ("tip", (12,)),
    # one update's outputs
    ("x_pred", (9,)), ("t_before", (2,)), ("h", (15,)), ("big_h", (15, 9)), ("y", (15,)), ("y_s", (15,)),
    ("h_s", (15, 9)), ("s", (15, 15)), ("tangent_new", (9, 3)), ("s_c", (9, 9)), ("y_c", (9,)),
    ("nis_f", (1,)), ("group_nis", (3,)), ("trace", (1,)), ("x_post", (9,)),
)
_OFFSETS: dict[str, int] = {}
_total = 0
for _name, _shape in _FIELDS:
    _OFFSETS[_name] = _total
    _total += int(np.prod(_shape))
BLOCK_SIZE = _total

_C_SOURCE = r"""
#include <math.h>
#include <string.h>

/* Field offsets into the block (generated from kernel.py's _FIELDS). */
@OFFSETS@

/* a (n x n, row-major, overwritten by its LU) X = B (n x m, row-major, overwritten by X),
   LU with partial pivoting (the largest |pivot| in the column, the first on ties, as LAPACK's
   dgetrf). Returns 1 when a pivot is exactly zero (where dgesv reports a singular matrix). */
static int lu_solve(int n, double *a, int m, double *b) {
    for (int k = 0; k < n; ++k) {
        int piv = k;
        double best = fabs(a[k * n + k]);
        for (int i = k + 1; i < n; ++i) {
            double v = fabs(a[i * n + k]);
            if (v > best) { best = v; piv = i; }
        }
        if (a[piv * n + k] == 0.0) return 1;
        if (piv != k) {
            for (int j = 0; j < n; ++j) { double t = a[k * n + j]; a[k * n + j] = a[piv * n + j]; a[piv * n + j] = t; }
            for (int j = 0; j < m; ++j) { double t = b[k * m + j]; b[k * m + j] = b[piv * m + j]; b[piv * m + j] = t; }
        }
        double inv = 1.0 / a[k * n + k];
        for (int i = k + 1; i < n; ++i) {
            double l = a[i * n + k] * inv;
            a[i * n + k] = l;
            if (l == 0.0) continue;
            for (int j = k + 1; j < n; ++j) a[i * n + j] -= l * a[k * n + j];
            for (int j = 0; j < m; ++j) b[i * m + j] -= l * b[k * m + j];
        }
    }
    for (int i = n - 1; i >= 0; --i) {
        for (int j = 0; j < m; ++j) {
            double v = b[i * m + j];
            for (int k = i + 1; k < n; ++k) v -= a[i * n + k] * b[k * m + j];
            b[i * m + j] = v / a[i * n + i];
        }
    }
    return 0;
}

/* Tangent prediction (ManifoldEstimator._predict and _move). Returns bit i set when tension i
   changed sign (prior * predicted < 0, as ManifoldEstimator.update tests it). */
int crhil_ekf_predict(double *b) {
    const double *scale = b + O_scale, *phi = b + O_tangent, *dtau = b + O_dtau;
    double *x = b + O_x, *p = b + O_p, *q = b + O_q;
    double var[3], u[3];
    b[O_t_before] = x[6] * scale[6];
    b[O_t_before + 1] = x[7] * scale[7];
    for (int k = 0; k < 3; ++k) {
        double sd = (b[O_drive_std + k] + b[O_rate_fraction] * fabs(dtau[k])) / scale[6 + k];
        var[k] = sd * sd;
        u[k] = dtau[k] / scale[6 + k];
    }
    for (int i = 0; i < 9; ++i) {
        for (int j = 0; j < 9; ++j) {
            double v = 0.0;
            for (int k = 0; k < 3; ++k) v += phi[i * 3 + k] * var[k] * phi[j * 3 + k];
            if (i == j) v += b[O_model_var + i];
            q[i * 9 + j] = v;
            p[i * 9 + j] += v;
        }
    }
    for (int i = 0; i < 9; ++i) {
        double v = 0.0;
        for (int k = 0; k < 3; ++k) v += phi[i * 3 + k] * u[k];
        x[i] += v;
        b[O_x_pred + i] = x[i] * scale[i];
    }
    return (b[O_t_before] * b[O_x_pred + 6] < 0.0) | ((b[O_t_before + 1] * b[O_x_pred + 7] < 0.0) << 1);
}

/* From the model call to the gate (ManifoldEstimator.update up to _gate, no tension crossing).
   Returns 1, touching nothing of the state, when the model's values are not finite. */
int crhil_ekf_prepare(double *b) {
    const double *scale = b + O_scale, *sigma = b + O_sigma, *jac = b + O_jac, *exc_jac = b + O_exc_jac;
    double *x = b + O_x, *xp = b + O_x_pred, *h = b + O_h, *bh = b + O_big_h;
    double sum = 0.0;
    for (int i = 0; i < 6; ++i) sum += b[O_residual + i];
    for (int i = 0; i < 4; ++i) sum += b[O_exc + i];
    for (int i = 0; i < 54; ++i) sum += jac[i];
    for (int i = 0; i < 36; ++i) sum += exc_jac[i];
    if (!isfinite(sum)) return 1;

    double t1 = xp[6], t2 = xp[7];
    h[0] = t1 > 0.0 ? t1 : 0.0;
    h[1] = t2 > 0.0 ? t2 : 0.0;
    h[2] = -t1 > 0.0 ? -t1 : 0.0;
    h[3] = -t2 > 0.0 ? -t2 : 0.0;
    memset(bh, 0, sizeof(double) * 15 * 9);
    double pos1 = t1 > 0.0 ? 1.0 : (t1 == 0.0 ? 0.5 : 0.0);
    double pos2 = t2 > 0.0 ? 1.0 : (t2 == 0.0 ? 0.5 : 0.0);
    bh[0 * 9 + 6] = pos1; bh[2 * 9 + 6] = -(1.0 - pos1);
    bh[1 * 9 + 7] = pos2; bh[3 * 9 + 7] = -(1.0 - pos2);
    for (int i = 0; i < 4; ++i) h[4 + i] = b[O_exc + i];
    h[8] = xp[8];
    for (int i = 0; i < 6; ++i) h[9 + i] = b[O_residual + i];
    memcpy(bh + 4 * 9, exc_jac, sizeof(double) * 36);
    bh[8 * 9 + 8] = 1.0;
    memcpy(bh + 9 * 9, jac, sizeof(double) * 54);

    /* Corrector: F_lambda^-1 [F_tau drift] by one LU; Phi from the first three columns. */
    double a[36], rhs[24];
    for (int i = 0; i < 6; ++i) {
        for (int j = 0; j < 6; ++j) a[i * 6 + j] = jac[i * 9 + j];
        for (int j = 0; j < 3; ++j) rhs[i * 4 + j] = jac[i * 9 + 6 + j];
        rhs[i * 4 + 3] = b[O_residual + i] - b[O_expected + i];
    }
    double *phi = b + O_tangent_new;
    if (lu_solve(6, a, 4, rhs) == 0) {
        for (int i = 0; i < 6; ++i)
            for (int k = 0; k < 3; ++k) phi[i * 3 + k] = rhs[i * 4 + k] * b[O_neg_head + i * 3 + k];
        for (int i = 0; i < 3; ++i)
            for (int k = 0; k < 3; ++k) phi[(6 + i) * 3 + k] = b[O_tail + i * 3 + k];
        double dlam[6], dsum = 0.0;
        for (int i = 0; i < 6; ++i) { dlam[i] = -rhs[i * 4 + 3]; dsum += dlam[i]; }
        if (isfinite(dsum)) {
            for (int i = 0; i < 6; ++i) { x[i] += dlam[i] / scale[i]; }
            for (int i = 0; i < 9; ++i) xp[i] = x[i] * scale[i];
            for (int i = 0; i < 4; ++i) {
                double v = 0.0;
                for (int k = 0; k < 6; ++k) v += exc_jac[i * 9 + k] * dlam[k];
                h[4 + i] += v;
            }
            for (int i = 0; i < 6; ++i) h[9 + i] = b[O_expected + i];
        }
    } else {
        /* F_lambda singular (a fold): keep last cycle's Phi, skip the corrector. */
        memcpy(phi, b + O_tangent, sizeof(double) * 27);
    }

    double *y = b + O_y, *ys = b + O_y_s, *hs = b + O_h_s, *s = b + O_s;
    for (int i = 0; i < 15; ++i) {
        double z = i < 9 ? b[O_z + i] : 0.0;
        y[i] = z - h[i];
        ys[i] = y[i] / sigma[i];
    }
    for (int i = 0; i < 135; ++i) hs[i] = bh[i] * b[O_h_scale + i];

    /* S = H_s P H_s^T + I. */
    const double *p = b + O_p;
    double pht[9 * 15];
    for (int i = 0; i < 9; ++i)
        for (int r = 0; r < 15; ++r) {
            double v = 0.0;
            for (int k = 0; k < 9; ++k) v += p[i * 9 + k] * hs[r * 9 + k];
            pht[i * 15 + r] = v;
        }
    double trace = 0.0;
    for (int r = 0; r < 15; ++r) {
        for (int c = 0; c < 15; ++c) {
            double v = 0.0;
            for (int k = 0; k < 9; ++k) v += hs[r * 9 + k] * pht[k * 15 + c];
            s[r * 15 + c] = v + (r == c ? 1.0 : 0.0);
        }
        trace += s[r * 15 + r];
    }
    b[O_trace] = trace;

    /* The gate given the constraint (ManifoldEstimator._gate, every channel usable). */
    double sff[36], sol[60];
    for (int i = 0; i < 6; ++i) {
        for (int j = 0; j < 6; ++j) sff[i * 6 + j] = s[(9 + i) * 15 + 9 + j];
        for (int j = 0; j < 9; ++j) sol[i * 10 + j] = s[(9 + i) * 15 + j];
        sol[i * 10 + 9] = ys[9 + i];
    }
    double *sc = b + O_s_c, *yc = b + O_y_c;
    if (lu_solve(6, sff, 10, sol) != 0) {
        b[O_nis_f] = NAN;
        for (int g = 0; g < 3; ++g) b[O_group_nis + g] = NAN;
        return 2;
    }
    double nis_f = 0.0;
    for (int k = 0; k < 6; ++k) nis_f += ys[9 + k] * sol[k * 10 + 9];
    b[O_nis_f] = nis_f;
    for (int i = 0; i < 9; ++i) {
        for (int j = 0; j < 9; ++j) {
            double v = 0.0;
            for (int k = 0; k < 6; ++k) v += s[i * 15 + 9 + k] * sol[k * 10 + j];
            sc[i * 9 + j] = s[i * 15 + j] - v;
        }
        double v = 0.0;
        for (int k = 0; k < 6; ++k) v += s[i * 15 + 9 + k] * sol[k * 10 + 9];
        yc[i] = ys[i] - v;
    }
    static const int starts[4] = {0, 4, 8, 9};
    for (int g = 0; g < 3; ++g) {
        int lo = starts[g], n = starts[g + 1] - lo;
        double blk[16], rb[4];
        for (int i = 0; i < n; ++i) {
            for (int j = 0; j < n; ++j) blk[i * n + j] = sc[(lo + i) * 9 + lo + j];
            rb[i] = yc[lo + i];
        }
        double nis = NAN;
        if (lu_solve(n, blk, 1, rb) == 0) {
            nis = 0.0;
            for (int i = 0; i < n; ++i) nis += yc[lo + i] * rb[i];
        }
        b[O_group_nis + g] = nis;
    }
    return 0;
}

typedef int (*measure_fn)(const double **arg, double **res);

/* The model's measure at the predicted state (StaticsModel.measure: the compiled
   crhil_call_measure of the model's library, called here instead of through ctypes), its
   Jacobians turned row-major (returns its status); crhil_ekf_measure_prepare then runs
   crhil_ekf_prepare (returns measure's status * 16 if it failed, else prepare's). */
int crhil_ekf_measure(double *b, measure_fn measure, const double *params) {
    const double *arg[3] = {b + O_x_pred, b + O_x_pred + 6, params};
    double *res[5] = {b + O_residual, b + O_jac_cm, b + O_exc, b + O_exc_jac_cm, b + O_tip};
    int status = measure(arg, res);
    for (int i = 0; i < 6; ++i)
        for (int j = 0; j < 9; ++j) b[O_jac + i * 9 + j] = b[O_jac_cm + j * 6 + i];
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 9; ++j) b[O_exc_jac + i * 9 + j] = b[O_exc_jac_cm + j * 4 + i];
    return status;
}

int crhil_ekf_measure_prepare(double *b, measure_fn measure, const double *params) {
    int status = crhil_ekf_measure(b, measure, params);
    if (status != 0) return 16 * status;
    return crhil_ekf_prepare(b);
}

/* ManifoldEstimator._check_stuck on the block's z and h. Returns the newly flagged channels
   as bits 0..8, and bit 9 when every channel is usable (reported and not flagged). */
int crhil_ekf_stuck(double *b) {
    const double *z = b + O_z, *h = b + O_h;
    double *rz = b + O_ref_z, *rh = b + O_ref_h, *st = b + O_still, *fl = b + O_flagged, *due = b + O_due;
    int newly = 0, usable = 1;
    for (int i = 0; i < 9; ++i) {
        int finite = isfinite(z[i]);
        if (finite && isnan(rz[i])) { rz[i] = z[i]; rh[i] = h[i]; }
        double moved = fabs(h[i] - rh[i]);
        int d = moved > b[O_stuck_motion + i] && finite && fl[i] == 0.0;
        int s = d && fabs(z[i] - rz[i]) < b[O_stuck_ratio] * moved;
        if (s) {
            st[i] += 1.0;
            if (st[i] >= b[O_stuck_tests]) { fl[i] = 1.0; newly |= 1 << i; }
        }
        due[i] = (d && !s) ? 1.0 : 0.0;
        if (!finite || fl[i] != 0.0) usable = 0;
    }
    return newly | (usable << 9);
}

/* With every row fused: the references of the channels due move (ManifoldEstimator.
   _accept_references), then the Joseph-form update (ManifoldEstimator._correct) and F at
   the posterior, linearised. Returns 1, touching nothing of x and P, when S is singular. */
int crhil_ekf_correct(double *b) {
    for (int i = 0; i < 9; ++i) {
        if (b[O_due + i] != 0.0) {
            b[O_ref_z + i] = b[O_z + i];
            b[O_ref_h + i] = b[O_h + i];
            b[O_still + i] = 0.0;
        }
    }
    const double *hs = b + O_h_s, *s = b + O_s, *ys = b + O_y_s, *scale = b + O_scale;
    double *x = b + O_x, *p = b + O_p;
    double st[225], kt[15 * 9];
    /* K S = P H^T  <=>  S^T K^T = H P^T. */
    for (int r = 0; r < 15; ++r)
        for (int c = 0; c < 15; ++c) st[r * 15 + c] = s[c * 15 + r];
    for (int r = 0; r < 15; ++r)
        for (int i = 0; i < 9; ++i) {
            double v = 0.0;
            for (int k = 0; k < 9; ++k) v += hs[r * 9 + k] * p[i * 9 + k];
            kt[r * 9 + i] = v;
        }
    if (lu_solve(15, st, 9, kt) != 0) return 1;
    for (int i = 0; i < 9; ++i) {
        double v = 0.0;
        for (int r = 0; r < 15; ++r) v += kt[r * 9 + i] * ys[r];
        x[i] += v;
    }
    double a[81], ap[81];
    for (int i = 0; i < 9; ++i)
        for (int j = 0; j < 9; ++j) {
            double v = 0.0;
            for (int r = 0; r < 15; ++r) v += kt[r * 9 + i] * hs[r * 9 + j];
            a[i * 9 + j] = (i == j ? 1.0 : 0.0) - v;
        }
    for (int i = 0; i < 9; ++i)
        for (int j = 0; j < 9; ++j) {
            double v = 0.0;
            for (int k = 0; k < 9; ++k) v += a[i * 9 + k] * p[k * 9 + j];
            ap[i * 9 + j] = v;
        }
    for (int i = 0; i < 9; ++i)
        for (int j = 0; j < 9; ++j) {
            double v = 0.0, w = 0.0;
            for (int k = 0; k < 9; ++k) v += ap[i * 9 + k] * a[j * 9 + k];
            for (int r = 0; r < 15; ++r) w += kt[r * 9 + i] * kt[r * 9 + j];
            p[i * 9 + j] = v + w;
        }
    double dx[9];
    for (int i = 0; i < 9; ++i) {
        b[O_x_post + i] = x[i] * scale[i];
        dx[i] = b[O_x_post + i] - b[O_x_pred + i];
    }
    for (int i = 0; i < 6; ++i) {
        double v = 0.0;
        for (int k = 0; k < 9; ++k) v += b[O_jac + i * 9 + k] * dx[k];
        b[O_expected + i] = b[O_h + 9 + i] + v;
    }
    memcpy(b + O_tangent, b + O_tangent_new, sizeof(double) * 27);
    return 0;
}
"""


def _source() -> str:
    offsets = "\n".join(f"#define O_{name} {offset}" for name, offset in _OFFSETS.items())
    return _C_SOURCE.replace("@OFFSETS@", offsets)


_library: ctypes.CDLL | None = None
_failed = False


def _load() -> ctypes.CDLL | None:
    """The kernel library, built into the cache on first use (:func:`crhil.model.native.build`);
    None without a compiler."""
    global _library, _failed
    if _library is not None or _failed:
        return _library
    if find_compiler() is None:
        _failed = True
        return None
    try:
        lib = native.build("crhil_ekf", _source())
    except (OSError, RuntimeError) as exc:
        warnings.warn(f"building the estimator kernel failed ({exc}): the estimator runs on numpy",
                      RuntimeWarning, stacklevel=3)
        _failed = True
        return None
    for name in ("crhil_ekf_predict", "crhil_ekf_prepare", "crhil_ekf_stuck", "crhil_ekf_correct"):
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p]
    for name in ("crhil_ekf_measure", "crhil_ekf_measure_prepare"):
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p] * 3
    _library = lib
    return lib


def available() -> bool:
    """Whether the compiled kernel can be used on this machine."""
    return _load() is not None


class Kernel:
    """One estimator's block and its three routines (see the module docstring).

    ``fields`` maps each field name to a numpy view of the block (the
    shapes of ``_FIELDS``); write inputs there, call a routine, read
    outputs there. Not thread-safe: one per estimator.
    """

    def __init__(self, lib: ctypes.CDLL) -> None:
        self._buffer = (ctypes.c_double * BLOCK_SIZE)()
        self._measure_prepare = lib.crhil_ekf_measure_prepare
        self._measure = lib.crhil_ekf_measure
        self._model: tuple[int, int, np.ndarray] | None = None
        self._address = ctypes.addressof(self._buffer)
        block = np.frombuffer(self._buffer)  # type: ignore[call-overload]
        self.fields: dict[str, np.ndarray] = {}
        for name, shape in _FIELDS:
            start = _OFFSETS[name]
            self.fields[name] = block[start : start + int(np.prod(shape))].reshape(shape)
        self._predict = lib.crhil_ekf_predict
        self._prepare = lib.crhil_ekf_prepare
        self._stuck = lib.crhil_ekf_stuck
        self._correct = lib.crhil_ekf_correct

    def predict(self) -> int:
        return int(self._predict(self._address))

    def prepare(self) -> int:
        return int(self._prepare(self._address))

    def use_model(self, measure_address: int, params: np.ndarray) -> None:
        """Call the model's compiled ``crhil_call_measure`` at ``measure_address`` with
        ``params`` (kept alive here) from :meth:`measure_prepare`."""
        params = np.ascontiguousarray(params, dtype=float)
        self._model = (measure_address, params.ctypes.data, params)

    @property
    def calls_model(self) -> bool:
        return self._model is not None

    def measure_prepare(self) -> int:
        """The model's measure at ``x_pred`` into the block, then :meth:`prepare`."""
        assert self._model is not None
        return int(self._measure_prepare(self._address, self._model[0], self._model[1]))

    def measure(self, lam: np.ndarray, tau: np.ndarray) -> int:
        """Only the model's measure at (``lam``, ``tau``), into the block's ``residual``,
        ``jac``, ``exc``, ``exc_jac`` and ``tip`` (what :meth:`measure_prepare` pays for
        the model; the bench times it)."""
        assert self._model is not None
        x_pred = self.fields["x_pred"]
        x_pred[:6] = lam
        x_pred[6:] = tau
        return int(self._measure(self._address, self._model[0], self._model[1]))

    def stuck(self) -> int:
        return int(self._stuck(self._address))

    def correct(self) -> int:
        return int(self._correct(self._address))


def new_kernel() -> Kernel | None:
    """A kernel for one estimator, or None where the library cannot be built."""
    lib = _load()
    return None if lib is None else Kernel(lib)
