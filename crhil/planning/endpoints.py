"""Resolve and check a planning problem's start and goals before any sampling."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from crhil.errors import LimitError
from crhil.model import Check, Equilibrium, StabilityMode, StaticsModel, stability
from crhil.model.configuration import Endpoint
from crhil.model.stability import energy_j, fall


def resolve(model: StaticsModel, endpoint: Endpoint, role: str,
            check: Check | None = None) -> tuple[Equilibrium | None, str]:
    """Solve an endpoint; return the equilibrium and "" or None and a one-line reason.

    ``check`` (default: energy stability) decides stability; an energy
    saddle is reported as ``start is unstable: Morse index 1 (out-of-plane
    bending) at tau = [...]``.
    """
    check = Check() if check is None else check
    tau = np.asarray(endpoint.tau, dtype=float)
    where = f"{role} tau = {np.round(tau, 6).tolist()}"
    try:
        eq = model.solve(tau, endpoint.lambda_guess, quasi_newton=False)
    except LimitError as exc:
        return None, f"{where}: {exc}"
    if not eq.converged:
        return None, (f"{where}: the statics do not converge ({eq.status}, residual "
                      f"{eq.residual_n:.3g} N after {eq.iterations} iterations); try another lambda_guess")
    if not eq.collision_free:
        return None, f"{where}: the backbone is in collision (clearance {eq.clearance_m * 1e3:.3f} mm)"
    if not eq.rank_stable:
        return None, f"{where}: the equilibrium is marginally stable (rcond {eq.rcond:.3g})"
    if check.mode is StabilityMode.ENERGY:
        st = stability(model, eq)
        if st.morse_index > 0:
            fallen = fall(model, eq, st)
            where_to = ("" if fallen is None else
                        f"; it would roll to the minimum with its tip at "
                        f"{(np.round(fallen.tip_position_m * 1e3, 1) + 0.0).tolist()} mm "
                        f"(E {energy_j(model, eq):.4f} J -> {energy_j(model, fallen):.4f} J)")
            return None, (f"{role} is unstable: Morse index {st.morse_index} ({st.mode}) at tau = "
                          f"{np.round(tau, 6).tolist()}; it is a saddle of the energy, not a minimum{where_to}")
    elif not check(model, eq).ok:
        return None, f"{where}: {check(model, eq).reason}"
    return eq, ""


@dataclass(frozen=True, slots=True)
class ResolvedEnds:
    """A planning problem's start and goals, solved and checked.

    Attributes
    ----------
    start
        The start's equilibrium, or None when it fails.
    goals, goal_ids
        The goals that pass, and their indices in the goals given. With
        several goals (a replan rejoining a path), a goal that fails the
        check (e.g. a saddle waypoint of a rank-mode plan) is dropped; the
        problem is invalid only when none is left.
    failed, why
        "" when the problem can be planned; else "start" or "goal", and the
        one-line reason.
    solves
        Statics solves done.
    """

    start: Equilibrium | None
    goals: tuple[Equilibrium, ...]
    goal_ids: tuple[int, ...]
    failed: str
    why: str
    solves: int


def resolve_ends(model: StaticsModel, start: object, goals: Sequence[object], check: Check) -> ResolvedEnds:
    """Solve and check a problem's start and every goal (see ``resolve``), as every planner does first.

    ``start`` and each goal are anything ``Endpoint.of`` reads.
    """
    start_eq, why = resolve(model, Endpoint.of(start), "start", check)
    if start_eq is None:
        return ResolvedEnds(None, (), (), "start", why, 1)
    if not goals:
        return ResolvedEnds(start_eq, (), (), "goal", "no goal given", 1)
    found: list[Equilibrium] = []
    ids: list[int] = []
    why = ""
    for k, g in enumerate(goals):
        eq, why_k = resolve(model, Endpoint.of(g), "goal" if len(goals) == 1 else f"goal {k}", check)
        if eq is None:
            why = why or why_k
            continue
        found.append(eq)
        ids.append(k)
    return ResolvedEnds(start_eq, tuple(found), tuple(ids), "" if found else "goal", "" if found else why,
                        1 + len(goals))
