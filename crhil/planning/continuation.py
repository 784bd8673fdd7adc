"""Edges as predictor-corrector continuation on F(lambda, tau) = 0.

An edge from a parent equilibrium to a target actuation is valid when every
configuration along it is a converged, stable, collision-free equilibrium
reached from the previous one by a small step: tau moves on the segment,
lambda is predicted (chord or secant) and corrected by Newton at fixed tau.
The checks between consecutive configurations k-1 and k:

- Newton converged, F_lambda has full rank, clearance > 0, and the
  settings' ``check`` passes: in energy mode the configuration is a
  minimum of the energy (Morse index 0);
- in energy mode, and optionally (``keep_det_sign``) in rank mode,
  sign(det F_lambda) is unchanged. Between two minima the index can only
  have changed in between if an eigenvalue of the energy's Hessian
  crossed zero, which makes F_lambda singular there; an odd change flips
  det F_lambda (scenario 1's saddle start has det < 0, its minimum goal
  det > 0), so this rejects the edges whose index changes between checked
  points by one. An even change in one step (two eigenvalues dipping below
  zero and back between samples) is not seen; the step bounds how far a
  point can move between checks. In rank mode the
  paper's stable set only asks rank F_lambda = 6 at each configuration,
  and a branch that passes a symmetry-breaking bifurcation (det F_lambda
  crosses zero while the branch stays smooth) satisfies that at every
  sample. Scenario 1's start has det F_lambda < 0 and its goal det > 0,
  so the strict reading (no singular point anywhere between samples)
  admits no path there; rank mode follows the paper unless asked. A fold, where the
  branch turns back in tau, is caught by the corrector check below
  whatever this flag says;
- the corrector moved lambda by at most ``max_correction`` times the
  predicted step (in M): a larger correction means Newton left the branch
  it was following;
- the backbone swept between the two samples stays clear of every solid.
  Points are paired by arc length from the base (a longer rod's extra
  piece pairs with the shorter rod's tip) and each pair moves on a
  straight line: a point moving delta between two points at clearances
  c1, c2 stays at least (c1 + c2 - delta) / 2 outside a convex solid, so
  delta < c1 + c2 at every pair proves the swept backbone collision-free.
  Pairing by arc length rather than by node index matters: a length change
  slides nodes along the backbone by up to the change, while the curve
  near a contact barely moves. The tip alone bounds nothing: in scenario 1
  it swings 5 mm while the node next to the ball moves 1 mm.

A step that fails a check other than collision or a fold is halved, up to
``max_halvings`` times, before the edge is declared invalid. The step size
is set in the metric M: ``step`` bounds ||Delta x||_M of each predicted
step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from crhil.model import Check, Equilibrium, StabilityMode, StaticsModel, World
from crhil.planning.atlas import Metric


@dataclass(frozen=True, slots=True)
class State:
    """An equilibrium as the planner keeps it.

    Attributes
    ----------
    lam
        (6,) [N m, N].
    tau
        (3,) [N, N, m].
    tip_position_m
        (3,) [m].
    clearance_m
        Least distance from the backbone to a solid [m].
    det_sign
        Sign of det F_lambda (constant on a branch).
    positions_m
        (N+1, 3) [m] backbone nodes, evenly spaced in arc length.
    """

    lam: np.ndarray
    tau: np.ndarray
    tip_position_m: np.ndarray
    clearance_m: float
    det_sign: float
    positions_m: np.ndarray
    # The longest distance between consecutive backbone nodes [m]: the
    # swept test's quick accept needs it of both rods, and a tree node is
    # the first rod of every edge leaving it.
    chord_m: float = field(init=False, repr=False, compare=False)
    _x: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "chord_m", _longest_chord_m(self.positions_m))
        x = np.concatenate([self.lam, self.tau])
        x.flags.writeable = False  # one array for every reader (the planner reads it dozens of times)
        object.__setattr__(self, "_x", x)

    @property
    def x(self) -> np.ndarray:
        """(9,) (lambda, tau), read-only."""
        return self._x

    @classmethod
    def of(cls, eq: Equilibrium, model: StaticsModel) -> State:
        positions = model.shape(eq.lam, eq.tau).positions_m
        return cls(eq.lam, eq.tau, eq.tip_position_m, eq.clearance_m, eq.det_sign, positions)


@lru_cache(maxsize=32)
def _solids(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The world's solid cores as arrays: segment starts (k, 3) [m], segments (k, 3) [m],
    |segment|^2 with 1 for a sphere (k,), radii (k,) [m]."""
    starts = np.array([ob.start_m for ob in world.obstacles], dtype=float).reshape(-1, 3)
    segs = np.array([ob.end_m for ob in world.obstacles], dtype=float).reshape(-1, 3) - starts
    radii = np.array([ob.radius_m for ob in world.obstacles], dtype=float)
    denom = np.einsum("ij,ij->i", segs, segs)
    # A sphere is a segment of length zero: its closest point is its start
    # (any positive divisor gives t = 0 there).
    return starts, segs, np.where(denom > 0.0, denom, 1.0), radii


def point_clearances(model: StaticsModel, positions_m: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 3) [m] to the nearest solid core, (n,) [m] (+inf: no obstacles)."""
    if not model.world.obstacles:
        return np.full(positions_m.shape[0], np.inf)
    starts, segs, safe, radii = _solids(model.world)
    rel = positions_m[:, None, :] - starts  # (n, k, 3)
    t = np.clip(np.einsum("nkj,kj->nk", rel, segs) / safe, 0.0, 1.0)
    gap = rel - t[:, :, None] * segs
    d = np.sqrt(np.einsum("nkj,nkj->nk", gap, gap)) - radii
    return d.min(axis=1)  # type: ignore[no-any-return]


def _resample(positions_m: np.ndarray, length_m: float, s_m: np.ndarray) -> np.ndarray:
    """Backbone points at arc lengths ``s_m`` (clamped to the tip), by linear interpolation."""
    n = positions_m.shape[0] - 1
    u = np.clip(s_m / length_m, 0.0, 1.0) * n
    i = np.minimum(u.astype(int), n - 1)
    w = (u - i)[:, None]
    return positions_m[i] * (1.0 - w) + positions_m[i + 1] * w


@lru_cache(maxsize=8)
def _pairing(n: int) -> tuple[np.ndarray, np.ndarray]:
    """For rods of n + 1 nodes: the unit node grid (n + 1,) and each rod's row offset in a stack of both, (2, 1)."""
    return np.linspace(0.0, 1.0, n + 1), np.array([[0], [n + 1]])


def swept_clear(model: StaticsModel, a: State, b: State) -> bool:
    """True when the straight-line sweep from backbone ``a`` to ``b`` provably misses every solid."""
    if not model.world.obstacles:
        return True
    la, lb = float(a.tau[2]), float(b.tau[2])
    n = a.positions_m.shape[0] - 1
    grid, offset = _pairing(n)
    # Both rods' node arc lengths: each pair once (order does not matter),
    # both rods resampled there in one pass (``_resample``'s arithmetic on
    # a (2, m) array: the same numbers).
    s = np.concatenate((grid * la, grid * lb))
    u = np.clip(s / np.array([[la], [lb]]), 0.0, 1.0) * n
    i = np.minimum(u.astype(int), n - 1)
    w = (u - i)[:, :, None]
    stacked = np.concatenate((a.positions_m, b.positions_m))
    rows = i + offset
    p = stacked[rows] * (1.0 - w) + stacked[rows + 1] * w  # (2, m, 3)
    d = p[1] - p[0]
    moved = np.sqrt(np.einsum("ij,ij->i", d, d))
    # Quick accept, the same verdict: a resampled point lies within half a
    # chord of a node, the distance to a solid is 1-Lipschitz, and the
    # state's clearance is the least over its nodes; far from every solid
    # that bound alone proves the sweep clear.
    if np.max(moved) < (a.clearance_m - 0.5 * a.chord_m + b.clearance_m - 0.5 * b.chord_m):
        return True
    clear = point_clearances(model, p.reshape(-1, 3))  # one call for both rods
    m = len(s)
    return bool(np.all(moved < clear[:m] + clear[m:]))


def _longest_chord_m(positions_m: np.ndarray) -> float:
    """The longest distance between consecutive backbone nodes [m]."""
    d = positions_m[1:] - positions_m[:-1]
    return math.sqrt(np.max(np.einsum("ij,ij->i", d, d)))


_SWEPT = "backbone moved farther than its clearance allows"


@dataclass(frozen=True, slots=True, kw_only=True)
class ContinuationSettings:
    """How finely edges are checked.

    Attributes
    ----------
    step
        Largest predicted ||Delta x||_M of one continuation step.
    max_correction
        Largest corrector move, as a fraction of the predicted step, before
        the step counts as a branch jump and is halved. The predictor's
        error is second order in the step except where a tension crosses
        zero (tendons switch, so the tangent has a kink and the error is
        first order, measured up to 0.65 of the step); a jump to another
        branch moves lambda by O(1) whatever the step.
    max_halvings
        Times a failing step may be halved.
    sweep_halvings
        Further halvings for a step whose only fault is the swept backbone
        moving farther than its clearance proves safe, down to a step of
        2^-sweep_halvings of the edge's full step: near a solid the
        clearance, not the manifold, sets the step, and a shorter step of a
        collision-free motion passes (0: the paper's planner's budget).
    max_iterations
        Newton iterations per solve. A warm start from the predictor
        converges in 2-4; a solve that needs more is better retried at half
        the step (a failing solve at 12 iterations costs 10 ms).
    newton_halvings
        Times the corrector halves a Newton step that does not reduce the
        residual (damping) before it gives up. A corrector that needs
        damping has left its Newton basin, where the continuation's own
        halving of the step is the remedy. With the solver's default of 10, the
        damped solves that failed anyway (one in six on scenario 1) took
        half of its Jacobian evaluations, about 22 each; undamped, a
        failing solve stops at its first step that does not descend.
    match_tolerance
        Largest ||lambda_end - lambda_target||_M when the edge must arrive
        at a known equilibrium.
    keep_det_sign
        Reject an edge on which sign(det F_lambda) changes (energy mode
        always does).
    check
        The validity check of every configuration (energy or rank stability).
    """

    step: float = 4.0
    max_correction: float = 1.0
    max_halvings: int = 3
    sweep_halvings: int = 0
    max_iterations: int = 6
    newton_halvings: int = 0
    match_tolerance: float = 1e-4
    keep_det_sign: bool = False
    check: Check = Check(StabilityMode.ENERGY, explain=False)

    @property
    def det_sign_fixed(self) -> bool:
        """Whether an edge must keep sign(det F_lambda)."""
        return self.keep_det_sign or self.check.mode is StabilityMode.ENERGY


@dataclass(frozen=True, slots=True)
class Edge:
    """The outcome of one continuation.

    Attributes
    ----------
    valid
        True when the whole edge passed.
    states
        The configurations after the parent, the last at the target (empty if invalid).
    cost_mm
        Tip path length [mm].
    solves
        Newton solves spent.
    reason
        Why it failed or was cut short ("" when complete).
    truncated
        True when a partial edge stopped short of the target.
    """

    valid: bool
    states: tuple[State, ...]
    cost_mm: float
    solves: int
    reason: str = ""
    truncated: bool = False

    @property
    def end(self) -> State:
        return self.states[-1]


def _lam_norm(metric: Metric, dlam: np.ndarray) -> float:
    return math.sqrt(np.dot(dlam * metric.diagonal[:6], dlam))


def continue_edge(
    model: StaticsModel,
    parent: State,
    tau_target: np.ndarray,
    slope: np.ndarray,
    metric: Metric,
    settings: ContinuationSettings,
    *,
    lam_target: np.ndarray | None = None,
    max_halvings: int | None = None,
    max_iterations: int | None = None,
    partial: bool = False,
) -> Edge:
    """Follow the branch through ``parent`` to ``tau_target``.

    Parameters
    ----------
    parent
        Start equilibrium.
    tau_target
        (3,) [N, N, m] end actuation, within limits.
    slope
        (6,) predicted lambda change over the whole edge (e.g. A (tau_t - tau_p)
        with A the top block of a chart basis, or lambda_t - lambda_p).
    lam_target
        (6,) when given, the edge must end at this lambda: a known node,
        one that passed ``settings.check`` (its check is not repeated at the
        edge's last point, which is that node).
    max_halvings, max_iterations
        Override ``settings`` (optional edges give up sooner).
    partial
        On a failure past the first step, return the valid part as a valid,
        shorter edge (``truncated``) instead of nothing: RRT's extend, which
        keeps the progress the solves already paid for.
    """
    tau_target = np.asarray(tau_target, dtype=float)
    dtau = tau_target - parent.tau
    dlam = np.asarray(slope, dtype=float)
    total = math.sqrt(_lam_norm(metric, dlam) ** 2 + metric.tau_norm(dtau) ** 2)
    n = max(1, math.ceil(total / settings.step))
    base_h = 1.0 / n
    states: list[State] = []
    prev = parent
    prev_s = 0.0
    secant: np.ndarray | None = None  # d lambda / d s from the last two states
    cost_m = 0.0
    solves = 0
    h = base_h
    halvings = 0
    # The swept test's own halvings never take a step below this: near a
    # solid the allowed step shrinks with the clearance, and an edge that
    # creeps towards contact must end, not halve for ever.
    sweep_floor = 1.5 * base_h / 2.0 ** settings.sweep_halvings
    swept = False  # a step since the last accepted one was halved for the sweep
    halvings_allowed = settings.max_halvings if max_halvings is None else max_halvings
    iterations = settings.max_iterations if max_iterations is None else max_iterations

    def fail(reason: str) -> Edge:
        if partial and states:
            return Edge(True, tuple(states), cost_m * 1e3, solves, reason, truncated=True)
        return Edge(False, (), 0.0, solves, reason)
    while prev_s < 1.0 - 1e-12:
        s = min(1.0, prev_s + h)
        rate = dlam if secant is None else secant
        guess = prev.lam + (s - prev_s) * rate
        tau = parent.tau + s * dtau
        # Plain Newton: the step budget (max_iterations) and the branch-jump
        # test are tuned for its quadratic convergence.
        eq = model.solve(tau, guess, max_iterations=iterations, quasi_newton=False,
                         max_halvings=settings.newton_halvings)
        solves += 1
        reason = ""
        if not eq.converged:
            reason = f"no convergence ({eq.status})"
        elif eq.clearance_m <= 0.0:
            return fail("collision")
        elif not eq.stable:
            return fail("rank-deficient F_lambda")
        elif settings.det_sign_fixed and eq.det_sign != parent.det_sign:
            return fail("det F_lambda changed sign")
        else:
            predicted = math.sqrt(_lam_norm(metric, guess - prev.lam) ** 2
                                  + metric.tau_norm(tau - prev.tau) ** 2)
            correction = _lam_norm(metric, eq.lam - guess)
            if correction > settings.max_correction * max(predicted, 1e-9):
                reason = "branch jump"
            else:
                # The shape only for a step that stayed on its branch.
                state = State(eq.lam, eq.tau, eq.tip_position_m, eq.clearance_m, eq.det_sign,
                              model.shape(eq.lam, eq.tau).positions_m)
                if not swept_clear(model, prev, state):
                    reason = _SWEPT
                elif lam_target is not None and s == 1.0:
                    # The last step of an edge onto a known node: off the
                    # node the edge fails whatever the check would say; on
                    # it, the point is that node (one converged solution at
                    # its tau, F_lambda of full rank, within
                    # ``match_tolerance``), whose check passed when it joined
                    # the tree.
                    if _lam_norm(metric, eq.lam - lam_target) > settings.match_tolerance:
                        return Edge(False, (), 0.0, solves, "arrived on another branch")
                else:
                    # Last: the dearest test, run only on a point that passed the rest.
                    verdict = settings.check(model, eq)
                    if not verdict.ok:
                        return fail(verdict.reason)
        if reason:
            # The sweep's own halvings, down to the floor; a step that passed
            # only after them is followed by one twice its size (below).
            if reason is _SWEPT and h > sweep_floor:
                swept = True
            elif halvings >= halvings_allowed:
                return fail(reason)
            else:
                halvings += 1
            h *= 0.5
            continue
        tip_move = eq.tip_position_m - prev.tip_position_m
        cost_m += math.sqrt(tip_move.dot(tip_move))  # np.linalg.norm's own arithmetic
        if s > prev_s:
            secant = (eq.lam - prev.lam) / (s - prev_s)
        states.append(state)
        prev, prev_s = state, s
        if swept:
            # Near a solid the clearance sets the step: the next one starts
            # at twice this one, not at the full step that just failed.
            h = min(base_h, 2.0 * h)
            swept = False
        else:
            h = base_h
    return Edge(True, tuple(states), cost_m * 1e3, solves)
