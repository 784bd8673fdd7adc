"""Tangent-space charts of the stable manifold and the tests for chart membership.

A chart c has an origin x_c = (lambda_c, tau_c) on the manifold F = 0, the
paper's non-orthogonal basis Phi_c = [-F_lambda^-1 F_tau; I] (9, 3), a radius
R and a tolerance epsilon. Chart coordinates y (3,) map to the ambient space
by phi_c(y) = x_c + Phi_c y; psi_c(y) is the equilibrium at tau = tau_c + y
(the bottom block of Phi_c is I, so y is a tau offset), found by Newton from
phi_c(y) -- that solve lives with the planner, not here.

Coordinates of an ambient point x are its M-orthogonal projection

    y = (Phi_c^T M Phi_c)^-1 Phi_c^T M (x - x_c),

the paper's (Phi^T Phi)^-1 Phi^T (x - x_c) written in the metric the paper
measures every distance with. In the plain form the length coordinate (m)
is worth nothing next to tensions (N); in M it weighs what M says it does.
For the same reason the half-space inequality between neighbours,
2 y^T y_j <= y_j^T y_j in the paper, is evaluated with the Gram matrix
G = Phi_c^T M Phi_c: 2 y^T G y_j <= y_j^T G y_j, the bisector between the
two origins as seen in the chart's own tangent plane.

``membership`` is the one implementation of those tests: the ``Atlas``
the planner grows calls it with its cached projectors, and the executor's
chart monitor (through ``crhil.planning.path_charts``) with a plan's
frozen charts. Everything here is plain numpy on single points, but for
the chart choice's weights, which a two-tree plan draws about 900 times over
up to a few hundred charts: a small C routine makes them (its numpy twin,
the same arithmetic, runs without a compiler).
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from crhil.model import native

# np.einsum with optimize=False is this call behind a Python wrapper that
# costs a third of it on the planner's (n, 9) searches, thousands per plan.
try:
    from numpy._core.multiarray import c_einsum as einsum
except ImportError:  # pragma: no cover - a numpy that moved it
    einsum = np.einsum

DIMENSION = 9
CHART_DIMENSION = 3

# ``Atlas.choose``'s numpy, in C: about a dozen ufunc calls on a few hundred
# doubles, where the dispatch costs more than the arithmetic. The weights
# (max N - N_i)^2 are whole numbers, so their sum is exact in any order (the
# counts stay far below 2^26); the cumulative sum runs in numpy's order, one
# add after another, and every operation is one IEEE rounding (strict flags:
# no contraction), so the cdf, and the chart drawn from it, are numpy's.
_CHOOSE_SOURCE = r"""
#include <stdint.h>

/* cdf[0..n) of the charts ids[0..n): the weights (max - counts)^2 normalised,
   summed cumulatively, divided by the last; 0 when every weight is zero. */
int crhil_chart_cdf(const double *counts, const int64_t *ids, int n, double *cdf)
{
    double top = counts[ids[0]], total = 0.0, acc = 0.0;
    for (int i = 1; i < n; ++i)
        if (counts[ids[i]] > top) top = counts[ids[i]];
    for (int i = 0; i < n; ++i) {
        double w = top - counts[ids[i]];
        cdf[i] = w * w;
        total += cdf[i];
    }
    if (!(total > 0.0)) return 0;
    for (int i = 0; i < n; ++i) {
        acc = i == 0 ? cdf[0] / total : acc + cdf[i] / total;
        cdf[i] = acc;
    }
    for (int i = 0; i < n; ++i) cdf[i] /= acc;
    return 1;
}

/* numpy's searchsorted(cdf, u, side="right") on the non-decreasing cdf. */
int crhil_chart_pick(const double *cdf, int n, double u)
{
    int k = 0;
    while (k < n && cdf[k] <= u) ++k;
    return k;
}
"""


@lru_cache(maxsize=1)
def _choose_library() -> ctypes.CDLL | None:
    lib = native.optional_build("crhil_chart_choice", _CHOOSE_SOURCE, "the chart choice")
    if lib is None:
        return None
    lib.crhil_chart_cdf.restype = ctypes.c_int
    lib.crhil_chart_cdf.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]
    lib.crhil_chart_pick.restype = ctypes.c_int
    lib.crhil_chart_pick.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_double]
    return lib


@dataclass(frozen=True, slots=True)
class Metric:
    """The paper's diagonal metric ||x|| = sqrt(x^T M x) on x = (lambda, tau).

    Attributes
    ----------
    diagonal
        (9,) weights in SI: [N^-2 m^-2 x3, N^-2 x3, N^-2 x2, m^-2].
    """

    diagonal: np.ndarray
    _tau_diagonal: np.ndarray = field(init=False, repr=False, compare=False)  # diagonal[6:], sliced once

    def __post_init__(self) -> None:
        object.__setattr__(self, "_tau_diagonal", self.diagonal[6:])

    @classmethod
    def of(cls, diagonal: np.ndarray | list[float] | tuple[float, ...]) -> Metric:
        d = np.asarray(diagonal, dtype=float).reshape(-1)
        if d.shape != (DIMENSION,) or not np.all(np.isfinite(d)) or np.any(d <= 0.0):
            raise ValueError(f"metric diagonal must be 9 positive numbers, got {d.tolist()}")
        return cls(d)

    @property
    def sqrt(self) -> np.ndarray:
        """(9,) square roots of the weights: scaled coordinates are sqrt(M) x."""
        return np.sqrt(self.diagonal)

    def norm(self, x: np.ndarray) -> float:
        """||x||_M of one (9,) vector."""
        if type(x) is not np.ndarray:  # the planner's calls: float arrays already
            x = np.asarray(x, dtype=float)
        # ndarray.dot is np.dot without its dispatch; math.sqrt: the same rounding, no numpy scalar
        return math.sqrt((x * self.diagonal).dot(x))

    def norms(self, xs: np.ndarray) -> np.ndarray:
        """||x||_M of each row of (n, 9) ``xs``, (n,)."""
        xs = np.asarray(xs, dtype=float)
        return np.sqrt(einsum("ij,j,ij->i", xs, self.diagonal, xs))

    def tau_norm(self, dtau: np.ndarray) -> float:
        """||(0, dtau)||_M of a (3,) actuation difference."""
        if type(dtau) is not np.ndarray:
            dtau = np.asarray(dtau, dtype=float)
        return math.sqrt((dtau * self._tau_diagonal).dot(dtau))


# The paper's M for (lambda, tau) in SI: moments weigh 10 per N m, forces
# 0.89 per N, tensions 1 per N, length 1 per cm.
PAPER_METRIC_DIAGONAL = (1e2, 1e2, 1e2, 0.8, 0.8, 0.8, 1.0, 1.0, 1e4)


ChartKey = tuple[int, int]  # (generation, chart_id): a chart across a plan and its replans


@dataclass(frozen=True, slots=True)
class Chart:
    """One tangent-space chart of the atlas.

    Attributes
    ----------
    chart_id
        Index of the chart in its atlas.
    origin
        (9,) x_c = (lambda [N m, N], tau [N, N, m]), an equilibrium.
    basis
        (9, 3) Phi_c = [-F_lambda^-1 F_tau; I] at the origin.
    radius
        R: chart validity radius in the metric M.
    epsilon
        Largest M-distance allowed between phi_c(y) and the manifold point.
    neighbour_ids
        Ids of the neighbouring charts (origins within 2R).
    neighbour_y
        (k, 3) y_j: neighbour j's origin in this chart's coordinates, one row
        per entry of ``neighbour_ids``.
    generation
        Which atlas the chart belongs to: 0 for the plan's, n for the n-th
        local replan's during execution. Ids (and neighbour ids) count within
        one generation; ``key`` names a chart across them.
    """

    chart_id: int
    origin: np.ndarray
    basis: np.ndarray
    radius: float
    epsilon: float
    neighbour_ids: tuple[int, ...]
    neighbour_y: np.ndarray
    generation: int = 0

    @property
    def key(self) -> ChartKey:
        """(generation, chart_id)."""
        return (self.generation, self.chart_id)

    def neighbour_key(self, neighbour_id: int) -> ChartKey:
        """The key of neighbour ``neighbour_id`` (a neighbour is always of the same generation)."""
        return (self.generation, neighbour_id)


@dataclass(frozen=True, slots=True)
class Membership:
    """The paper's chart tests of one point against one chart.

    Attributes
    ----------
    y
        (3,) the point's chart coordinates (M-orthogonal projection).
    reach
        ||Phi_c y||_M.
    within_radius
        Criterion 1: ``reach`` <= R.
    within_epsilon
        Criterion 2: ||phi_c(y) - x||_M <= epsilon.
    violated
        Ids of the neighbours whose half-space excludes ``y``.
    """

    y: np.ndarray
    reach: float
    within_radius: bool
    within_epsilon: bool
    violated: tuple[int, ...]

    @property
    def valid(self) -> bool:
        """Both criteria hold (the tangent plane is a good chart here)."""
        return self.within_radius and self.within_epsilon

    @property
    def inside(self) -> bool:
        """Valid, and inside every neighbour's half-space: the chart owns the point."""
        return self.valid and not self.violated


def projector(basis: np.ndarray, metric: Metric) -> tuple[np.ndarray, np.ndarray]:
    """The M-orthogonal projector onto span(basis) and its Gram matrix.

    Returns
    -------
    projector
        (3, 9) P = (Phi^T M Phi)^-1 Phi^T M, so y = P (x - x_c).
    gram
        (3, 3) G = Phi^T M Phi: ||Phi y||_M^2 = y^T G y.
    """
    weighted = basis.T * metric.diagonal  # Phi^T M, (3, 9)
    gram = weighted @ basis
    return np.linalg.solve(gram, weighted), gram


def coordinates(chart: Chart, x: np.ndarray, metric: Metric) -> np.ndarray:
    """y (3,): the M-orthogonal projection of ambient ``x`` (9,) onto the chart."""
    p, _ = projector(chart.basis, metric)
    return p @ (np.asarray(x, dtype=float) - chart.origin)


def ambient(chart: Chart, y: np.ndarray) -> np.ndarray:
    """phi_c(y) = x_c + Phi_c y, (9,)."""
    return chart.origin + chart.basis @ np.asarray(y, dtype=float)


def _violated(neighbour_ids: Sequence[int], neighbour_y: np.ndarray, gram: np.ndarray,
              y: np.ndarray) -> tuple[int, ...]:
    """Ids j among ``neighbour_ids`` with 2 y^T G y_j > y_j^T G y_j (``neighbour_y`` (k, 3) the y_j)."""
    if not len(neighbour_ids):
        return ()
    return _violated_of(neighbour_ids, *_half_spaces(neighbour_y, gram), y)


def _half_spaces(neighbour_y: np.ndarray, gram: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The neighbours' half-spaces 2 y^T g_j <= b_j: rows g_j = G y_j (k, 3) and b_j = y_j^T G y_j (k,)."""
    gy = neighbour_y @ gram  # rows y_j^T G, (k, 3)
    return gy, einsum("ij,ij->i", gy, neighbour_y)


def _criteria(origin: np.ndarray, basis: np.ndarray, proj: np.ndarray, radius: float, epsilon: float,
              x: np.ndarray, metric: Metric, *, lazy: bool = False) -> tuple[np.ndarray, float, bool, bool]:
    """Criteria 1 and 2 at ambient ``x`` (9,): (y (3,), ||Phi y||_M, reach <= R, ||phi(y) - x||_M <= epsilon).

    ``lazy``: criterion 2 is not evaluated (False) where criterion 1 fails,
    for a caller that needs only both.
    """
    y = proj @ (x - origin)
    step = basis @ y
    reach = metric.norm(step)
    within_radius = reach <= radius
    within_epsilon = (within_radius or not lazy) and metric.norm(origin + step - x) <= epsilon
    return y, reach, within_radius, within_epsilon


def _violated_of(neighbour_ids: Sequence[int], gy: np.ndarray, bound: np.ndarray, y: np.ndarray) -> tuple[int, ...]:
    """``_violated`` from the half-spaces ``_half_spaces`` gives."""
    if not len(neighbour_ids):
        return ()
    bad = (2.0 * (gy @ y) > bound).tolist()
    if True not in bad:  # the usual answer
        return ()
    return tuple(j for j, b in zip(neighbour_ids, bad, strict=True) if b)


def _membership(origin: np.ndarray, basis: np.ndarray, proj: np.ndarray, gram: np.ndarray,
                radius: float, epsilon: float, neighbour_ids: Sequence[int], neighbour_y: np.ndarray,
                x: np.ndarray, metric: Metric) -> Membership:
    """The tests themselves, on a chart's parts; ``proj``, ``gram`` from ``projector``."""
    y, reach, within_radius, within_epsilon = _criteria(origin, basis, proj, radius, epsilon, x, metric)
    return Membership(y=y, reach=reach, within_radius=within_radius, within_epsilon=within_epsilon,
                      violated=_violated(neighbour_ids, neighbour_y, gram, y))


def membership(chart: Chart, x: np.ndarray, metric: Metric) -> Membership:
    """The paper's tests of ambient ``x`` (9,) against ``chart``: criteria R and epsilon, and the half-spaces."""
    proj, gram = projector(chart.basis, metric)
    return _membership(chart.origin, chart.basis, proj, gram, chart.radius, chart.epsilon,
                       chart.neighbour_ids, chart.neighbour_y, np.asarray(x, dtype=float), metric)


def within_radius(chart: Chart, y: np.ndarray, metric: Metric) -> bool:
    """Criterion 1 at chart coordinates ``y`` (3,): ||Phi_c y||_M <= R."""
    return metric.norm(chart.basis @ y) <= chart.radius


def within_epsilon(chart: Chart, y: np.ndarray, x: np.ndarray, metric: Metric) -> bool:
    """Criterion 2: ||phi_c(y) - x||_M <= epsilon (the tangent plane still fits)."""
    return metric.norm(ambient(chart, y) - np.asarray(x, dtype=float)) <= chart.epsilon


def violated_neighbours(chart: Chart, y: np.ndarray, metric: Metric) -> tuple[int, ...]:
    """Ids of neighbours j whose half-space 2 y^T G y_j <= y_j^T G y_j excludes ``y``."""
    _, gram = projector(chart.basis, metric)
    return _violated(chart.neighbour_ids, chart.neighbour_y, gram, np.asarray(y, dtype=float))


def contains(chart: Chart, x: np.ndarray, metric: Metric) -> bool:
    """True when ``x`` (9,) lies in the chart: both criteria and every half-space."""
    return membership(chart, x, metric).inside


class Atlas:
    """A growing collection of charts with their neighbour inequalities.

    The planner adds charts; ``chart(i)`` returns frozen ``Chart`` values for
    callers that keep them. Projectors are cached because every membership
    test needs one.
    """

    def __init__(self, metric: Metric, *, radius: float, epsilon: float) -> None:
        self.metric = metric
        self.radius = float(radius)
        self.epsilon = float(epsilon)
        self._origins: list[np.ndarray] = []
        self._origin_rows = np.empty((64, DIMENSION))  # the origins as one array, for the neighbour search
        self._bases: list[np.ndarray] = []
        self._projectors: list[np.ndarray] = []
        self._grams: list[np.ndarray] = []
        self._whiteners: list[np.ndarray] = []
        self._neighbours: list[dict[int, np.ndarray]] = []
        # chart -> its neighbours' y_j, one row each in ``_neighbours``' order (room to grow after them)
        self._neighbour_rows: list[np.ndarray] = []
        # chart -> its neighbour ids, y_j and half-spaces (``_half_spaces``), until a neighbour is added
        self._neighbour_cache: dict[int, tuple[tuple[int, ...], np.ndarray, np.ndarray, np.ndarray]] = {}
        self._counts = np.zeros(64)  # N_i: times chart i was chosen for sampling (floats, for ``choose``)
        self._choice = _choose_library()
        # ``choose``'s buffers: the counts' address, every chart's id, the cdf (each grows with the atlas)
        self._counts_address = self._counts.ctypes.data
        self._all_ids = np.arange(64, dtype=np.intp)
        self._cdf = np.empty(64)
        self._cdf_address = self._cdf.ctypes.data

    def __len__(self) -> int:
        return len(self._origins)

    @property
    def samples(self) -> list[int]:
        """N_i: times chart i was chosen for sampling (a copy)."""
        return [int(c) for c in self._counts[: len(self)]]

    @samples.setter
    def samples(self, counts: list[int]) -> None:
        if len(counts) != len(self):
            raise ValueError(f"{len(counts)} sample counts for {len(self)} charts")
        self._counts[: len(self)] = counts

    def add(self, origin: np.ndarray, basis: np.ndarray) -> int:
        """Add a chart at ``origin`` (9,) with ``basis`` (9, 3); link neighbours within 2R."""
        origin = np.asarray(origin, dtype=float).copy()
        basis = np.asarray(basis, dtype=float).copy()
        proj, gram = projector(basis, self.metric)
        cid = len(self._origins)
        links: dict[int, np.ndarray] = {}
        if cid:
            near = np.flatnonzero(self.metric.norms(self._origin_rows[:cid] - origin) <= 2.0 * self.radius)
            for j in near.tolist():
                links[j] = proj @ (self._origins[j] - origin)
                y_new = self._neighbours[j][cid] = self._projectors[j] @ (origin - self._origins[j])
                rows, k = self._neighbour_rows[j], len(self._neighbours[j]) - 1
                if k == len(rows):
                    rows = self._neighbour_rows[j] = np.concatenate([rows, np.empty_like(rows)])
                rows[k] = y_new
                self._neighbour_cache.pop(j, None)
        if cid == len(self._origin_rows):
            self._origin_rows = np.concatenate([self._origin_rows, np.empty_like(self._origin_rows)])
        self._origin_rows[cid] = origin
        self._origins.append(origin)
        self._bases.append(basis)
        self._projectors.append(proj)
        self._grams.append(gram)
        self._whiteners.append(np.linalg.inv(np.linalg.cholesky(gram)).T)
        self._neighbours.append(links)
        rows = np.empty((max(8, 2 * len(links)), CHART_DIMENSION))
        for k, y_j in enumerate(links.values()):
            rows[k] = y_j
        self._neighbour_rows.append(rows)
        if cid == len(self._counts):
            self._counts = np.concatenate([self._counts, np.zeros(len(self._counts))])
            self._counts_address = self._counts.ctypes.data
            self._all_ids = np.arange(len(self._counts), dtype=np.intp)
            self._cdf = np.empty(len(self._counts))
            self._cdf_address = self._cdf.ctypes.data
        return cid

    def origin(self, cid: int) -> np.ndarray:
        return self._origins[cid]

    def origins(self) -> np.ndarray:
        """(n, 9) every chart's origin, row ``cid`` chart ``cid``'s (a read-only view)."""
        rows = self._origin_rows[: len(self)]
        rows.flags.writeable = False
        return rows

    def basis(self, cid: int) -> np.ndarray:
        return self._bases[cid]

    def whiten(self, cid: int, z: np.ndarray) -> np.ndarray:
        """Chart coordinates y (3,) with ||Phi y||_M = |z| for ``z`` (3,): y = L^-T z, G = L L^T."""
        return self._whiteners[cid] @ z

    def coordinates(self, cid: int, x: np.ndarray) -> np.ndarray:
        """y (3,) of ambient ``x`` (9,) in chart ``cid``."""
        return self._projectors[cid] @ (x - self._origins[cid])

    def neighbour_ids(self, cid: int) -> tuple[int, ...]:
        return tuple(self._neighbours[cid])

    def _neighbour_arrays(self, cid: int) -> tuple[tuple[int, ...], np.ndarray, np.ndarray, np.ndarray]:
        """Chart ``cid``'s neighbour ids, their y_j (k, 3) and half-spaces, cached until a neighbour is added."""
        cached = self._neighbour_cache.get(cid)
        if cached is None:
            ids = tuple(self._neighbours[cid])
            ys = self._neighbour_rows[cid][: len(ids)]
            cached = self._neighbour_cache[cid] = (ids, ys, *_half_spaces(ys, self._grams[cid]))
        return cached

    def membership(self, cid: int, x: np.ndarray) -> Membership:
        """``membership`` of ``x`` (9,) in chart ``cid``, from the cached projector and half-spaces."""
        ids, _, gy, bound = self._neighbour_arrays(cid)
        y, reach, within_radius, within_epsilon = _criteria(
            self._origins[cid], self._bases[cid], self._projectors[cid], self.radius, self.epsilon,
            np.asarray(x, dtype=float), self.metric)
        return Membership(y=y, reach=reach, within_radius=within_radius, within_epsilon=within_epsilon,
                          violated=_violated_of(ids, gy, bound, y))

    def contains(self, cid: int, x: np.ndarray) -> bool:
        """Both criteria and all half-spaces of chart ``cid`` hold at ``x`` (``membership(cid, x).inside``).

        The planner asks this of most charts it files a node in: the tests
        stop at the first that fails.
        """
        y, _, _, valid = _criteria(self._origins[cid], self._bases[cid], self._projectors[cid], self.radius,
                                   self.epsilon, np.asarray(x, dtype=float), self.metric, lazy=True)
        if not valid:
            return False
        ids, _, gy, bound = self._neighbour_arrays(cid)
        return not ids or not bool((2.0 * (gy @ y) > bound).any())

    def assign(self, cid: int, x: np.ndarray) -> int | None:
        """Algorithm 1's chart bookkeeping for a new manifold point ``x`` reached from chart ``cid``.

        Returns the chart covering ``x``: ``cid`` when it lies inside its
        half-spaces and criteria, else a violated neighbour that covers it.
        None means no chart covers ``x`` and the caller should open one there.
        """
        x = np.asarray(x, dtype=float)
        y, _, _, valid = _criteria(self._origins[cid], self._bases[cid], self._projectors[cid], self.radius,
                                   self.epsilon, x, self.metric, lazy=True)
        ids, _, gy, bound = self._neighbour_arrays(cid)
        violated = _violated_of(ids, gy, bound, y)  # ``membership(cid, x)``'s, without building it
        if not violated:
            return cid if valid else None
        for j in violated:
            if self.contains(j, x):
                return j
        return None

    def chart(self, cid: int) -> Chart:
        links = self._neighbours[cid]
        ids = tuple(sorted(links))
        ys = np.array([links[j] for j in ids]).reshape(len(ids), CHART_DIMENSION)
        return Chart(
            chart_id=cid,
            origin=self._origins[cid].copy(),
            basis=self._bases[cid].copy(),
            radius=self.radius,
            epsilon=self.epsilon,
            neighbour_ids=ids,
            neighbour_y=ys,
        )

    def charts(self) -> tuple[Chart, ...]:
        return tuple(self.chart(i) for i in range(len(self)))

    def choose(self, rng: np.random.Generator, among: Sequence[int] | np.ndarray | None = None) -> int:
        """Pick a chart with the paper's p_i proportional to (max N - N_i)^2 and count it.

        ``among``: only these chart ids compete (a two-tree planner samples
        each tree's own charts); None: all of them.
        """
        ids = self._all_ids[: len(self)] if among is None else np.asarray(among, dtype=np.intp)
        lib, n = self._choice, len(ids)
        if lib is not None and n and ids.strides == (8,):  # contiguous 64-bit ids
            # The same cdf as below (see ``_CHOOSE_SOURCE``), the same draw on it.
            if lib.crhil_chart_cdf(self._counts_address, native.address(ids), n, self._cdf_address):
                k = lib.crhil_chart_pick(self._cdf_address, n, rng.random())
            else:
                k = int(rng.integers(n))
            cid = int(ids[k])
            self._counts[cid] += 1.0
            return cid
        counts = self._counts[ids]
        # ``(counts.max() - counts) ** 2`` and ``weights.sum()``: the same ufuncs
        # (power 2 is a square, the sum the same pairwise add), without the
        # methods' Python wrappers (this runs a few times per sample).
        weights = np.maximum.reduce(counts) - counts
        weights *= weights
        total = np.add.reduce(weights)
        # All counts equal gives all-zero weights: the paper's rule is then
        # undefined, and uniform is its limit.
        if total <= 0.0:
            k = int(rng.integers(len(counts)))
        else:
            # rng.choice(len(counts), p=weights / total) without its checks of
            # p (most of its cost): the same cdf and the same one uniform
            # draw, so the same chart and the same stream afterwards.
            cdf = (weights / total).cumsum()
            cdf /= cdf[-1]
            k = int(cdf.searchsorted(rng.random(), side="right"))
        cid = int(ids[k])
        self._counts[cid] += 1.0
        return cid
