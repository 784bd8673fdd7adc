"""The goal as a configuration: the actuation that puts the tip on the goal in a given world.

A plan's goal is an equilibrium: a tip position on a branch. Its tau is
only where that tip lies in the plan's world; in the estimated world the
same tip lies at another tau. :func:`goal_actuation` finds it: a root-find
of tip(lambda*(tau), tau) = goal on the manifold, by damped Newton in tau
from the robot's current equilibrium (so it stays on the robot's branch),
with the tip's derivative along the manifold taken by solving the statics
at nearby tau from the same branch.
"""

from __future__ import annotations

import numpy as np

from crhil.model import Equilibrium, StaticsModel
from crhil.model.branches import FollowSettings, Outcome, follow

# Differences in tau for the tip's derivative: far above the solver's
# tolerance, far below the distance a correction moves.
_TAU_STEPS = np.array([0.02, 0.02, 2.0e-5])
# Largest Newton step, per axis [N, N, m]: the linearisation holds about this far.
_MAX_STEP = np.array([2.0, 2.0, 2.0e-3])


def goal_actuation(model: StaticsModel, goal_tip_m: np.ndarray, lam: np.ndarray, tau: np.ndarray, *,
                   tolerance_m: float = 1.0e-5, max_iterations: int = 20) -> Equilibrium | None:
    """The equilibrium on the branch of (``lam``, ``tau``) whose tip is ``goal_tip_m`` (within
    ``tolerance_m``), inside the robot's limits; None if Newton cannot reach it."""
    robot = model.robot
    lower, upper = robot.tau_lower, robot.tau_upper
    goal = np.asarray(goal_tip_m, dtype=float)
    tau = np.clip(np.asarray(tau, dtype=float), lower, upper)
    eq = model.solve(tau, lam)
    if not eq.converged:
        return None
    for _ in range(max_iterations):
        miss = eq.tip_position_m - goal
        if np.linalg.norm(miss) <= tolerance_m:
            return eq
        jac = np.empty((3, 3))
        for j in range(3):
            t = eq.tau.copy()
            h = _TAU_STEPS[j] if t[j] + _TAU_STEPS[j] <= upper[j] else -_TAU_STEPS[j]
            t[j] += h
            near = model.solve(t, eq.lam)
            if not near.converged:
                return None
            jac[:, j] = (near.tip_position_m - eq.tip_position_m) / h
        step = -np.linalg.lstsq(jac, miss, rcond=None)[0]
        step *= min(1.0, float(np.min(_MAX_STEP / np.maximum(np.abs(step), 1e-300))))
        for _ in range(8):
            candidate = model.solve(np.clip(eq.tau + step, lower, upper), eq.lam)
            if candidate.converged and np.linalg.norm(candidate.tip_position_m - goal) < np.linalg.norm(miss):
                eq = candidate
                break
            step *= 0.5
        else:
            return None
    return eq if np.linalg.norm(eq.tip_position_m - goal) <= tolerance_m else None


# Offsets of the differential tensions a goal search tries around the goal's tau, as fractions of
# the robot's tension limit: a world a few millimetres off its file moves the goal's actuation by
# newtons, and a fold by as much (1.1 to 17.5 N at 70 N).
_SEARCH_FRACTIONS = (1.0 / 64.0, 1.0 / 32.0, 1.0 / 16.0, 1.0 / 8.0, 1.0 / 4.0)
# Candidates (the nearest tips first) a goal search runs ``goal_actuation`` from.
_SEARCH_CANDIDATES = 6


def goal_search(model: StaticsModel, goal_tip_m: np.ndarray, lam: np.ndarray, tau: np.ndarray,
                check, *, tolerance_m: float = 1.0e-5) -> Equilibrium | None:  # type: ignore[no-untyped-def]
    """The usable equilibrium whose tip is ``goal_tip_m``, on the side of the goal's equilibrium
    (``lam``, ``tau``) in the plan's world; None if none is found.

    ``goal_actuation`` from (``lam``, ``tau``) first. In a world off its
    file the goal's branch may no longer reach ``tau`` at all (the fold that
    ends it has moved past it: Newton from ``lam`` then lands on the other
    branch, whose tip is millimetres away). So the search solves from
    ``lam`` on a ring of differential tensions around ``tau`` (fractions of
    the tension limit, within the limits), keeps the usable equilibria, and
    runs ``goal_actuation`` from those whose tips lie nearest the goal. The
    first found that ``check`` accepts is the goal there.
    """
    goal = np.asarray(goal_tip_m, dtype=float)
    lam = np.asarray(lam, dtype=float)
    robot = model.robot
    lower, upper = robot.tau_lower, robot.tau_upper
    tau = np.clip(np.asarray(tau, dtype=float), lower, upper)
    direct = goal_actuation(model, goal, lam, tau, tolerance_m=tolerance_m)
    if direct is not None and check(model, direct).ok:
        return direct
    candidates: list[tuple[float, Equilibrium]] = []
    for fraction in _SEARCH_FRACTIONS:
        step = fraction * robot.max_tension_n
        for d1 in (-step, 0.0, step):
            for d2 in (-step, 0.0, step):
                if d1 == 0.0 and d2 == 0.0:
                    continue
                eq = model.solve(np.clip(tau + np.array([d1, d2, 0.0]), lower, upper), lam)
                if eq.converged and check(model, eq).ok:
                    candidates.append((float(np.linalg.norm(eq.tip_position_m - goal)), eq))
    candidates.sort(key=lambda c: c[0])
    tried: list[Equilibrium] = []
    for _, eq in candidates:
        if any(np.allclose(eq.lam, other.lam, rtol=0.0, atol=1e-3) for other in tried):
            continue
        tried.append(eq)
        found = goal_actuation(model, goal, eq.lam, eq.tau, tolerance_m=tolerance_m)
        if found is not None and check(model, found).ok:
            return found
        if len(tried) >= _SEARCH_CANDIDATES:
            break
    return None


def straight_path_ok(model: StaticsModel, start: Equilibrium, tau_to: np.ndarray, check) -> bool:  # type: ignore[no-untyped-def]
    """Whether a straight line in tau from ``start`` to ``tau_to`` stays on ``check``'s
    equilibria, followed by continuation from ``start``'s branch (steps of a quarter of the
    largest Newton step, per axis)."""
    tau_to = np.asarray(tau_to, dtype=float)
    steps = max(1, int(np.ceil(float(np.max(np.abs(tau_to - start.tau) / (_MAX_STEP / 4.0))))))
    return follow(model, start, tau_to, check, settings=FollowSettings(steps=steps)).outcome is Outcome.REACHED
