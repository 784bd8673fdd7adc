"""Branches of the equilibrium manifold F(lambda, tau) = 0: their tangent, which exist at one tau, following one.

At fixed tau the statics can have several solutions lambda (a contact
branch and a free one, the Euler column's two ways); each is a branch of
the 3-manifold F = 0 over tau. Where F_lambda is invertible a branch is
the graph lambda(tau) with slope -F_lambda^-1 F_tau (implicit function
theorem); where it is singular the branch folds back in tau or meets
another. A rod moved quasi-statically stays on its branch until it folds
or stops being a minimum of the energy, then snaps to another equilibrium
at the same tau. The planner's edges, the emulated plant, the estimator
and the executor all ask these three questions; they are answered here.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from crhil.model.stability import Verdict
from crhil.model.statics import (
    DEFAULT_MAX_HALVINGS,
    DEFAULT_MAX_ITERATIONS,
    RCOND_MIN,
    Equilibrium,
    StaticsModel,
)

_EYE3 = np.eye(3)
_UNIT_METRIC = np.ones(9)

# Two solves closer than this in lambda [N m, N] found the same equilibrium.
DISTINCT_ATOL = 1e-6

CheckFn = Callable[[StaticsModel, Equilibrium], Verdict]


def tangent(f_lam: np.ndarray, f_tau: np.ndarray) -> np.ndarray:
    """d lambda / d tau along the branch, (6, 3): -F_lambda^-1 F_tau.

    Differentiating F(lambda(tau), tau) = 0 gives F_lambda dlambda + F_tau
    dtau = 0. Raises ``numpy.linalg.LinAlgError`` where F_lambda is exactly
    singular (a fold or a bifurcation).
    """
    return -np.linalg.solve(f_lam, f_tau)


def basis(d_lambda_d_tau: np.ndarray) -> np.ndarray:
    """The chart basis Phi = [d lambda / d tau; I], (9, 3): the tangent space of F = 0 at a point."""
    return np.vstack([d_lambda_d_tau, _EYE3])


def tangent_at(model: StaticsModel, lam: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``tangent`` (6, 3) at (lambda, tau), from the exact Jacobians."""
    _, f_lam, f_tau = model.residual_jacobian(lam, tau)
    return tangent(f_lam, f_tau)


def turned_seeds(lam: np.ndarray, count: int) -> list[np.ndarray]:
    """``lam`` (6,) turned about the rod's axis by ``count`` angles from 30 degrees to a full turn.

    Near zero tension an axisymmetric field leaves the deflection's azimuth
    nearly free, so Newton from one lambda may land on a shape through a
    solid while the same shape turned is a usable equilibrium; these seeds
    find it.
    """
    seeds = []
    for angle in np.linspace(np.pi / 6.0, 2.0 * np.pi, count, endpoint=False):
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        seeds.append(np.concatenate([rot @ lam[:3], rot @ lam[3:]]))
    return seeds


def equilibria_at(
    model: StaticsModel,
    tau: np.ndarray,
    seeds: Iterable[np.ndarray | None],
    check: CheckFn,
    *,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> dict[int, Equilibrium]:
    """The distinct equilibria at ``tau`` that ``check`` accepts, found by Newton from each seed.

    Parameters
    ----------
    tau
        (3,) [N, N, m].
    seeds
        (6,) lambdas [N m, N] to start from; None starts from Lambda(0) = 0,
        the free-space solution.
    check
        The usable set (a ``Check``): a saddle or a shape through a solid is
        no place a rod rests, however well it fits.

    Returns
    -------
    dict[int, Equilibrium]
        By the index of the seed that found it, in seed order; a solve
        within ``DISTINCT_ATOL`` of one already kept is the same
        equilibrium and is dropped (the first seed to reach it keeps it).
    """
    found: dict[int, Equilibrium] = {}
    for k, seed in enumerate(seeds):
        eq = model.solve(tau, seed, max_iterations=max_iterations)
        if any(np.allclose(eq.lam, other.lam, rtol=0.0, atol=DISTINCT_ATOL) for other in found.values()):
            continue
        if check(model, eq).ok:
            found[k] = eq
    return found


class Outcome(enum.Enum):
    """How a continuation ended."""

    REACHED = "reached"
    # F_lambda singular, sign(det F_lambda) changed, or the corrector kept
    # jumping off: the branch turns back in tau or meets another.
    FOLD = "fold"
    # The check refused a converged, full-rank point: no longer a minimum.
    STABILITY_LOST = "stability lost"
    # The backbone entered a solid, or its sweep could not be proved clear.
    COLLISION = "collision"
    # Newton found no equilibrium near the prediction, or the segment ended
    # on another branch than the one it was to reach.
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class Point:
    """A (lambda, tau) to follow from that need not be a solved equilibrium.

    ``lam`` (6,) [N m, N] or None (Lambda(0) = 0); ``tau`` (3,) [N, N, m];
    ``lambda0`` (6,) [N m, N], needed only by ``FollowSettings.max_lambda0_jump``.
    """

    lam: Any
    tau: np.ndarray
    lambda0: np.ndarray | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class FollowSettings:
    """How a branch is followed along a tau segment.

    Attributes
    ----------
    step
        Largest predicted ||Delta x||_M of one step (``metric`` of ``follow``).
    steps
        A fixed number of equal steps instead (``step`` unused).
    max_halvings
        Times a failing step may be halved before the continuation ends.
    between_halvings
        Further halvings, down to 2^-between_halvings of the full step, for a
        step refused only by ``follow``'s ``between`` test (a swept backbone
        near a solid: there the clearance, not the manifold, sets the step).
    secant
        Predict from the last two points once there are two; else every
        step follows ``slope``.
    max_correction
        A corrector move ||lambda - guess||_M above this fraction of the
        predicted step is a branch jump (the predictor's error is second
        order in the step on one branch, O(1) across branches).
    max_lambda0_jump
        A step whose Lambda(0) moved more than this [N m, N] is a branch
        jump (Lambda(0) is zero in free space; only contact moves it).
    keep_det_sign
        End where sign(det F_lambda) changes: between two minima an odd
        change of the Morse index flips it.
    max_iterations, quasi_newton, newton_halvings, reuse_jacobian
        The corrector's Newton (``StaticsModel.solve``); ``reuse_jacobian``
        starts it from the previous point's F_lambda.
    match_tolerance
        Largest ||lambda_end - lam_to||_M when the segment must arrive at a
        known equilibrium.
    exact_end
        Solve the last point at ``tau_to`` itself; False: at
        tau_from + 1 (tau_to - tau_from) like every other point, which can
        differ in the last bit (the planner's edges and the plant's
        subdivisions are written that way, and the shipped plans with them).
    with_shape
        Each solve also integrates its converged backbone in the same
        compiled call (``StaticsModel.solve``'s ``with_shape``): for a
        ``point`` that reads every accepted point's backbone and poses.
    """

    step: float = 4.0
    steps: int | None = None
    max_halvings: int = 0
    between_halvings: int = 0
    secant: bool = True
    max_correction: float | None = None
    max_lambda0_jump: float | None = None
    keep_det_sign: bool = False
    max_iterations: int = DEFAULT_MAX_ITERATIONS
    quasi_newton: bool = True
    newton_halvings: int = DEFAULT_MAX_HALVINGS
    reuse_jacobian: bool = False
    match_tolerance: float = 1e-4
    exact_end: bool = True
    with_shape: bool = False


# One warm-started solve per call: a quasi-static rod moved by a small tau step
# (no secant: a ``Point`` may start from lambda None).
ONE_STEP = FollowSettings(steps=1, secant=False)

ARRIVED_ELSEWHERE = "arrived on another branch"


@dataclass(frozen=True, slots=True)
class Followed:
    """The outcome of ``follow``.

    Attributes
    ----------
    states
        The accepted points after the start, the last at ``tau_to`` when
        ``outcome`` is REACHED (``Equilibrium``, or what ``point`` made).
    outcome
        How it ended.
    reason
        Why it ended short ("" when reached).
    solves
        Newton solves spent.
    last
        The last solve, accepted or refused (None if none was made).
    """

    states: tuple[Any, ...]
    outcome: Outcome
    reason: str
    solves: int
    last: Equilibrium | None


def _norm(weights: np.ndarray, v: np.ndarray) -> float:
    return math.sqrt((v * weights).dot(v))  # ndarray.dot: np.dot's arithmetic without its dispatch


def follow(
    model: StaticsModel,
    start: Any,
    tau_to: np.ndarray,
    check: CheckFn | None = None,
    *,
    settings: FollowSettings = ONE_STEP,
    slope: np.ndarray | None = None,
    metric: np.ndarray | None = None,
    lam_to: np.ndarray | None = None,
    point: Callable[[Equilibrium], Any] | None = None,
    between: Callable[[Any, Any], str] | None = None,
) -> Followed:
    """Follow the branch through ``start`` along the straight segment to ``tau_to``.

    Predictor-corrector continuation: tau moves on the segment, lambda is
    predicted (``slope``, then the secant) and corrected by Newton at fixed
    tau. A step that does not converge or jumps branches is halved (up to
    ``settings.max_halvings``); a fold, a collision or a refused ``check``
    ends the segment at once.

    Parameters
    ----------
    start
        Anything with ``lam`` and ``tau`` (an ``Equilibrium``, a planner
        state, a ``Point``); also ``det_sign``, ``jacobian_lambda`` and
        ``lambda0`` when the settings use them.
    tau_to
        (3,) [N, N, m], within the robot's limits.
    check
        The usable set; None asks convergence (and the settings' jump tests)
        only: a rod that is judged where it ends.
    slope
        (6,) predicted lambda change over the whole segment (the tangent
        times tau_to - tau_from); None: each step starts at the last lambda.
    metric
        (9,) diagonal of M for steps and corrections; None: unit.
    lam_to
        (6,) the segment must end at this known, already checked lambda.
    point
        Makes the kept point from a solve that stayed on its branch.
    between
        ``between(previous, point)``: "" when the motion between them is
        fine, else why not (refusals take ``between_halvings``).
    """
    tau_to = np.asarray(tau_to, dtype=float)
    dtau = tau_to - start.tau
    weights = _UNIT_METRIC if metric is None else metric
    w_lam, w_tau = weights[:6], weights[6:]
    if slope is not None:
        slope = np.asarray(slope, dtype=float)
    if settings.steps is not None:
        n = settings.steps
    else:
        lam_part = 0.0 if slope is None else _norm(w_lam, slope) ** 2
        n = max(1, math.ceil(math.sqrt(lam_part + _norm(w_tau, dtau) ** 2) / settings.step))
    base_h = 1.0 / n
    states: list[Any] = []
    prev = start
    prev_s = 0.0
    secant: np.ndarray | None = None  # d lambda / d s from the last two states
    solves = 0
    h = base_h
    halvings = 0
    # ``between``'s own halvings never take a step below this: near a solid
    # the allowed step shrinks with the clearance, and a segment that creeps
    # towards contact must end, not halve for ever.
    between_floor = 1.5 * base_h / 2.0 ** settings.between_halvings
    halved_between = False  # a step since the last accepted one was halved for ``between``
    eq: Equilibrium | None = None
    # The settings read at every step, once.
    max_iterations, quasi_newton = settings.max_iterations, settings.quasi_newton
    newton_halvings, reuse_jacobian = settings.newton_halvings, settings.reuse_jacobian
    max_correction, keep_det_sign = settings.max_correction, settings.keep_det_sign
    exact_end, start_tau, with_shape = settings.exact_end, start.tau, settings.with_shape
    start_det_sign = start.det_sign if keep_det_sign else None

    def ended(reason: str, outcome: Outcome) -> Followed:
        return Followed(tuple(states), outcome, reason, solves, eq)
    while prev_s < 1.0 - 1e-12:
        s = min(1.0, prev_s + h)
        rate = slope if secant is None else secant
        prev_lam = prev.lam
        guess = prev_lam if rate is None else prev_lam + (s - prev_s) * rate
        tau = tau_to if s == 1.0 and exact_end else start_tau + s * dtau
        eq = model.solve(tau, guess, max_iterations=max_iterations,
                         quasi_newton=quasi_newton, max_halvings=newton_halvings,
                         jacobian_guess=prev.jacobian_lambda if reuse_jacobian else None, with_shape=with_shape)
        solves += 1
        reason = ""
        retry_between = False
        block = eq.block  # ``Equilibrium``'s fields, read here without its properties (statics.NEWTON_OUT)
        if block[73] != 0.0:  # not eq.converged
            reason, outcome = f"no convergence ({eq.status})", Outcome.LOST
        elif check is not None and block[66] <= 0.0:  # eq.clearance_m
            return ended("collision", Outcome.COLLISION)
        elif check is not None and not block[69] > RCOND_MIN:  # converged, so: not eq.rank_stable
            return ended("rank-deficient F_lambda", Outcome.FOLD)
        elif keep_det_sign and float(block[70]) != start_det_sign:  # eq.det_sign
            return ended("det F_lambda changed sign", Outcome.FOLD)
        else:
            lam = eq.lam
            if max_correction is not None:
                predicted = math.sqrt(_norm(w_lam, guess - prev_lam) ** 2 + _norm(w_tau, tau - prev.tau) ** 2)
                jumped = _norm(w_lam, lam - guess) > max_correction * max(predicted, 1e-9)
            else:
                jumped = (settings.max_lambda0_jump is not None
                          and float(np.linalg.norm(eq.lambda0 - prev.lambda0)) > settings.max_lambda0_jump)
            if jumped:
                reason, outcome = "branch jump", Outcome.FOLD
            else:
                # The point is made only for a step that stayed on its branch.
                state = eq if point is None else point(eq)
                refused = "" if between is None else between(prev, state)
                if refused:
                    reason, outcome, retry_between = refused, Outcome.COLLISION, True
                elif lam_to is not None and s == 1.0:
                    # The last step onto a known node: off the node it fails
                    # whatever the check would say; on it, the point is that
                    # node, whose check passed when it was accepted.
                    if _norm(w_lam, lam - lam_to) > settings.match_tolerance:
                        return ended(ARRIVED_ELSEWHERE, Outcome.LOST)
                elif check is not None:
                    # Last: the dearest test, run only on a point that passed the rest.
                    verdict = check(model, eq)
                    if not verdict.ok:
                        return ended(verdict.reason, Outcome.STABILITY_LOST)
        if reason:
            # ``between``'s own halvings, down to the floor; a step that passed
            # only after them is followed by one twice its size (below).
            if retry_between and h > between_floor:
                halved_between = True
            elif halvings >= settings.max_halvings:
                return ended(reason, outcome)
            else:
                halvings += 1
            h *= 0.5
            continue
        if settings.secant and s > prev_s:
            secant = (lam - prev_lam) / (s - prev_s)
        states.append(state)
        prev, prev_s = state, s
        if halved_between:
            # Near a solid the clearance sets the step: the next one starts
            # at twice this one, not at the full step that just failed.
            h = min(base_h, 2.0 * h)
            halved_between = False
        else:
            h = base_h
    return Followed(tuple(states), Outcome.REACHED, "", solves, eq)


def nearest(found: Sequence[Equilibrium], lam: np.ndarray) -> Equilibrium | None:
    """The equilibrium of ``found`` whose lambda is nearest ``lam`` (the first on a tie), or None."""
    best: tuple[float, Equilibrium] | None = None
    for eq in found:
        d = float(np.linalg.norm(eq.lam - lam))
        if best is None or d < best[0]:
            best = (d, eq)
    return None if best is None else best[1]


__all__ = [
    "ARRIVED_ELSEWHERE", "DISTINCT_ATOL", "ONE_STEP", "FollowSettings", "Followed", "Outcome", "Point",
    "basis", "equilibria_at", "follow", "nearest", "tangent", "tangent_at", "turned_seeds",
]
