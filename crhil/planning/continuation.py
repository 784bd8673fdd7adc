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

from crhil.model import Check, Equilibrium, StabilityMode, StaticsModel, native
from crhil.model.branches import ARRIVED_ELSEWHERE, FollowSettings, Outcome, follow
from crhil.model.configuration import Configuration
from crhil.planning import edge_loop, sweep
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
        lam, tau = self.lam, self.tau
        if type(lam) is np.ndarray and type(tau) is np.ndarray and lam.shape == (6,) and tau.shape == (3,) \
                and lam.dtype == tau.dtype == np.float64:
            x = np.concatenate((lam, tau))  # ``Configuration.x`` without its conversions
        else:
            x = Configuration(lam, tau).x
        x.setflags(write=False)  # one array for every reader (the planner reads it dozens of times)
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
        # ``Equilibrium``'s lam, tip_position_m, clearance_m, det_sign and jacobian_lambda, read from
        # its block (statics.NEWTON_OUT) without the properties: this runs at every continuation point.
        block = eq.block
        return cls(block[0:6] - block[6:12], eq.tau, block[54:57], float(block[66]), float(block[70]),
                   model.backbone_m(eq), block[18:54].reshape(6, 6, order="F"))


_set = object.__setattr__


def _states_at(rows: np.ndarray, nodes: int) -> tuple[State, ...]:
    """The compiled continuation's points (rows of its block, ``edge_loop.follow_edge``) as ``State``\\ s:
    x, tip, F_lambda and the nodes are views of the block, set without ``__post_init__``'s copies and
    checks (the same values: x is (lambda, tau) already, the nodes C-ordered float64 at a known address)."""
    made = []
    new, backbone = State.__new__, sweep.Backbone.at
    address, size = native.address(rows) + 8 * edge_loop.ROW_NODES, 8 * rows.shape[1]
    x_at, nodes_at = edge_loop.ROW_X, edge_loop.ROW_NODES
    for row in rows:
        state = new(State)
        x = row[x_at:nodes_at]
        x.setflags(write=False)
        positions, clearance = row[nodes_at:].reshape(nodes, 3), float(row[66])
        _set(state, "lam", x[:6])
        _set(state, "tau", x[6:])
        _set(state, "tip_position_m", row[54:57])
        _set(state, "clearance_m", clearance)
        _set(state, "det_sign", float(row[70]))
        _set(state, "positions_m", positions)
        _set(state, "jacobian_lambda", row[18:54].reshape(6, 6, order="F"))
        _set(state, "backbone", backbone(positions, float(x[8]), clearance, address))
        _set(state, "_x", x)
        made.append(state)
        address += size
    return tuple(made)


def swept_clear(model: StaticsModel, a: State, b: State) -> bool:
    """True when the straight-line sweep from backbone ``a`` to ``b`` provably misses every solid
    (:mod:`crhil.planning.sweep`)."""
    return sweep.swept_clear(model.world, a.backbone, b.backbone)


_SWEPT = edge_loop.SWEPT_REASON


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
    _follow: dict[tuple[int | None, int | None], FollowSettings] = field(
        default_factory=dict, init=False, repr=False, compare=False, hash=False)

    @property
    def det_sign_fixed(self) -> bool:
        """Whether an edge must keep sign(det F_lambda)."""
        return self.keep_det_sign or self.check.mode is StabilityMode.ENERGY

    def follow_settings(self, max_halvings: int | None = None, max_iterations: int | None = None) -> FollowSettings:
        """These settings as ``crhil.model.branches.follow`` takes them, with the edge's overrides.

        Made once per override pair and kept: an edge is often one step, and
        building the settings would be a tenth of its Python overhead.
        """
        key = (max_halvings, max_iterations)
        made = self._follow.get(key)
        if made is None:
            made = self._follow[key] = FollowSettings(
                step=self.step,
                max_halvings=self.max_halvings if max_halvings is None else max_halvings,
                between_halvings=self.sweep_halvings,
                max_correction=self.max_correction,
                keep_det_sign=self.det_sign_fixed,
                # Plain Newton: the step budget (max_iterations) and the
                # branch-jump test are tuned for its quadratic convergence.
                # Its first step may take the previous point's exact
                # F_lambda (``reuse_jacobian``).
                max_iterations=self.max_iterations if max_iterations is None else max_iterations,
                quasi_newton=False,
                newton_halvings=self.newton_halvings,
                reuse_jacobian=self.reuse_jacobian,
                match_tolerance=self.match_tolerance,
                exact_end=False,
                # Every kept point's backbone is read (``State.of``) and its
                # poses by the Morse index: integrated in the solve's own call.
                with_shape=True,
            )
        return made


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


def _cost_mm(parent: State, states: tuple[State, ...]) -> float:
    """Tip path length [mm] from ``parent`` through ``states``."""
    cost_m = 0.0
    prev = parent
    for state in states:
        tip_move = state.tip_position_m - prev.tip_position_m
        cost_m += math.sqrt(tip_move.dot(tip_move))  # np.linalg.norm's own arithmetic
        prev = state
    return cost_m * 1e3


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
    """Follow the branch through ``parent`` to ``tau_target`` (``crhil.model.branches.follow``
    with the swept-backbone test between consecutive states).

    Where a C compiler is, the whole continuation is one compiled call
    (:mod:`crhil.planning.edge_loop`, the same edges to the bit); ``follow``
    is its twin, and decides wherever that loop is not sure.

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
    follow_settings = settings.follow_settings(max_halvings, max_iterations)
    compiled = edge_loop.follow_edge(model, parent, tau_target, settings.check, follow_settings, slope,
                                     metric.diagonal, lam_target)
    if compiled is not None:
        rows, count, outcome, reason, solves = compiled
        if outcome is Outcome.REACHED:
            states = _states_at(rows, model.layout.n_steps + 1)
            return Edge(True, states, _cost_mm(parent, states), solves)
        if partial and count and reason != ARRIVED_ELSEWHERE:
            states = _states_at(rows, model.layout.n_steps + 1)
            return Edge(True, states, _cost_mm(parent, states), solves, reason, truncated=True)
        return Edge(False, (), 0.0, solves, reason)

    def state_of(eq: Equilibrium) -> State:
        return State.of(eq, model)

    def swept(a: State, b: State) -> str:
        return "" if swept_clear(model, a, b) else _SWEPT

    done = follow(model, parent, tau_target, settings.check, settings=follow_settings, slope=slope,
                  metric=metric.diagonal, lam_to=lam_target, point=state_of, between=swept)
    if done.outcome is Outcome.REACHED:
        return Edge(True, done.states, _cost_mm(parent, done.states), done.solves)
    if partial and done.states and done.reason != ARRIVED_ELSEWHERE:
        return Edge(True, done.states, _cost_mm(parent, done.states), done.solves, done.reason, truncated=True)
    return Edge(False, (), 0.0, done.solves, done.reason)
