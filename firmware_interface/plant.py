"""The emulated robot's physics: quasi-static continuation on the true model.

A real rod follows the equilibrium branch it is on as the actuation moves,
and snaps through to another branch where its branch ends. ``Plant`` does
the same with ``crhil.model.StaticsModel`` of the true robot and world:
each update warm-starts Newton from the previous lambda; a failed step is
subdivided; if even that fails, the rod snaps to a nearby minimum of the
energy, and the event is logged.

A rod only rests where its energy is a minimum. An equilibrium whose Morse
index is above zero (a saddle, reached by continuation or set up as the
start) is not a place it can stay: the plant falls off it, along its
lowest (negative) mode, to a minimum at the same actuation, and logs a
snap whose cause names the index and the mode.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from crhil.model import RobotParameters, StaticsModel, World, branches
from crhil.model.stability import Check, Verdict, describe_instability, fall, stability
from crhil.model.statics import DEFAULT_STEPS, Equilibrium

log = logging.getLogger(__name__)

# Subdivisions tried, in order, when one warm-started Newton step fails or
# moves suspiciously far.
SUBDIVISIONS = (4, 16)
# Newton iterations allowed when letting the rod snap to another branch.
SNAP_ITERATIONS = 200
# Updates smaller than these leave the equilibrium unchanged (saves a ~1 ms
# contact solve per firmware tick when nothing moves).
TENSION_DEADBAND_N = 1e-4
LENGTH_DEADBAND_M = 1e-8
# A converged step whose Lambda(0) moved more than this is checked against
# subdivided continuation before it counts as staying on the branch.
# Lambda(0) rather than lambda: it is identically zero in free space and
# only contact moves it, while a snap-through moves it by newtons.
JUMP_LAMBDA0 = 0.5
# Where a rod can rest: converged, full rank, collision-free, index 0 (the
# inner-loop form: a snap tries a dozen seeds).
RESTING = Check(explain=False)
# One warm-started solve at the new actuation, the first thing tried.
_DIRECT = branches.FollowSettings(steps=1, secant=False, max_lambda0_jump=JUMP_LAMBDA0)


def _subdivided(n: int) -> branches.FollowSettings:
    """``n`` equal steps, each predicted by the start's tangent; Lambda(0) may move further per step
    the fewer there are."""
    return branches.FollowSettings(steps=n, secant=False, max_lambda0_jump=JUMP_LAMBDA0 * max(4.0 / n, 1.0),
                                   exact_end=False)


def _converged(model: StaticsModel, eq: Equilibrium) -> Verdict:
    return Verdict(eq.converged, "" if eq.converged else "not converged")


@dataclass(frozen=True, slots=True)
class PlantState:
    """The true configuration of the emulated robot.

    Attributes
    ----------
    lam
        (6,) [N m, N] base internal wrench lambda.
    tau
        (3,) [N, N, m] actuation the rod feels (net tensions, length).
    tendon_tensions_n
        (4,) [N] tensions applied by the tendons.
    tip_position_m
        (3,) [m].
    tendon_excursions_m
        (4,) [m] tendon path length along the rod minus the length.
    converged
        False when the last update found no equilibrium and kept the old shape.
    """

    lam: np.ndarray
    tau: np.ndarray
    tendon_tensions_n: np.ndarray
    tip_position_m: np.ndarray
    tendon_excursions_m: np.ndarray
    converged: bool


@dataclass(frozen=True, slots=True)
class PlantEvent:
    """Something the continuation could not do smoothly.

    ``kind`` is ``snap`` (jumped to another equilibrium) or ``lost`` (no
    equilibrium found; the old shape was kept). ``cause`` says why: ``fold``
    (the branch ended), or ``unstable: Morse index 1 (out-of-plane
    bending)`` (the rod fell off a saddle).
    """

    kind: str
    tau_from: tuple[float, float, float]
    tau_to: tuple[float, float, float]
    lambda_from: tuple[float, ...]
    lambda_to: tuple[float, ...]
    cause: str = "fold"


class Plant:
    """The true robot in the true world, moved quasi-statically.

    Parameters
    ----------
    robot, world
        True parameters (may differ from what the host plans with).
    tensions_n
        (4,) [N] initial tendon tensions.
    length_m
        Initial backbone length [m].
    lambda_guess
        (6,) branch hint for the initial equilibrium; None starts from Lambda(0) = 0.
    n_steps
        RK4 steps of the model.
    check
        Where the rod can rest; an equilibrium it refuses that is a saddle
        is left along its negative mode, and a snap lands only where it
        accepts. None: ``RESTING``, a minimum of the energy (a rank check
        gives the paper's rod, which stays on any full-rank branch).
    """

    def __init__(self, robot: RobotParameters, world: World, *, tensions_n: np.ndarray, length_m: float,
                 lambda_guess: np.ndarray | None = None, n_steps: int = DEFAULT_STEPS,
                 check: Check | None = None) -> None:
        self.robot = robot
        self.check = RESTING if check is None else check
        self.model = StaticsModel(robot, world, n_steps=n_steps)
        self.events: list[PlantEvent] = []
        tensions = np.asarray(tensions_n, dtype=float).copy()
        tau = robot.net_actuation(tensions, length_m, within_limits=True)
        eq = self.model.solve(tau, lambda_guess)
        if not eq.converged:
            eq = self.model.solve(tau, None)
        if eq.converged:
            eq = self._rest(eq, eq.lam, tau, tau)
        self._lam = eq.lam
        self._lambda0 = eq.lambda0
        self._tau = tau
        self._state = self._make_state(eq.lam, tau, tensions, eq.converged)

    @property
    def state(self) -> PlantState:
        return self._state

    def update(self, tensions_n: np.ndarray, length_m: float) -> PlantState:
        """Move to the equilibrium reached from the present one at the new actuation."""
        tensions = np.asarray(tensions_n, dtype=float).copy()
        tau = self.robot.net_actuation(tensions, length_m, within_limits=True)
        d = np.abs(tau - self._tau)
        if d[0] < TENSION_DEADBAND_N and d[1] < TENSION_DEADBAND_N and d[2] < LENGTH_DEADBAND_M:
            if not np.array_equal(tensions, self._state.tendon_tensions_n):
                self._state = PlantState(self._state.lam, self._state.tau, tensions,
                                         self._state.tip_position_m, self._state.tendon_excursions_m,
                                         self._state.converged)
            return self._state
        eq, kind = self._continue(self._lam, self._tau, tau)
        if kind:
            self._log_event(kind, self._tau, tau, self._lam, eq.lam if eq else self._lam, "fold")
        if eq is not None:
            eq = self._rest(eq, self._lam, self._tau, tau)
        if eq is None:
            # No equilibrium anywhere near: keep the shape, record the actuation.
            self._tau = tau
            self._state = self._make_state(self._lam, tau, tensions, False)
            return self._state
        self._lam, self._lambda0, self._tau = eq.lam, eq.lambda0, tau
        self._state = self._make_state(eq.lam, tau, tensions, True)
        return self._state

    def _log_event(self, kind: str, tau_from: np.ndarray, tau_to: np.ndarray, lam_from: np.ndarray,
                   lam_to: np.ndarray, cause: str) -> None:
        event = PlantEvent(kind, tuple(tau_from.tolist()), tuple(tau_to.tolist()),  # type: ignore[arg-type]
                           tuple(lam_from.tolist()), tuple(lam_to.tolist()), cause)
        self.events.append(event)
        log.warning("plant %s (%s): tau %s -> %s", kind, cause, event.tau_from, event.tau_to)

    def _rest(self, eq: Equilibrium, lam_from: np.ndarray, tau_from: np.ndarray,
              tau_to: np.ndarray) -> Equilibrium:
        """``eq`` if ``check`` lets the rod rest there; else the minimum it falls to (logged as a snap).

        Only a saddle has a way down: an equilibrium refused for another
        reason (no convergence, rank deficient, collision) is returned as it
        is, for the caller to handle as before.
        """
        if self.check(self.model, eq).ok or not (eq.converged and eq.rank_stable):
            return eq
        st = stability(self.model, eq)  # the mode is computed only when index > 0
        if st.morse_index == 0 or st.mode_shape is None:
            return eq
        fallen = fall(self.model, eq, st)
        if fallen is None:
            log.info("plant: no minimum found below the saddle at tau %s", tau_to.tolist())
            return eq
        self._log_event("snap", tau_from, tau_to, lam_from, fallen.lam, describe_instability(st))
        return fallen

    def _tangent(self) -> np.ndarray | None:
        """d lambda / d tau (6, 3) at the present state, from its last Jacobian."""
        jac = getattr(self, "_jac", None)
        if jac is None:
            return None
        try:
            tangent = branches.tangent(jac[:, :6], jac[:, 6:])
        except np.linalg.LinAlgError:
            return None
        return tangent if np.all(np.isfinite(tangent)) else None

    @staticmethod
    def _slope(tangent: np.ndarray | None, dtau: np.ndarray, n: int) -> np.ndarray | None:
        # Follow the branch's tangent: a shape that is not its neighbour's is
        # reached by Newton only if it is really the nearest; near a singular
        # F_lambda the tangent is unreliable, so a long prediction (over one
        # of the n steps) is dropped.
        if tangent is None or float(np.linalg.norm(tangent @ (dtau / n))) > JUMP_LAMBDA0:
            return None
        return tangent @ dtau

    def _continue(self, lam: np.ndarray, tau_from: np.ndarray,
                  tau_to: np.ndarray) -> tuple[Equilibrium | None, str]:
        tangent = self._tangent()
        dtau = tau_to - tau_from
        start = branches.Point(lam, tau_from, self._lambda0)
        direct = branches.follow(self.model, start, tau_to, settings=_DIRECT, slope=self._slope(tangent, dtau, 1))
        if direct.outcome is branches.Outcome.REACHED:
            return direct.states[-1], ""
        for n in SUBDIVISIONS:
            sub = branches.follow(self.model, start, tau_to, settings=_subdivided(n),
                                  slope=self._slope(tangent, dtau, n))
            if sub.outcome is branches.Outcome.REACHED:
                # Continuation in small steps defines the branch; a direct
                # step that landed elsewhere had jumped branches numerically.
                return sub.states[-1], ""
        # The branch ended between tau_from and tau_to: the rod snaps. It
        # lands on a stable, collision-free equilibrium (a shape through a
        # solid is no place a rod can be), the one whose tip moved least;
        # seeds: the last shape, and that shape turned about the axis (near
        # zero tension an axisymmetric field leaves the azimuth free).
        seeds = [lam, *branches.turned_seeds(lam, 12), None]
        found = branches.equilibria_at(self.model, tau_to, seeds, self.check, max_iterations=SNAP_ITERATIONS)
        if found:
            tip = self._state.tip_position_m
            return min(found.values(), key=lambda eq: float(np.linalg.norm(eq.tip_position_m - tip))), "snap"
        # Nowhere to rest: any equilibrium, the direct step's first.
        eq = direct.last
        if eq is not None and eq.converged:
            return eq, "snap"
        anywhere = branches.equilibria_at(self.model, tau_to, seeds, _converged, max_iterations=SNAP_ITERATIONS)
        if anywhere:
            return next(iter(anywhere.values())), "snap"
        return None, "lost"

    def _make_state(self, lam: np.ndarray, tau: np.ndarray, tensions: np.ndarray, converged: bool) -> PlantState:
        meas = self.model.measure(lam, tau)
        self._jac = meas.jacobian
        return PlantState(lam=lam.copy(), tau=tau.copy(), tendon_tensions_n=tensions,
                          tip_position_m=meas.tip_position_m.copy(),
                          tendon_excursions_m=meas.tendon_excursions_m.copy(), converged=converged)
