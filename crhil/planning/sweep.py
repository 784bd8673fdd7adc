"""The swept-backbone test of a continuation step, compiled, with its numpy twin.

Between two configurations a and b of one edge the backbone sweeps through
space. Points are paired by arc length from the base (a longer rod's extra
piece pairs with the shorter rod's tip) and each pair moves on a straight
line: a point moving delta between two points at clearances c1, c2 stays at
least (c1 + c2 - delta) / 2 outside a convex solid, so delta < c1 + c2 at
every pair proves the swept backbone collision-free. The pairs are taken
at both rods' node arc lengths (each rod resampled linearly at the other's).
Pairing by arc length rather than by node index matters: a length change
slides nodes along the backbone by up to the change, while the curve near
a contact barely moves. The tip alone bounds nothing: in scenario 1 it
swings 5 mm while the node next to the ball moves 1 mm.

Quick accept, the same verdict: a resampled point lies within half a chord
of a node, the distance to a solid is 1-Lipschitz, and a state's clearance
is the least over its nodes; far from every solid that bound alone proves
the sweep clear.

The test runs once per accepted continuation step, on two rods of a few
dozen nodes: in numpy, about twenty calls of a few microseconds of dispatch
each (85 us on scenario 1, half the step's own solve). The same arithmetic
in C (:mod:`crhil.model.native`, strict IEEE) costs a few microseconds; the
numpy twin runs where no C compiler is, and a test holds the two to the
same verdicts.
"""

from __future__ import annotations

import ctypes
import math
from functools import lru_cache

import numpy as np

from crhil.model import World, native

_C_SOURCE = r"""
#include <math.h>

/* Least distance of point p to the k solid cores; each core is 8 doubles:
   segment start (3), segment (3), |segment|^2 (1 for a sphere), radius. */
static double clearance(const double *p, int k, const double *solids)
{
    double best = INFINITY;
    for (int j = 0; j < k; ++j) {
        const double *o = solids + 8 * j;
        double r0 = p[0] - o[0], r1 = p[1] - o[1], r2 = p[2] - o[2];
        double t = (r0 * o[3] + r1 * o[4] + r2 * o[5]) / o[6];
        t = t < 0.0 ? 0.0 : (t > 1.0 ? 1.0 : t);
        double g0 = r0 - t * o[3], g1 = r1 - t * o[4], g2 = r2 - t * o[5];
        double d = sqrt(g0 * g0 + g1 * g1 + g2 * g2) - o[7];
        if (d < best) best = d;
    }
    return best;
}

/* The rod of n + 1 nodes (row-major (n + 1, 3)) of length len at arc length s. */
static void resample(const double *pos, int n, double len, double s, double *out)
{
    double u = s / len;
    u = (u < 0.0 ? 0.0 : (u > 1.0 ? 1.0 : u)) * n;
    int i = (int)u;
    if (i > n - 1) i = n - 1;
    double w = u - i;
    for (int c = 0; c < 3; ++c) out[c] = pos[3 * i + c] * (1.0 - w) + pos[3 * (i + 1) + c] * w;
}

double crhil_longest_chord(const double *pos, int n)
{
    double best = 0.0;
    for (int i = 0; i < n; ++i) {
        double d0 = pos[3 * i + 3] - pos[3 * i], d1 = pos[3 * i + 4] - pos[3 * i + 1],
               d2 = pos[3 * i + 5] - pos[3 * i + 2];
        double q = d0 * d0 + d1 * d1 + d2 * d2;
        if (q > best) best = q;
    }
    return sqrt(best);
}

/* 1 when the sweep from rod a (length la, clearance ca) to rod b (lb, cb) provably misses every
   solid; the quick bound from both rods' longest chords (``Backbone.chord_m``), in Python's order. */
int crhil_swept_clear(const double *a, const double *b, int n, double la, double lb, double ca, double cb,
                      int k, const double *solids)
{
    double step = 1.0 / n, pa[3 * 1024], pb[3 * 1024], moved[1024];
    int m = 2 * (n + 1), quick_ok = 1;
    if (n < 1 || n > 511) return -1;
    double quick = ca - 0.5 * crhil_longest_chord(a, n) + cb - 0.5 * crhil_longest_chord(b, n);
    for (int q = 0; q < m; ++q) {
        int g = q % (n + 1);
        double grid = g == n ? 1.0 : g * step;
        double s = grid * (q < n + 1 ? la : lb);
        resample(a, n, la, s, pa + 3 * q);
        resample(b, n, lb, s, pb + 3 * q);
        double d0 = pb[3 * q] - pa[3 * q], d1 = pb[3 * q + 1] - pa[3 * q + 1], d2 = pb[3 * q + 2] - pa[3 * q + 2];
        moved[q] = sqrt(d0 * d0 + d1 * d1 + d2 * d2);
        if (!(moved[q] < quick)) quick_ok = 0;
    }
    if (quick_ok) return 1;
    for (int q = 0; q < m; ++q)
        if (!(moved[q] < clearance(pa + 3 * q, k, solids) + clearance(pb + 3 * q, k, solids))) return 0;
    return 1;
}
"""

MAX_STEPS = 511  # the C routine's stack arrays hold 2 (n + 1) <= 1024 pairs


@lru_cache(maxsize=1)
def _library() -> ctypes.CDLL | None:
    lib = native.optional_build("crhil_sweep", _C_SOURCE, "the swept-backbone test")
    if lib is None:
        return None
    lib.crhil_longest_chord.restype = ctypes.c_double
    lib.crhil_longest_chord.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.crhil_swept_clear.restype = ctypes.c_int
    lib.crhil_swept_clear.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_double,
                                      ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_int,
                                      ctypes.c_void_p]
    return lib


def compiled() -> bool:
    """Whether the C routines serve this process."""
    return _library() is not None


@lru_cache(maxsize=32)
def solids(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """The world's solid cores: segment starts (k, 3) [m], segments (k, 3) [m], |segment|^2 with 1 for
    a sphere (k,), radii (k,) [m]; and the same packed 8 doubles a core, (k, 8), with its address."""
    starts = np.array([ob.start_m for ob in world.obstacles], dtype=float).reshape(-1, 3)
    segs = np.array([ob.end_m for ob in world.obstacles], dtype=float).reshape(-1, 3) - starts
    radii = np.array([ob.radius_m for ob in world.obstacles], dtype=float)
    denom = np.einsum("ij,ij->i", segs, segs)
    # A sphere is a segment of length zero: its closest point is its start
    # (any positive divisor gives t = 0 there).
    safe = np.where(denom > 0.0, denom, 1.0)
    packed = np.ascontiguousarray(np.column_stack((starts, segs, safe, radii)))
    return starts, segs, safe, radii, packed, packed.ctypes.data


# The last world ``swept_clear`` packed, by identity: ``solids``' cache hashes
# the whole world (every obstacle's fields) on each of a plan's ~800 calls.
_last_solids: tuple[World | None, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int] | None] = \
    (None, None)


def _solids_of(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """``solids(world)``, from the last call's when ``world`` is the same object (one tuple: threads swap it whole)."""
    global _last_solids
    known_world, packed = _last_solids
    if known_world is not world or packed is None:
        packed = solids(world)
        _last_solids = (world, packed)
    return packed


def point_clearances(world: World, positions_m: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 3) [m] to the nearest solid core, (n,) [m] (+inf: no obstacles)."""
    if not world.obstacles:
        return np.full(positions_m.shape[0], np.inf)
    starts, segs, safe, radii, _, _ = solids(world)
    rel = positions_m[:, None, :] - starts  # (n, k, 3)
    t = np.clip(np.einsum("nkj,kj->nk", rel, segs) / safe, 0.0, 1.0)
    gap = rel - t[:, :, None] * segs
    d = np.sqrt(np.einsum("nkj,nkj->nk", gap, gap)) - radii
    return d.min(axis=1)  # type: ignore[no-any-return]


def resample(positions_m: np.ndarray, length_m: float, s_m: np.ndarray) -> np.ndarray:
    """Backbone points at arc lengths ``s_m`` (clamped to the tip), by linear interpolation."""
    n = positions_m.shape[0] - 1
    u = np.clip(s_m / length_m, 0.0, 1.0) * n
    i = np.minimum(u.astype(int), n - 1)
    w = (u - i)[:, None]
    return positions_m[i] * (1.0 - w) + positions_m[i + 1] * w


class Backbone:
    """One configuration's backbone as the swept test reads it: nodes, length, clearance, longest chord.

    ``positions_m`` (N+1, 3) must stay alive and unchanged while this object
    does (the C routine reads it by address). The C routine measures both
    rods' chords itself: a backbone is made at every continuation point and
    tested once or twice, so ``chord_m`` is computed only when read.
    """

    __slots__ = ("positions_m", "length_m", "clearance_m", "_chord_m", "_address")

    def __init__(self, positions_m: np.ndarray, length_m: float, clearance_m: float) -> None:
        # (the nodes ``backbone_m`` copies are C-ordered float64 already; strides, not flags: cheaper)
        if not (type(positions_m) is np.ndarray and positions_m.dtype == np.float64
                and positions_m.strides == (24, 8)):
            positions_m = np.ascontiguousarray(positions_m, dtype=float)
        self.positions_m = positions_m
        self.length_m = length_m
        self.clearance_m = clearance_m
        self._chord_m: float | None = None
        n = positions_m.shape[0] - 1
        self._address = native.address(positions_m) if 1 <= n <= MAX_STEPS and _library() is not None else 0

    @classmethod
    def at(cls, positions_m: np.ndarray, length_m: float, clearance_m: float, address: int) -> Backbone:
        """A backbone of C-ordered float64 nodes whose address the caller knows (the compiled
        continuation's points), without ``__init__``'s checks."""
        made = cls.__new__(cls)
        made.positions_m, made.length_m, made.clearance_m, made._chord_m = positions_m, length_m, clearance_m, None
        made._address = address
        return made

    @property
    def chord_m(self) -> float:
        """The longest distance between consecutive nodes [m]."""
        chord = self._chord_m
        if chord is None:
            lib, n = _library(), self.positions_m.shape[0] - 1
            if self._address and lib is not None:
                chord = float(lib.crhil_longest_chord(self._address, n))
            else:
                d = self.positions_m[1:] - self.positions_m[:-1]
                chord = math.sqrt(np.max(np.einsum("ij,ij->i", d, d)))
            self._chord_m = chord
        return chord


def swept_clear(world: World, a: Backbone, b: Backbone) -> bool:
    """True when the straight-line sweep from backbone ``a`` to ``b`` provably misses every solid."""
    if not world.obstacles:
        return True
    if a._address and b._address:
        lib = _library()
        assert lib is not None
        packed = _solids_of(world)
        verdict = lib.crhil_swept_clear(a._address, b._address, a.positions_m.shape[0] - 1, a.length_m,
                                        b.length_m, a.clearance_m, b.clearance_m, packed[4].shape[0], packed[5])
        return verdict == 1
    return swept_clear_numpy(world, a, b)


def swept_clear_numpy(world: World, a: Backbone, b: Backbone, quick: float | None = None) -> bool:
    """:func:`swept_clear` in numpy (the C routine's twin)."""
    if quick is None:
        quick = a.clearance_m - 0.5 * a.chord_m + b.clearance_m - 0.5 * b.chord_m
    la, lb = a.length_m, b.length_m
    n = a.positions_m.shape[0] - 1
    grid = np.linspace(0.0, 1.0, n + 1)
    s = np.concatenate((grid * la, grid * lb))
    pa, pb = resample(a.positions_m, la, s), resample(b.positions_m, lb, s)
    d = pb - pa
    moved = np.sqrt(np.einsum("ij,ij->i", d, d))
    if np.max(moved) < quick:
        return True
    clear = point_clearances(world, np.concatenate((pa, pb)))  # one call for both rods
    m = len(s)
    return bool(np.all(moved < clear[:m] + clear[m:]))


__all__ = ["Backbone", "compiled", "point_clearances", "resample", "solids", "swept_clear", "swept_clear_numpy"]
