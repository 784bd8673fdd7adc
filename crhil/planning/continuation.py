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
- the backbone swept between the two samples stays clear of every solid:
  every pair of points at one arc length moves less than the sum of its
  clearances (:mod:`crhil.planning.sweep` says why that proves it).

A step that fails a check other than collision or a fold is halved, up to
``max_halvings`` times, before the edge is declared invalid. The step size
is set in the metric M: ``step`` bounds ||Delta x||_M of each predicted
step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from crhil.model import Check, Equilibrium, StabilityMode, StaticsModel
from crhil.planning import sweep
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
    jacobian_lambda
        (6, 6) F_lambda at this equilibrium (exact), or None: the first
        Newton step of a continuation step leaving it (see
        ``ContinuationSettings.reuse_jacobian``).
    """

    lam: np.ndarray
    tau: np.ndarray
    tip_position_m: np.ndarray
    clearance_m: float
    det_sign: float
    positions_m: np.ndarray
    jacobian_lambda: np.ndarray | None = field(default=None, repr=False, compare=False)
    # The backbone as the swept test reads it (its longest chord, and its
    # nodes' address for the C routine), made once: a tree node is the
    # first rod of every edge leaving it.
    backbone: sweep.Backbone = field(init=False, repr=False, compare=False)
    _x: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "backbone", sweep.Backbone(self.positions_m, float(self.tau[2]), self.clearance_m))
        x = np.concatenate([self.lam, self.tau])
        x.flags.writeable = False  # one array for every reader (the planner reads it dozens of times)
        object.__setattr__(self, "_x", x)

    @property
    def x(self) -> np.ndarray:
        """(9,) (lambda, tau), read-only."""
        return self._x

    @property
    def chord_m(self) -> float:
        """The longest distance between consecutive backbone nodes [m]."""
        return self.backbone.chord_m

    @classmethod
    def of(cls, eq: Equilibrium, model: StaticsModel) -> State:
        return cls(eq.lam, eq.tau, eq.tip_position_m, eq.clearance_m, eq.det_sign, model.backbone_m(eq),
                   eq.jacobian_lambda)


def swept_clear(model: StaticsModel, a: State, b: State) -> bool:
    """True when the straight-line sweep from backbone ``a`` to ``b`` provably misses every solid
    (:mod:`crhil.planning.sweep`)."""
    return sweep.swept_clear(model.world, a.backbone, b.backbone)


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
    reuse_jacobian
        The corrector's first Newton step uses the previous point's exact
        F_lambda instead of evaluating it at the predictor (a residual alone
        there: 16-21 us against 46 us with the Jacobian on scenario 2);
        every later step, and the point it accepts, has the exact Jacobian
        at its own iterate. A first step that does not reduce the residual
        is taken again with the exact Jacobian. Consecutive points are a
        step apart in M, so the reused Jacobian is close: a 300-node
        scenario 1 plan takes about 9 % less CPU time (scenario 2 the
        same), and the 20-seed suite's success is unchanged
        (plans/README.md).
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
    reuse_jacobian: bool = True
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
        # test are tuned for its quadratic convergence. Its first step may
        # take the previous point's exact F_lambda (``reuse_jacobian``).
        eq = model.solve(tau, guess, max_iterations=iterations, quasi_newton=False,
                         max_halvings=settings.newton_halvings,
                         jacobian_guess=prev.jacobian_lambda if settings.reuse_jacobian else None)
        solves += 1
        reason = ""
        if not eq.converged:
            reason = f"no convergence ({eq.status})"
        elif eq.clearance_m <= 0.0:
            return fail("collision")
        elif not eq.rank_stable:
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
                              model.backbone_m(eq), eq.jacobian_lambda)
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
