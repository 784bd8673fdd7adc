"""Energy stability of an equilibrium: its Morse index, lowest mode and the one validity check.

An equilibrium at fixed tau is a stable configuration of the robot when it
is a minimum of the total potential energy, i.e. when the second variation
has no negative eigenvalue (Morse index 0). The paper's test, full rank of
F_lambda, is kept as ``StabilityMode.RANK``: it only says the branch does
not fold there, and misses every saddle whose index does not change sign
of det F_lambda (and, for odd index, every saddle the planner starts on).

The Hessian and its Riccati pivots come from one compiled call
(``crhil.model.energy``, which also documents the discretisation, the
field-boundary rule and the dead tip moment); here they are read out.
"""

from __future__ import annotations

import ctypes
import enum
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg import eig_banded, solve_banded

from crhil.model import native
from crhil.model.compiled import Backend
from crhil.model.statics import Equilibrium, StaticsModel

_MIN, _MAX = np.minimum.reduce, np.maximum.reduce

# A node closer than this to a field boundary d = b is reported as on it [m].
FIELD_BOUNDARY_TOL_M = 1e-9

# A scalar LDL^T pivot below this fraction of its block's largest entry is
# too close to a vanishing minor to trust its sign.
PIVOT_RTOL = 1e-10

# Mode names by the dominant component of the lowest eigenvector.
MODE_OUT_OF_PLANE = "out-of-plane bending"
MODE_IN_PLANE = "in-plane bending"
MODE_TORSION = "torsion"
MODE_AXIAL = "extension/shear"


@dataclass(frozen=True, slots=True)
class Stability:
    """The second variation of the energy at one equilibrium.

    Attributes
    ----------
    morse_index
        Number of negative eigenvalues of the second variation (0: a minimum).
    lowest_eigenvalue
        Lowest eigenvalue of the scaled Hessian (rotations in rad,
        translations in units of l) [J]; NaN when not computed.
    mode
        The lowest mode's name ("out-of-plane bending", "in-plane bending",
        "torsion", "extension/shear"); "" when not computed.
    mode_shape
        (N+1, 6) [rad, m] body-frame pose variation [d theta, d p] of the
        lowest mode at every node (row 0, the clamp, is zero), unit scaled
        norm, sign fixed so its largest entry is positive; None when not computed.
    at_field_boundary
        Some node lies within 1e-9 m of a field boundary d = b, where the
        field's curvature jumps (the outside curvature is used there).
    """

    morse_index: int
    lowest_eigenvalue: float
    mode: str
    mode_shape: np.ndarray | None
    at_field_boundary: bool


def _name_mode(model: StaticsModel, eq: Equilibrium, mode_shape: np.ndarray) -> str:
    """Name a mode (N+1, 6) [rad, m] by where its elastic energy goes.

    The strain variation of segment k is (dz_{k+1} - dz_k) / h + ad_xi dz_k;
    its energy splits into bending (about the cross-section axes), torsion
    and extension/shear. Bending is in-plane when the world-frame bending
    axis is mostly normal to the plane that best holds the backbone.
    """
    shape = model.shape(eq.lam, eq.tau)
    c_diag = model.robot.stiffness_diag
    n = len(mode_shape) - 1
    h = float(eq.tau[2]) / n
    xi = (shape.wrenches - model.lambda_ad(eq.tau)) / c_diag + np.array([0, 0, 0, 0, 0, 1.0])
    w, v = xi[:-1, 0:3], xi[:-1, 3:6]
    # ad_xi at both ends of the segment, averaged: the first-order term of
    # log(exp(-dz_k) exp(h xi) exp(dz_k+1)) / h, which energy.py takes the
    # Hessian of (BCH). The left end alone is off by O(h) dtheta', which
    # GA / EI turns into a spurious shear energy: at 24 nodes it named
    # scenario 1's rolling mode extension/shear.
    ad = np.zeros((n, 6))
    for end in (mode_shape[:-1], mode_shape[1:]):
        d_th, d_p = end[:, 0:3], end[:, 3:6]
        ad += 0.5 * np.hstack([np.cross(w, d_th), np.cross(v, d_th) + np.cross(w, d_p)])
    du = np.diff(mode_shape, axis=0) / h + ad
    parts = h * c_diag * du**2
    bending = float(parts[:, 0:2].sum())
    torsion = float(parts[:, 2].sum())
    axial = float(parts[:, 3:6].sum())
    if axial > max(bending, torsion):
        return MODE_AXIAL
    if torsion > bending:
        return MODE_TORSION
    pts = shape.positions_m - shape.positions_m.mean(axis=0)
    _, sing, vt = np.linalg.svd(pts, full_matrices=False)
    if sing[1] < 1e-6 * max(sing[0], 1e-12):
        return "bending"  # straight: no bending plane to refer to
    normal = vt[2]
    axes = np.einsum("kij,kj->ki", shape.rotations[:-1, :, 0:2], du[:, 0:2])
    weights = c_diag[0]
    about_normal = float(np.sum((axes @ normal) ** 2)) * weights
    total = float(np.sum(axes**2)) * weights
    return MODE_IN_PLANE if about_normal > 0.5 * total else MODE_OUT_OF_PLANE


def _banded(diag: np.ndarray, off: np.ndarray) -> np.ndarray:
    """The scaled Hessian in LAPACK upper banded storage, (12, 6N).

    Row 11 + i - j of column j holds H[i, j] for i <= j <= i + 11.
    """
    n = diag.shape[1] // 6
    band = np.zeros((12, 6 * n))
    rows, cols = np.triu_indices(6)
    blocks_d = diag.reshape(6, n, 6)  # [i, k, j] = H_kk[i, j]
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        band[11 + r - c, c::6] = blocks_d[r, :, c]
    if n > 1:
        blocks_o = off.reshape(6, n - 1, 6)  # [i, k, j] = H_{k,k+1}[i, j]
        for i in range(6):
            for j in range(6):
                band[5 + i - j, 6 + j :: 6] = blocks_o[i, :, j]
    return band


def _inverse_iteration(band: np.ndarray, eigenvalue: float) -> np.ndarray:
    """Unit eigenvector of the banded matrix for its (known) lowest eigenvalue.

    Shifted just below the eigenvalue, two banded LU solves converge: the
    full eigendecomposition would cost a dense O(n^3) back-transformation.
    """
    size = band.shape[1]
    full = np.zeros((23, size))
    full[0:12] = band
    for d in range(1, 12):
        full[11 + d, : size - d] = band[11 - d, d:]
    scale = max(float(np.max(np.abs(band[11]))), 1e-300)
    full[11] -= eigenvalue - 1e-9 * scale
    vec = np.ones(size) / np.sqrt(size)
    for _ in range(3):
        vec = solve_banded((11, 11), full, vec)
        vec /= np.linalg.norm(vec)
    return vec


# The planner's usual Morse index in one call: the poses copied out of the solve's
# shape, the compiled ``stability_at_nodes`` called through its ``crhil_call``
# entry (``Backend.entry_address``), and ``_index``'s first test on its outputs.
# Around its 28 us of C, Python spent about 7 us a point (a block, six output views,
# two reductions over the pivots); here it is one call.
_QUICK_SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef int (*call_fn)(const double **arg, double **res);

/* 0: every scalar LDL^T pivot exceeds rtol times the largest |Riccati pivot|,
   a minimum (``_index``'s first test); 1: the full test must decide (a NaN
   anywhere included); -1: the call failed. ``states`` holds nodes columns of
   ``stride`` doubles, the poses in each column's first 12 (``Backend.shape``). */
int crhil_morse_quick(void *fn, const double *states, int stride, int nodes, double t1, double t2,
                      double length, const double *params, double rtol)
{
    int n = nodes - 1;
    if (n < 1) return -1;
    size_t sizes[6] = {36 * (size_t)n, 36 * (size_t)n, 36 * (size_t)(n - 1), 1, 1, 6 * (size_t)n};
    size_t total = 12 * (size_t)nodes + 3;
    for (int i = 0; i < 6; ++i) total += sizes[i];
    double *w = malloc(total * sizeof(double));
    if (!w) return -1;
    double *poses = w, *tau = w + 12 * (size_t)nodes, *out = tau + 3;
    for (int c = 0; c < nodes; ++c) memcpy(poses + 12 * (size_t)c, states + (size_t)stride * c, 12 * sizeof(double));
    tau[0] = t1; tau[1] = t2; tau[2] = length;
    const double *arg[3] = {poses, tau, params};
    double *res[6];
    for (int i = 0; i < 6; ++i) { res[i] = out; out += sizes[i]; }
    if (((call_fn)fn)(arg, res)) { free(w); return -1; }
    double largest = 0.0, least = INFINITY;
    int nan = 0;
    for (size_t k = 0; k < sizes[0]; ++k) {
        double a = fabs(res[0][k]);
        if (a != a) nan = 1;
        else if (a > largest) largest = a;
    }
    for (size_t k = 0; k < sizes[5]; ++k) {
        double p = res[5][k];
        if (p != p) nan = 1;
        else if (p < least) least = p;
    }
    free(w);
    return (!nan && least > rtol * largest) ? 0 : 1;
}
"""


@lru_cache(maxsize=1)
def _quick_library() -> ctypes.CDLL | None:
    lib = native.optional_build("crhil_morse", _QUICK_SOURCE, "the Morse index's quick test")
    if lib is None:
        return None
    lib.crhil_morse_quick.restype = ctypes.c_int
    lib.crhil_morse_quick.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_double,
                                      ctypes.c_double, ctypes.c_double, ctypes.c_void_p, ctypes.c_double]
    return lib


# The quick test's entry and the last parameter vector's address, by backend (one tuple
# each: threads swap it whole); the planner's points share one model, so both stay put.
_quick_entries: dict[int, tuple[Backend, int | None]] = {}
_quick_params: tuple[np.ndarray | None, int] = (None, 0)


def _surely_minimum(model: StaticsModel, eq: Equilibrium) -> bool:
    """True when ``_index`` would find ``eq`` a minimum by its first test (every scalar pivot
    clears the largest block's tolerance), from one compiled call on the poses of its solve's
    shape; False when the full test must decide (or no shape was made)."""
    global _quick_params
    backend = model._backend
    known = _quick_entries.get(id(backend))
    if known is None or known[0] is not backend:
        lib = _quick_library()
        known = (backend, backend.entry_address("stability_at_nodes") if lib is not None and backend.compiled
                 else None)
        _quick_entries[id(backend)] = known
    entry = known[1]
    if entry is None:
        return False
    # The shape (23, N+1) is column-major (``Backend.shape``): each node's column holds its pose first.
    states = eq.node_states
    if states is not None and states.strides[0] == 8:
        columns, stride, nodes = native.address(states.T), states.strides[1] // 8, states.shape[1]
    else:
        poses = model.poses_of(eq)
        if poses is None or poses.strides[0] != 8:
            return False
        columns, stride, nodes = int(poses.ctypes.data), poses.strides[1] // 8, poses.shape[1]
    params = model.params
    address = _quick_params
    if address[0] is not params:
        address = _quick_params = (params, int(params.ctypes.data))
    t1, t2, length = eq.tau.tolist()
    verdict = _quick_library().crhil_morse_quick(  # type: ignore[union-attr]
        entry, columns, stride, nodes, t1, t2, length, address[1], PIVOT_RTOL)
    return verdict == 0


def _index(model: StaticsModel, eq: Equilibrium) -> tuple[int, bool, np.ndarray, np.ndarray]:
    """Morse index, field-boundary flag, and the Hessian's diagonal and off-diagonal blocks."""
    poses = model.poses_of(eq)
    if poses is None:
        pivots, diag, off, _, boundary, scalar = model._backend.stability(eq.lambda0, eq.tau, model.params)
    else:  # the planner's continuation point, whose shape its swept test has just read
        pivots, diag, off, _, boundary, scalar = model._backend.stability_at_nodes(poses, eq.tau, model.params)
    at_boundary = bool(model.world.obstacles) and float(boundary[0]) < FIELD_BOUNDARY_TOL_M
    # The planner's usual case, a minimum far from any doubt: every scalar
    # pivot exceeds the tolerance of the largest block, so of its own block
    # too (the test below then finds nothing doubtful and nothing negative).
    # NaN fails the comparison and takes the full test.
    # The largest |pivot| is max(pivots.max(), -pivots.min()) in one pass (negation and
    # abs are exact; a NaN gives NaN either way), and the ufuncs' own reductions are
    # ``ndarray.min`` and ``max`` without their Python wrappers.
    if _MIN(scalar, axis=None) > PIVOT_RTOL * _MAX(np.abs(pivots), axis=None):
        return 0, at_boundary, diag, off
    # Scalar pivots give each D_k's inertia unless one is tiny against its
    # block (a near-vanishing leading minor): then that block's eigenvalues.
    scale = np.abs(pivots).reshape(6, -1, 6).max(axis=(0, 2))  # (N,)
    doubtful = np.any(~(np.abs(scalar) > PIVOT_RTOL * scale), axis=0)  # NaN is doubtful too
    index = int(np.count_nonzero(scalar[:, ~doubtful] < 0.0))
    if np.any(doubtful):
        blocks = pivots.reshape(6, -1, 6).transpose(1, 0, 2)[doubtful]
        index += int(np.count_nonzero(np.linalg.eigvalsh(blocks) < 0.0))
    return index, at_boundary, diag, off


def morse_index(model: StaticsModel, eq: Equilibrium) -> int:
    """The Morse index of ``eq`` alone (no mode): the cheap test a planner runs per point."""
    if _surely_minimum(model, eq):
        return 0
    return _index(model, eq)[0]


def stability(model: StaticsModel, eq: Equilibrium, *, with_mode: bool = False) -> Stability:
    """Morse index (and, if asked or if unstable, the lowest mode) of ``eq``.

    Parameters
    ----------
    model
        The statics model ``eq`` was solved with.
    eq
        A (converged) equilibrium; its backbone nodes define the discrete energy.
    with_mode
        Also compute the lowest eigenpair of the scaled Hessian (it always
        is when the index is positive).

    Returns
    -------
    Stability
        The index counts multiplicities: a double mode (the Euler column at
        twice its critical load) gives index 2.
    """
    index, at_boundary, diag, off = _index(model, eq)
    if not (with_mode or index > 0):
        return Stability(index, float("nan"), "", None, at_boundary)
    n = model.layout.n_steps
    band = _banded(diag, off)
    lowest = float(eig_banded(band, lower=False, eigvals_only=True, select="i", select_range=(0, 0))[0])
    vec = _inverse_iteration(band, lowest).reshape(n, 6)
    vec = vec * np.sign(vec.flat[np.argmax(np.abs(vec))])
    shape = np.vstack([np.zeros((1, 6)), vec])
    shape[:, 3:6] *= float(eq.tau[2])
    return Stability(index, lowest, _name_mode(model, eq, shape), shape, at_boundary)


def energy_j(model: StaticsModel, eq: Equilibrium) -> float:
    """Total potential energy E of ``eq`` at its tau [J] (the discrete energy of ``stability``)."""
    return float(model._backend.stability(eq.lambda0, eq.tau, model.params)[3][0])


class StabilityMode(enum.Enum):
    """Which equilibria count as stable: energy minima, or the paper's full rank of F_lambda."""

    ENERGY = "energy"
    RANK = "rank"


@dataclass(frozen=True, slots=True)
class Verdict:
    """Whether an equilibrium is usable; ``reason`` is "" when ok, else one line."""

    ok: bool
    reason: str


_OK = Verdict(True, "")


def describe_instability(st: Stability) -> str:
    """``unstable: Morse index 1 (out-of-plane bending)``."""
    return f"unstable: Morse index {st.morse_index}" + (f" ({st.mode})" if st.mode else "")


@dataclass(frozen=True, slots=True)
class Check:
    """The one validity check every caller is handed (OMPL's validity checker).

    ``check(model, eq)`` is ok for a converged, full-rank, collision-free
    equilibrium that, in ``ENERGY`` mode, is also a minimum (index 0).
    ``explain`` names the lowest mode in the reason of an unstable verdict
    (a few milliseconds); the planner's inner loops turn it off.
    """

    mode: StabilityMode = StabilityMode.ENERGY
    explain: bool = True

    def __call__(self, model: StaticsModel, eq: Equilibrium) -> Verdict:
        if not eq.converged:
            return Verdict(False, "not converged")
        if not eq.rank_stable:
            return Verdict(False, "rank deficient")
        if not eq.collision_free:
            return Verdict(False, "collision")
        if self.mode is StabilityMode.ENERGY:
            if not self.explain:
                index = morse_index(model, eq)
                return _OK if index == 0 else Verdict(False, f"unstable: Morse index {index}")
            st = stability(model, eq)
            if st.morse_index > 0:
                return Verdict(False, describe_instability(st))
        return _OK


# Falling off a saddle: the rod is pushed along its negative mode by these
# fractions of the push that changes the base moment by ``FALL_MOMENT_SCALE_NM``,
# smallest first, each way (the mode's own sign first); the first push from
# which Newton lands on a minimum of lower energy is where the rod falls.
FALL_PUSHES = (0.05, 0.1, 0.2, 0.4, 0.8)
# Base moment change [N m] of a unit push (the size of the bending moments a
# contact branch carries: scenario 1's two branches differ by 0.7 N m).
FALL_MOMENT_SCALE_NM = 0.1
# An energy at least this much below the saddle's counts as having fallen [J].
FALL_ENERGY_DROP_J = 1e-9
# Newton iterations allowed for a push to settle.
FALL_ITERATIONS = 200


def fall(model: StaticsModel, saddle: Equilibrium, st: Stability | None = None) -> Equilibrium | None:
    """The minimum a rod reaches when it leaves ``saddle`` along its negative mode, or None.

    The mode (N+1, 6) [rad, m] is a pose variation that vanishes at the
    clamp; the base strain it implies, (dz_1 - dz_0) / h, times C, is the
    change of lambda that starts the rod along it. Newton from the pushed
    lambda, at the same tau, lands on an equilibrium; the first push
    (``FALL_PUSHES``) that lands on a collision-free minimum of lower energy
    than the saddle is the fall. ``st`` is the saddle's stability with its
    mode, if already computed.
    """
    st = stability(model, saddle, with_mode=True) if st is None or st.mode_shape is None else st
    if st.morse_index == 0 or st.mode_shape is None:
        return None
    mode_shape = st.mode_shape
    h = float(saddle.tau[2]) / (len(mode_shape) - 1)
    d_lam = model.robot.stiffness_diag * (mode_shape[1] - mode_shape[0]) / h
    scale = float(np.linalg.norm(d_lam[:3]))
    if not scale > 0.0:
        return None
    d_lam = d_lam * (FALL_MOMENT_SCALE_NM / scale)
    e_saddle = energy_j(model, saddle)
    resting = Check(explain=False)
    for push in FALL_PUSHES:
        for sign in (1.0, -1.0):
            cand = model.solve(saddle.tau, saddle.lam + sign * push * d_lam, max_iterations=FALL_ITERATIONS)
            if resting(model, cand).ok and energy_j(model, cand) < e_saddle - FALL_ENERGY_DROP_J:
                return cand
    return None
