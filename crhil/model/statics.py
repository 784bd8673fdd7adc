"""The statics model of one robot in one world: solve, Jacobians, shapes.

``StaticsModel`` is a thin wrapper over the compiled CasADi functions: it
packs the frozen parameters once and turns raw arrays into result values.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np

from crhil.errors import LimitError
from crhil.model.compiled import STATUS_NAMES, Backend
from crhil.model.configuration import Configuration
from crhil.model.parameters import RobotParameters, World
from crhil.model.rod import N_CORE, Layout

_ZERO6 = np.zeros(6)

# RK4 steps. In contact the field boundary is a kink in the force; the
# steps that cross it are split at the crossing (rod._boundary_step), which
# keeps 4th order: 24 steps give <= 0.4 um at the tip on every waypoint of
# the shipped plans (64 uniform steps reached 2.5 um). Free space is smooth:
# 24 steps give <= 0.52 um over the whole actuation range (worst at the
# corner tau = (-70 N, 70 N, 100 mm), 15 x 15 x 7 grid; 28 gave 0.28 um,
# 20 gave 1.06 um). A tip wrench
# without obstacles keeps the 64 it had (not re-measured with fewer).
DEFAULT_STEPS = 24
DEFAULT_STEPS_FREE = 24
DEFAULT_STEPS_TIP_WRENCH = 64


def default_steps(world: World) -> int:
    """The RK4 step count that meets 1 um at the tip in ``world``."""
    if world.obstacles:
        return DEFAULT_STEPS
    if any(world.tip_wrench_world):
        return DEFAULT_STEPS_TIP_WRENCH
    return DEFAULT_STEPS_FREE
# Scaled residual (moments / l, forces) below which a solve has converged [N].
DEFAULT_TOLERANCE_N = 1e-9
DEFAULT_MAX_ITERATIONS = 30
DEFAULT_MAX_HALVINGS = 10
# Reciprocal condition number of the scaled F_lambda below which the
# equilibrium counts as rank deficient (marginally stable).
RCOND_MIN = 1e-9


@cache
def backend_for(layout: Layout) -> Backend:
    """One loaded backend per layout, shared by every model using it."""
    return Backend(layout)


@dataclass(frozen=True, slots=True)
class Equilibrium:
    """The result of solving the statics at fixed tau.

    Attributes
    ----------
    converged
        True when the scaled residual fell below the tolerance.
    status
        ``converged``, ``max_iterations``, ``singular``, ``stalled`` or ``non_finite``.
    lam
        (6,) [N m, N]: lambda = C u(0), the base internal wrench.
    lambda0
        (6,) [N m, N]: Lambda(0) = lambda + Lambda_ad(tau).
    tau
        (3,) [N, N, m].
    residual_n
        Scaled residual norm max(|F_m| / l, |F_n|) [N].
    iterations, evaluations, jacobian_evaluations
        Quasi-Newton steps taken, model evaluations spent, and how many of
        those computed the Jacobian (about five times dearer).
    tip_position_m
        (3,) [m], base frame.
    tip_rotation
        (3, 3) tip frame orientation.
    clearance_m
        Least (d - a) over backbone nodes and obstacles [m]; +1 with no obstacles.
    rcond
        Reciprocal 1-norm condition number of the scaled F_lambda.
    det_sign
        Sign of det F_lambda (informative: it flips where a branch folds).
    jacobian_lambda
        (6, 6) F_lambda at the solution.
    node_states
        (23, N+1) the shape's state at every node (``Backend.shape``), made by
        the same call as the solve when it was asked for (``solve(...,
        with_shape=True)``) and it converged collision-free; else None.
    """

    # The solver's output block (see compiled.NEWTON_OUT) and the actuation;
    # the attributes above are read from the block on access, which keeps a
    # solve's Python overhead to a few microseconds.
    block: np.ndarray
    tau: np.ndarray
    node_states: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def converged(self) -> bool:
        return self.block[73] == 0.0

    @property
    def status(self) -> str:
        return STATUS_NAMES[int(self.block[73])]

    @property
    def lambda0(self) -> np.ndarray:
        return self.block[0:6]

    @property
    def lam(self) -> np.ndarray:
        return self.block[0:6] - self.block[6:12]

    @property
    def residual_n(self) -> float:
        return float(self.block[68])

    @property
    def iterations(self) -> int:
        return int(self.block[67])

    @property
    def evaluations(self) -> int:
        return int(self.block[71] + self.block[72])

    @property
    def jacobian_evaluations(self) -> int:
        return int(self.block[71])

    @property
    def tip_position_m(self) -> np.ndarray:
        return self.block[54:57]

    @property
    def tip_rotation(self) -> np.ndarray:
        return self.block[57:66].reshape(3, 3, order="F")

    @property
    def clearance_m(self) -> float:
        return float(self.block[66])

    @property
    def rcond(self) -> float:
        return float(self.block[69])

    @property
    def det_sign(self) -> float:
        return float(self.block[70])

    @property
    def jacobian_lambda(self) -> np.ndarray:
        return self.block[18:54].reshape(6, 6, order="F")

    @property
    def collision_free(self) -> bool:
        return self.block[66] > 0.0

    @property
    def rank_stable(self) -> bool:
        """Converged with F_lambda of full rank: the paper's set A-bar, not stability.

        A saddle of the energy passes it; whether a rod can rest here is
        ``crhil.model.stability.Check``'s answer.
        """
        return self.block[73] == 0.0 and self.block[69] > RCOND_MIN

    @property
    def rank_valid(self) -> bool:
        """Rank-stable and collision-free: the paper's validity, which a saddle passes.

        Callers that decide whether an equilibrium is usable are handed a
        ``crhil.model.stability.Check`` instead.
        """
        return self.rank_stable and self.collision_free

    @property
    def x(self) -> np.ndarray:
        """The manifold point (lambda, tau), (9,) (``Configuration.x``)."""
        return Configuration(self.lam, self.tau).x


@dataclass(frozen=True, slots=True)
class Shape:
    """The backbone of one configuration at the N+1 integration nodes.

    Attributes
    ----------
    s_m
        (N+1,) [m] reference arc length.
    positions_m
        (N+1, 3) [m] backbone centreline.
    rotations
        (N+1, 3, 3) material frames.
    wrenches
        (N+1, 6) [N m, N] internal wrench Lambda(s), body frame.
    tendon_excursions_m
        (4,) [m] tendon path length minus l, tendons at 0/90/180/270 degrees.
    """

    s_m: np.ndarray
    positions_m: np.ndarray
    rotations: np.ndarray
    wrenches: np.ndarray
    tendon_excursions_m: np.ndarray


@dataclass(frozen=True, slots=True)
class Measurement:
    """What the rig's encoders see, predicted with exact Jacobians.

    Attributes
    ----------
    residual
        (6,) F(lambda, tau).
    jacobian
        (6, 9) [F_lambda F_tau].
    tendon_excursions_m
        (4,) [m] tendon path length minus l.
    excursion_jacobian
        (4, 9) d excursions / d(lambda, tau).
    tip_position_m
        (3,) [m].
    """

    residual: np.ndarray
    jacobian: np.ndarray
    tendon_excursions_m: np.ndarray
    excursion_jacobian: np.ndarray
    tip_position_m: np.ndarray


class StaticsModel:
    """The rod statics of ``robot`` in ``world`` (N RK4 steps; default by ``default_steps``)."""

    def __init__(
        self, robot: RobotParameters, world: World, *, n_steps: int | None = None,
        split_boundaries: bool = True,
    ) -> None:
        self.robot = robot
        self.world = world
        n_steps = default_steps(world) if n_steps is None else n_steps
        self.layout = Layout(n_steps, len(world.obstacles), tip_wrench=any(world.tip_wrench_world),
                             split_boundaries=split_boundaries)
        self._backend = backend_for(self.layout)
        self.params = self.pack(robot, world)
        self._t_max = robot.max_tension_n + 1e-12
        self._last_shape: tuple[np.ndarray | None, np.ndarray | None] = (None, None)

    @staticmethod
    def pack(robot: RobotParameters, world: World) -> np.ndarray:
        """The compiled functions' parameter vector P of ``robot`` in ``world``."""
        packed = [*robot.stiffness_diag, robot.tendon_offset_m, *world.tip_wrench_world]
        for obstacle in world.obstacles:
            packed.extend(obstacle.packed())
        return np.array(packed, dtype=float)

    @property
    def compiled(self) -> bool:
        return self._backend.compiled

    def check_tau(self, tau: np.ndarray) -> np.ndarray:
        """tau as a (3,) array, or LimitError if outside the robot's limits."""
        if type(tau) is np.ndarray and tau.dtype == np.float64 and tau.shape == (3,):
            tau = tau.copy()  # a copy: results keep it (``np.array``'s, without its conversions)
        else:
            tau = np.array(tau, dtype=float).reshape(-1)
        t1, t2, length = tau.tolist() if tau.shape == (3,) else (np.nan,) * 3
        t_max, robot = self._t_max, self.robot
        # Plain float comparisons: this sits on every solve's hot path.
        if not (-t_max <= t1 <= t_max and -t_max <= t2 <= t_max
                and robot.min_length_m - 1e-12 <= length <= robot.max_length_m + 1e-12):
            raise LimitError(robot.tau_violation(tau) or f"tau {tau.tolist()} is invalid")
        return tau

    def lambda_ad(self, tau: np.ndarray) -> np.ndarray:
        """Lambda_ad(tau), (6,) [N m, N]."""
        return self._backend.lambda_ad(np.asarray(tau, dtype=float), self.params)

    def solve(
        self,
        tau: np.ndarray,
        guess: np.ndarray | None = None,
        *,
        guess_is_lambda0: bool = False,
        tolerance_n: float = DEFAULT_TOLERANCE_N,
        max_iterations: int = DEFAULT_MAX_ITERATIONS,
        jacobian_guess: np.ndarray | None = None,
        quasi_newton: bool = True,
        max_halvings: int = DEFAULT_MAX_HALVINGS,
        with_shape: bool = False,
    ) -> Equilibrium:
        """Solve F(lambda, tau) = 0 for lambda by damped Newton (the paper's psi).

        Parameters
        ----------
        tau
            (3,) [N, N, m], within the robot's limits.
        guess
            (6,) initial lambda; None starts from Lambda(0) = 0, the exact
            free-space solution.
        guess_is_lambda0
            Interpret ``guess`` as Lambda(0) instead of lambda.
        jacobian_guess
            (6, 6) F_lambda near the guess (a neighbour's ``jacobian_lambda``):
            saves one Jacobian evaluation. The Jacobian of the result is
            always evaluated exactly at the solution.
        quasi_newton
            Broyden updates between exact Jacobians (cheaper per iteration,
            more iterations) instead of plain damped Newton.
        max_halvings
            Times a Newton step that does not reduce the residual is halved
            before the solve stops as ``stalled`` (0: undamped Newton).
        with_shape
            Also integrate the backbone of a converged result in the same
            compiled call (``Equilibrium.node_states``): for a caller that
            reads every solution's backbone (``backbone_m``), one call a point
            instead of two.
        """
        tau = self.check_tau(tau)
        if guess is None:
            start, guess_is_lambda0 = _ZERO6, True
        else:
            start = np.asarray(guess, dtype=float).reshape(6)
        # ``Backend.newton`` without its keywords (every solve passes here)
        out, states = self._backend._solve(start, guess_is_lambda0, tau, self.params, max_iterations, tolerance_n,
                                           max_halvings, jacobian_guess, quasi_newton, with_shape)
        return Equilibrium(out, tau, states)

    def residual_jacobian(self, lam: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F (6,), F_lambda (6, 6) and F_tau (6, 3) at (lambda, tau), exact (AD)."""
        res, f_lam, f_tau, _, _ = self._backend.fjt(
            np.asarray(lam, dtype=float), np.asarray(tau, dtype=float), self.params
        )
        return res, f_lam, f_tau

    def residual(self, lam: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """F(lambda, tau), (6,)."""
        return self.residual_jacobian(lam, tau)[0]

    def tangent_basis(self, lam: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """The paper's chart basis Phi = [-F_lambda^-1 F_tau; I], (9, 3) (``crhil.model.branches.basis``)."""
        from crhil.model import branches  # branches builds on this module

        return branches.basis(branches.tangent_at(self, lam, tau))

    def measure(self, lam: np.ndarray, tau: np.ndarray) -> Measurement:
        """Predicted tendon excursions and residual with their Jacobians."""
        res, jac, exc, jac_exc, tip = self._backend.measure(
            np.asarray(lam, dtype=float), np.asarray(tau, dtype=float), self.params
        )
        return Measurement(res, jac, exc, jac_exc, tip[0:3])

    def fx_with(self, params: np.ndarray, lam: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F (6,), the excursions (4,) and the tip's position (3,) [m] at (lambda, tau) with another
        parameter vector of this layout (``pack`` of another world of as many obstacles), without
        sensitivities: the world filter's differences in the world's parameters, without a model
        per world."""
        res, exc, tip = self._backend.fx(
            np.asarray(lam, dtype=float), np.asarray(tau, dtype=float), np.asarray(params, dtype=float)
        )
        return res, exc, tip[0:3]

    def backbone_m(self, eq: Equilibrium) -> np.ndarray:
        """The backbone nodes (N+1, 3) [m] of a solved equilibrium: ``shape(eq.lam, eq.tau).positions_m``
        from the solver's own Lambda(0), without the frames, the wrenches or Lambda_ad(tau) again
        (the planner's continuation reads it at every step); ``eq.node_states`` when the solve made them."""
        states = eq.node_states
        if states is None:
            states = self._backend.shape(eq.lambda0, eq.tau, self.params)
            # Kept for ``poses_of``: the Morse index of the same point reads its poses
            # (one tuple, so a thread never sees one equilibrium's block with another's shape).
            self._last_shape = (eq.block, states)
        return states[0:3].T.copy()

    def poses_of(self, eq: Equilibrium) -> np.ndarray | None:
        """The poses (12, N+1) of ``eq``'s nodes (rows 0:12 of the shape) when the solve made them
        (``node_states``) or the last ``backbone_m`` was of ``eq``, else None (nothing is integrated here)."""
        if eq.node_states is not None:
            return eq.node_states[0:12]
        block, states = self._last_shape
        return states[0:12] if block is eq.block and states is not None else None

    def shape(self, lam: np.ndarray, tau: np.ndarray) -> Shape:
        """Backbone shape, internal wrench and tendon excursions of (lambda, tau)."""
        tau = np.asarray(tau, dtype=float)
        lam0 = np.asarray(lam, dtype=float) + self.lambda_ad(tau)
        states = self._backend.shape(lam0, tau, self.params).T
        n = self.layout.n_steps
        return Shape(
            s_m=np.linspace(0.0, tau[2], n + 1),
            positions_m=states[:, 0:3].copy(),
            rotations=states[:, 3:12].reshape(n + 1, 3, 3).transpose(0, 2, 1).copy(),
            wrenches=states[:, 12:18].copy(),
            tendon_excursions_m=states[-1, N_CORE + 1 : N_CORE + 5] - tau[2],
        )
