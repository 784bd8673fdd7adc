"""The planner's continuation of one edge in one compiled call, the twin of ``follow``.

``crhil.planning.continuation.continue_edge`` follows a branch point by
point (``crhil.model.branches.follow``): a predictor, a Newton solve, the
status, clearance, rank and det-sign tests, the branch-jump test, the swept
backbone between consecutive points and the Morse index's quick test. Each
of those is a compiled call already; around them Python spent about 30 us a
point (a sixth of a scenario 2 plan). Here the whole loop is one C call
that calls the same compiled routines by address (``crhil_newton``, the
swept test of :mod:`crhil.planning.sweep`, the Morse index's quick test of
:mod:`crhil.model.stability`) and returns the accepted points in one
block; Python only builds their ``State``\\ s.

Every number is the Python loop's: the predictor, the tau on the segment,
the secant and the step control are elementwise IEEE operations in the same
order (strict flags, :mod:`crhil.model.native`), and the routines called are
the same code on the same inputs. The branch-jump and arrival tests compare
M-norms, which Python takes with ``ndarray.dot`` (BLAS's order, possibly
fused): their sums of six non-negative terms agree with this loop's to a
few units of the last place, so a verdict is taken here only when the two
sides of the comparison are more than ``1e-12`` apart relative; closer, and
wherever this loop is not sure (the Morse index's quick test undecided, a
tau outside the robot's limits, more points than the block holds), it
answers None and the edge is followed again in Python from the start (the
solves were pure: nothing is counted twice). On scenarios 1 and 2 and bar
that happens in none of a plan's edges.
"""

from __future__ import annotations

import ctypes
from functools import lru_cache
from typing import Any

import numpy as np

from crhil.model import Check, StabilityMode, StaticsModel, native
from crhil.model.branches import ARRIVED_ELSEWHERE, FollowSettings, Outcome
from crhil.model.compiled import NEWTON_OUT_SIZE, STATUS_NAMES
from crhil.model.stability import PIVOT_RTOL, _quick_library
from crhil.model.statics import DEFAULT_TOLERANCE_N, RCOND_MIN
from crhil.planning import sweep

_C_SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef int (*newton_fn)(const double *in, const double *P, const double *J_guess, double *out, double *shape_out);
typedef int (*swept_fn)(const double *a, const double *b, int n, double la, double lb, double ca, double cb,
                        int k, const double *solids);
typedef int (*quick_fn)(void *fn, const double *states, int stride, int nodes, double t1, double t2,
                        double length, const double *params, double rtol);

struct context {
    newton_fn newton;
    swept_fn swept;
    quick_fn quick;
    void *stability_entry;  /* NULL: rank mode, no Morse index */
    const double *params;
    const double *solids;
    int k, nodes, shape_rows, pad;
    double weights[9], t_max, length_lo, length_hi, rcond_min, pivot_rtol;
};

/* io: the edge's inputs, then its outputs (edge_loop.py names the offsets). */
enum { LAM = 0, TAU = 6, TAU_TO = 9, SLOPE = 12, LAM_TO = 18, HAS_LAM_TO = 24, DET = 25, CLEAR = 26, LENGTH = 27,
       STEP = 30, BETWEEN_HALVINGS = 31, MAX_HALVINGS = 32, MAX_ITERATIONS = 33, MAX_CORRECTION = 34, MATCH = 35,
       KEEP_DET = 36, REUSE_J = 37, NEWTON_HALVINGS = 38, QUASI = 39, TOL = 40,
       OUTCOME = 42, REASON = 43, SOLVES = 44, COUNT = 45, LAST_STATUS = 46 };
/* A slot of the block: the solve's output (74), its input (14: guess, tau, options), lambda and tau
   (9, the point's x), the backbone's nodes (nodes x 3, row-major). */
enum { S_OUT = 0, S_IN = 74, S_X = 88, S_NODES = 97 };
enum { REACHED = 0, FOLD = 1, COLLISION = 3, LOST = 4 };
enum { R_NONE = 0, R_NO_CONVERGENCE, R_COLLISION, R_RANK, R_DET, R_JUMP, R_SWEPT, R_ELSEWHERE };

#define MARGIN 1e-12

/* sqrt(sum_i (v_i w_i) v_i): ``branches._norm`` up to the order of the sum. */
static double norm_m(const double *w, const double *v, int n)
{
    double s = 0.0;
    for (int i = 0; i < n; ++i) s += (v[i] * w[i]) * v[i];
    return sqrt(s);
}

/* 1: a > b, 0: a < b, -1: too close to tell (or not finite). */
static int surely_above(double a, double b)
{
    if (!isfinite(a) || !isfinite(b) || !(b > 0.0)) return -1;
    if (a > b * (1.0 + MARGIN)) return 1;
    if (a < b * (1.0 - MARGIN)) return 0;
    return -1;
}

/* 0: followed (io's outputs written); -1: not sure, follow it in Python. */
int crhil_follow_edge(const struct context *c, double *io, const double *parent_jacobian,
                      const double *parent_nodes, double *block, int capacity)
{
    const int nodes = c->nodes, slot = S_NODES + 3 * nodes;
    double *shape = malloc((size_t)c->shape_rows * nodes * sizeof(double));
    if (!shape) return -1;
    const double *w_lam = c->weights, *w_tau = c->weights + 6;
    const double *slope = io + SLOPE, *tau_from = io + TAU, *lam_to = io + LAM_TO;
    const double *prev_lam = io + LAM, *prev_tau = io + TAU, *prev_jac = parent_jacobian, *prev_nodes = parent_nodes;
    double prev_clear = io[CLEAR], prev_length = io[LENGTH], start_det = io[DET];
    const double max_correction = io[MAX_CORRECTION];
    const int max_halvings = (int)io[MAX_HALVINGS], keep_det = io[KEEP_DET] != 0.0, reuse = io[REUSE_J] != 0.0;
    const int has_lam_to = io[HAS_LAM_TO] != 0.0;
    double dtau[3], secant[6], prev_s = 0.0;
    int has_secant = 0, halvings = 0, halved_between = 0, solves = 0, count = 0, status = 0;
    int outcome = REACHED, reason = R_NONE, verdict = 0;
    for (int i = 0; i < 3; ++i) dtau[i] = io[TAU_TO + i] - tau_from[i];
    /* follow's step count: max(1, ceil(||(slope, dtau)||_M / step)), unless the quotient is too
       close to a whole number to tell */
    double slope_m = norm_m(w_lam, slope, 6), dtau_m = norm_m(w_tau, dtau, 3);
    double steps = sqrt(slope_m * slope_m + dtau_m * dtau_m) / io[STEP];
    if (!isfinite(steps)) { free(shape); return -1; }
    double n = 1.0;
    if (steps > 1.0 - MARGIN) {
        double whole = floor(steps), frac = steps - whole;
        if (frac < MARGIN * steps || 1.0 - frac < MARGIN * steps) { free(shape); return -1; }
        n = whole + 1.0;
    }
    const double base_h = 1.0 / n, floor_h = 1.5 * base_h / pow(2.0, io[BETWEEN_HALVINGS]);
    double h = base_h;
    while (prev_s < 1.0 - 1e-12) {
        if (count >= capacity) { verdict = -1; break; }
        double *out = block + (size_t)slot * count, *in = out + S_IN, *lam = out + S_X, *pos = out + S_NODES;
        double s = prev_s + h;
        if (!(s < 1.0)) s = 1.0;  /* min(1.0, prev_s + h) */
        const double *rate = has_secant ? secant : slope;
        double ds = s - prev_s;
        for (int i = 0; i < 6; ++i) in[i] = prev_lam[i] + ds * rate[i];
        for (int i = 0; i < 3; ++i) in[6 + i] = tau_from[i] + s * dtau[i];
        /* StaticsModel.check_tau: a tau outside the limits raises there */
        if (!(-c->t_max <= in[6] && in[6] <= c->t_max && -c->t_max <= in[7] && in[7] <= c->t_max
              && c->length_lo <= in[8] && in[8] <= c->length_hi)) { verdict = -1; break; }
        in[9] = 0.0;
        in[10] = io[MAX_ITERATIONS];
        in[11] = io[TOL];
        in[12] = io[NEWTON_HALVINGS];
        in[13] = io[QUASI];
        c->newton(in, c->params, reuse ? prev_jac : NULL, out, shape);
        ++solves;
        status = (int)out[73];
        int failed = R_NONE, retry_between = 0, failed_outcome = LOST;
        if (out[73] != 0.0) {
            failed = R_NO_CONVERGENCE;
        } else if (out[66] <= 0.0) {
            outcome = COLLISION, reason = R_COLLISION; break;
        } else if (!(out[69] > c->rcond_min)) {
            outcome = FOLD, reason = R_RANK; break;
        } else if (keep_det && out[70] != start_det) {
            outcome = FOLD, reason = R_DET; break;
        } else {
            for (int i = 0; i < 6; ++i) lam[i] = out[i] - out[6 + i];
            double d_lam[6], d_tau[3], miss[6];
            for (int i = 0; i < 6; ++i) d_lam[i] = in[i] - prev_lam[i], miss[i] = lam[i] - in[i];
            for (int i = 0; i < 3; ++i) d_tau[i] = in[6 + i] - prev_tau[i];
            double a = norm_m(w_lam, d_lam, 6), b = norm_m(w_tau, d_tau, 3);
            double predicted = sqrt(a * a + b * b);
            int jumped = surely_above(norm_m(w_lam, miss, 6), max_correction * (1e-9 > predicted ? 1e-9 : predicted));
            if (jumped < 0) { verdict = -1; break; }
            if (jumped) {
                failed = R_JUMP, failed_outcome = FOLD;
            } else {
                for (int j = 0; j < nodes; ++j)
                    for (int r = 0; r < 3; ++r) pos[3 * j + r] = shape[(size_t)c->shape_rows * j + r];
                if (c->k > 0 && c->swept(prev_nodes, pos, nodes - 1, prev_length, in[8], prev_clear, out[66], c->k,
                                         c->solids) != 1) {
                    failed = R_SWEPT, failed_outcome = COLLISION, retry_between = 1;
                } else if (has_lam_to && s == 1.0) {
                    double off[6];
                    for (int i = 0; i < 6; ++i) off[i] = lam[i] - lam_to[i];
                    int elsewhere = surely_above(norm_m(w_lam, off, 6), io[MATCH]);
                    if (elsewhere < 0) { verdict = -1; break; }
                    if (elsewhere) { outcome = LOST, reason = R_ELSEWHERE; break; }
                } else if (c->stability_entry != NULL
                           && c->quick(c->stability_entry, shape, c->shape_rows, nodes, in[6], in[7], in[8], c->params,
                                       c->pivot_rtol) != 0) {
                    verdict = -1; break;  /* the full Morse index decides: Python's */
                }
            }
        }
        if (failed) {
            if (retry_between && h > floor_h) halved_between = 1;
            else if (halvings >= max_halvings) { outcome = failed_outcome, reason = failed; break; }
            else ++halvings;
            h *= 0.5;
            continue;
        }
        if (s > prev_s) {
            double step = s - prev_s;
            for (int i = 0; i < 6; ++i) secant[i] = (lam[i] - prev_lam[i]) / step;
            has_secant = 1;
        }
        for (int i = 0; i < 3; ++i) lam[6 + i] = in[6 + i];
        ++count;
        prev_lam = lam, prev_tau = in + 6, prev_jac = out + 18, prev_nodes = pos;
        prev_clear = out[66], prev_length = in[8], prev_s = s;
        if (halved_between) {
            h = 2.0 * h < base_h ? 2.0 * h : base_h;
            halved_between = 0;
        } else {
            h = base_h;
        }
    }
    free(shape);
    io[OUTCOME] = outcome;
    io[REASON] = reason;
    io[SOLVES] = solves;
    io[COUNT] = count;
    io[LAST_STATUS] = status;
    return verdict;
}
"""

# io's offsets (the C enum)
_IO_SIZE = 47
_SETTINGS = slice(30, 41)
_OUT = slice(42, 47)
# A row of the block (a slot): the solve's output block (``NEWTON_OUT``: the tip at 54:57, the
# clearance at 66, the det sign at 70, F_lambda at 18:54), its input, x = (lambda, tau), the nodes.
_S_IN = NEWTON_OUT_SIZE
ROW_X = NEWTON_OUT_SIZE + 14
ROW_NODES = ROW_X + 9
# Points a block holds; an edge that keeps more is followed in Python (none of a plan's do).
CAPACITY = 64

_OUTCOMES = {0: Outcome.REACHED, 1: Outcome.FOLD, 3: Outcome.COLLISION, 4: Outcome.LOST}
SWEPT_REASON = "backbone moved farther than its clearance allows"  # the swept test's refusal, both loops
_REASONS = ("", "no convergence", "collision", "rank-deficient F_lambda", "det F_lambda changed sign", "branch jump",
            SWEPT_REASON, ARRIVED_ELSEWHERE)


class _Context(ctypes.Structure):
    _fields_ = [("newton", ctypes.c_void_p), ("swept", ctypes.c_void_p), ("quick", ctypes.c_void_p),
                ("stability_entry", ctypes.c_void_p), ("params", ctypes.c_void_p), ("solids", ctypes.c_void_p),
                ("k", ctypes.c_int), ("nodes", ctypes.c_int), ("shape_rows", ctypes.c_int), ("pad", ctypes.c_int),
                ("weights", ctypes.c_double * 9), ("t_max", ctypes.c_double), ("length_lo", ctypes.c_double),
                ("length_hi", ctypes.c_double), ("rcond_min", ctypes.c_double), ("pivot_rtol", ctypes.c_double)]


@lru_cache(maxsize=1)
def _library() -> ctypes.CDLL | None:
    lib = native.optional_build("crhil_edge", _C_SOURCE, "the planner's compiled continuation")
    if lib is None:
        return None
    lib.crhil_follow_edge.restype = ctypes.c_int
    lib.crhil_follow_edge.argtypes = [ctypes.c_void_p] * 5 + [ctypes.c_int]
    return lib


def _address_of(fn: Any) -> int:
    return int(ctypes.cast(fn, ctypes.c_void_p).value or 0)


class _Loop:
    """One model's and metric's context for the C loop: the routines' addresses and the constants."""

    def __init__(self, lib: ctypes.CDLL, model: StaticsModel, weights: np.ndarray, energy: bool) -> None:
        backend = model._backend
        packed = sweep.solids(model.world)[4] if model.world.obstacles else np.zeros((0, 8))
        self._keep = (model.params, packed, weights)  # what the context points into
        c = self.context = _Context()
        c.newton = _address_of(backend._lib.crhil_newton)
        swept = sweep._library()
        c.swept = _address_of(swept.crhil_swept_clear) if swept is not None else 0
        quick = _quick_library()
        c.quick = _address_of(quick.crhil_morse_quick) if quick is not None else 0
        c.stability_entry = backend.entry_address("stability_at_nodes") if energy else None
        c.params = int(model.params.ctypes.data)
        c.solids = int(packed.ctypes.data)
        c.k = packed.shape[0]
        c.nodes = model.layout.n_steps + 1
        c.shape_rows = backend._shape_dims[0]
        c.weights[:] = weights.tolist()
        robot = model.robot
        c.t_max = model._t_max
        c.length_lo, c.length_hi = robot.min_length_m - 1e-12, robot.max_length_m + 1e-12
        c.rcond_min, c.pivot_rtol = RCOND_MIN, PIVOT_RTOL
        self.address = ctypes.addressof(c)
        self.follow = lib.crhil_follow_edge
        self.slot = ROW_NODES + 3 * c.nodes
        self.usable = bool(c.newton and c.swept and (c.quick and c.stability_entry or not energy))


# The last loop made, by the identity of its model, parameters, metric and mode (one tuple: threads
# swap it whole); a plan's edges share all four.
_last: tuple[Any, ...] = (None, None, None, None, None)
_settings_rows: dict[int, tuple[FollowSettings, np.ndarray]] = {}


def _loop_for(model: StaticsModel, weights: np.ndarray, energy: bool) -> _Loop | None:
    global _last
    known = _last
    if known[0] is model and known[1] is model.params and known[2] is weights and known[3] is energy:
        return known[4]  # type: ignore[no-any-return]
    lib = _library()
    loop = None
    if lib is not None and model.compiled and 1 <= model.layout.n_steps <= sweep.MAX_STEPS and sweep.compiled():
        made = _Loop(lib, model, weights, energy)
        loop = made if made.usable else None
    _last = (model, model.params, weights, energy, loop)
    return loop


def _settings_row(settings: FollowSettings) -> np.ndarray:
    """io's settings part, made once per settings object (by identity: hashing the frozen settings
    costs more than the lookup saves; ``ContinuationSettings.follow_settings`` keeps them)."""
    known = _settings_rows.get(id(settings))
    if known is not None and known[0] is settings:
        return known[1]
    if len(_settings_rows) > 64:  # settings of runs gone
        _settings_rows.clear()
    row = np.array([settings.step, settings.between_halvings, settings.max_halvings, settings.max_iterations,
                    settings.max_correction, settings.match_tolerance, settings.keep_det_sign,
                    settings.reuse_jacobian, settings.newton_halvings, settings.quasi_newton, DEFAULT_TOLERANCE_N],
                   dtype=float)
    _settings_rows[id(settings)] = (settings, row)
    return row


def follow_edge(model: StaticsModel, start: Any, tau_to: np.ndarray, check: Check, settings: FollowSettings,
                slope: np.ndarray, weights: np.ndarray,
                lam_to: np.ndarray | None) -> tuple[np.ndarray, int, Outcome, str, int] | None:
    """``follow`` of a planner's edge from the ``State`` ``start`` (``continue_edge``'s call), compiled.

    Returns the accepted points as rows of one block (``ROW_X``,
    ``ROW_NODES``), how many, the outcome, the reason and the solves spent;
    None where this loop does not serve (no compiler, settings it does not
    implement) or is not sure (the module's docstring): then ``follow``
    decides.
    """
    if (settings.steps is not None or not settings.secant or settings.max_correction is None
            or not settings.max_correction > 0.0 or settings.exact_end or not settings.with_shape
            or type(check) is not Check):
        return None
    backbone = start.backbone
    if not backbone._address:
        return None
    loop = _loop_for(model, weights, check.mode is StabilityMode.ENERGY)
    if loop is None:
        return None
    io = np.empty(_IO_SIZE)
    io[0:9] = start.x  # (lambda, tau)
    io[9:12] = tau_to
    io[12:18] = slope
    if lam_to is not None:
        io[18:24] = lam_to
    io[24] = lam_to is not None
    io[25:28] = (start.det_sign, backbone.clearance_m, backbone.length_m)
    io[_SETTINGS] = _settings_row(settings)
    block = np.empty((CAPACITY, loop.slot))
    jacobian = start.jacobian_lambda
    if jacobian is not None and not (type(jacobian) is np.ndarray and jacobian.dtype == np.float64
                                     and jacobian.strides == (8, 48)):
        jacobian = np.asfortranarray(jacobian, dtype=float)  # the loop reads it column-major, as crhil_newton does
    if loop.follow(loop.address, native.address(io), 0 if jacobian is None else native.address(jacobian.T),
                   backbone._address, native.address(block), CAPACITY) != 0:
        return None
    outcome, reason, solves, count, status = map(int, io[_OUT].tolist())
    why = _REASONS[reason]
    if reason == 1:
        why = f"no convergence ({STATUS_NAMES[status]})"
    # The kept points in a block of their own: the States of a long-lived tree hold views of it.
    return block[:count].copy(), count, _OUTCOMES[outcome], why, solves


__all__ = ["CAPACITY", "ROW_NODES", "ROW_X", "SWEPT_REASON", "follow_edge"]
