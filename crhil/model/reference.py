"""An independent numpy/scipy twin of the rod statics: the test oracle.

Adaptive DOP853 shooting (rtol 1e-11) with scipy's root finder. It takes
about a second per solve: it checks the compiled model, it never replaces
it. It shares no code with ``crhil.model.rod`` beyond the parameter values.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import root

from crhil.model.parameters import TENDON_ANGLES_RAD, RobotParameters, World

ETA_M = 1e-6
# Residual [N m, N] below which an oracle root counts as found.
_RESIDUAL_FLOOR = 1e-8


def _offsets(robot: RobotParameters) -> np.ndarray:
    r = robot.tendon_offset_m
    return np.array([[r * math.cos(a), r * math.sin(a), 0.0] for a in TENDON_ANGLES_RAD])


def actuation_wrench(robot: RobotParameters, tau: np.ndarray) -> np.ndarray:
    """Lambda_ad (6,) for parallel tendons."""
    tensions = robot.tendon_tensions(tau)
    e3 = np.array([0.0, 0.0, 1.0])
    out = np.zeros(6)
    for t, r in zip(tensions, _offsets(robot), strict=True):
        out[:3] += t * np.cross(r, e3)
        out[3:] += t * e3
    return out


def field_force(world: World, p: np.ndarray) -> np.ndarray:
    """World-frame distributed force (3,) [N/m] at rod point p."""
    f = np.zeros(3)
    for ob in world.obstacles:
        a, b = np.array(ob.start_m), np.array(ob.end_m)
        ab = b - a
        denom = ab @ ab
        t = 0.0 if denom == 0.0 else float(np.clip((p - a) @ ab / denom, 0.0, 1.0))
        diff = p - (a + t * ab)
        d = math.sqrt(diff @ diff + ETA_M**2)
        if d < ob.field_radius_m:
            f += ob.stiffness_n_per_m2 * (ob.field_radius_m - d) * diff / d
    return f


def _rhs(robot: RobotParameters, world: World, tau: np.ndarray, lam_ad: np.ndarray):
    c_diag = robot.stiffness_diag
    offsets = _offsets(robot)

    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])

    def rhs(_s: float, x: np.ndarray) -> np.ndarray:
        rot = x[3:12].reshape(3, 3)
        wrench = x[12:18]
        u = (wrench - lam_ad) / c_diag
        w, v = u[:3], u[3:] + np.array([0.0, 0.0, 1.0])
        m, n = wrench[:3], wrench[3:]
        f_body = rot.T @ field_force(world, x[0:3])
        hat = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        dells = [math.sqrt(float(np.sum((v + cross(w, r)) ** 2))) for r in offsets]
        return np.concatenate(
            [rot @ v, (rot @ hat).ravel(), -cross(w, m) - cross(v, n), -cross(w, n) - f_body, dells]
        )

    return rhs


def integrate(robot: RobotParameters, world: World, lam0: np.ndarray, tau: np.ndarray, rtol: float = 1e-10):
    """Integrate from the base with Lambda(0) = lam0; returns the scipy solution."""
    lam_ad = actuation_wrench(robot, tau)
    x0 = np.concatenate([np.zeros(3), np.eye(3).ravel(), lam0, np.zeros(4)])
    return solve_ivp(
        _rhs(robot, world, tau, lam_ad), (0.0, float(tau[2])), x0,
        method="DOP853", rtol=rtol, atol=1e-14, dense_output=False,
    )


def solve(robot: RobotParameters, world: World, tau: np.ndarray, lam_guess: np.ndarray) -> dict[str, np.ndarray]:
    """Shoot for lambda from ``lam_guess``; returns lam, tip position, excursions."""
    tau = np.asarray(tau, dtype=float)
    lam_ad = actuation_wrench(robot, tau)
    w_plus = np.array(world.tip_wrench_world, dtype=float)

    def residual(lam0: np.ndarray) -> np.ndarray:
        sol = integrate(robot, world, lam0, tau)
        end = sol.y[:, -1]
        rot = end[3:12].reshape(3, 3)
        target = np.concatenate([rot.T @ w_plus[:3], rot.T @ w_plus[3:]])
        return end[12:18] - target

    # Chord Newton with a forward-difference Jacobian from the guess: the
    # guess is close, so a handful of integrations reach the oracle's root.
    x = np.asarray(lam_guess, dtype=float) + lam_ad
    f0 = residual(x)
    jac = np.empty((6, 6))
    for j in range(6):
        h = 1e-7 * max(1.0, abs(x[j]))
        dx = np.zeros(6)
        dx[j] = h
        jac[:, j] = (residual(x + dx) - f0) / h
    f = f0
    for _ in range(12):
        if np.max(np.abs(f)) < 1e-12:
            break
        x = x - np.linalg.solve(jac, f)
        f = residual(x)
    # The integration's own noise: rtol 1e-10 on wrenches of a few N leaves
    # residuals of 1e-10 to 1e-9 wherever the root is (measured: 1.6e-10 at
    # scenario 1's start, 3e-9 on the bar plan's deepest contact).
    converged = bool(np.max(np.abs(f)) < _RESIDUAL_FLOOR)
    if not converged:
        result = root(residual, x, method="hybr", tol=1e-13)
        x, f = result.x, residual(result.x)
        converged = bool(np.max(np.abs(f)) < _RESIDUAL_FLOOR)
    end = integrate(robot, world, x, tau).y[:, -1]
    return {
        "converged": np.array(converged),
        "lam": x - lam_ad,
        "tip_position_m": end[0:3],
        "tendon_excursions_m": end[18:22] - tau[2],
        "residual": f,
    }


def free_space_tip(robot: RobotParameters, tau: np.ndarray) -> np.ndarray:
    """Closed-form free-space tip (3,) [m] (DESIGN.md): a circular arc shortened by (1 - sum T/EA)."""
    c = robot.stiffness_diag
    tensions = robot.tendon_tensions(tau)
    offsets = _offsets(robot)
    moment = sum(t * np.cross(r, [0.0, 0.0, 1.0]) for t, r in zip(tensions, offsets, strict=True))
    # Cu = -Lambda_ad: curvature vector k = -moment / EI (bending about that axis).
    kappa_vec = -np.asarray(moment) / c[0]
    kappa = float(np.linalg.norm(kappa_vec))
    length = float(tau[2])
    scale = 1.0 - float(np.sum(tensions)) / c[5]
    if kappa < 1e-12:
        return np.array([0.0, 0.0, length * scale])
    axis = kappa_vec / kappa
    # Bending about `axis` moves the tip towards e3 x ... : direction in plane.
    bend_dir = np.cross(axis, [0.0, 0.0, 1.0])
    radial = (1.0 - math.cos(kappa * length)) / kappa
    axial = math.sin(kappa * length) / kappa
    return scale * (radial * bend_dir + axial * np.array([0.0, 0.0, 1.0]))


def refine(
    robot: RobotParameters, world: World, tau: np.ndarray, lam: np.ndarray, jacobian_lambda: np.ndarray,
    *, max_iterations: int = 10, tip_tolerance_m: float = 1e-9,
) -> dict[str, np.ndarray]:
    """The oracle's root near ``lam``, by chord iterations with a given F_lambda.

    ``lam`` (6,) and ``jacobian_lambda`` (6, 6) come from the compiled model
    at its own solution, which sits within microns of the oracle's: a chord
    step with that Jacobian contracts by about the Jacobian's relative error,
    so three or four integrations reach the oracle's root where ``solve``'s
    finite-difference Jacobian costs seven more. Only the Jacobian is
    borrowed; the residual and the tip are the oracle's own. Iterates until
    the tip moves less than ``tip_tolerance_m``.

    The tip settling is the convergence test: a chord step moves the tip by
    about the distance to the root, while the residual cannot fall below the
    integration's noise (up to 2e-8 N in the bar plan's deepest contact).

    Returns ``converged`` (tip settled, residual below 1e-6), ``lam``,
    ``tip_position_m``, ``residual`` and ``integrations``.
    """
    tau = np.asarray(tau, dtype=float)
    lam_ad = actuation_wrench(robot, tau)
    w_plus = np.array(world.tip_wrench_world, dtype=float)
    x = np.asarray(lam, dtype=float) + lam_ad
    jac_inv = np.linalg.inv(np.asarray(jacobian_lambda, dtype=float))
    tip_prev: np.ndarray | None = None
    settled, count = False, 0
    while count < max_iterations:
        count += 1
        end = integrate(robot, world, x, tau).y[:, -1]
        rot = end[3:12].reshape(3, 3)
        f = end[12:18] - np.concatenate([rot.T @ w_plus[:3], rot.T @ w_plus[3:]])
        if tip_prev is not None and np.linalg.norm(end[0:3] - tip_prev) < tip_tolerance_m:
            settled = True
            break
        tip_prev = end[0:3]
        x = x - jac_inv @ f
    return {
        "converged": np.array(settled and float(np.max(np.abs(f))) < 1e-6),
        "lam": x - lam_ad,
        "tip_position_m": end[0:3],
        "residual": f,
        "integrations": np.array(count),
    }
