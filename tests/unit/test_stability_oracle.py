"""An independent discretisation of the rod energy, as a test oracle for the Morse index.

Strain coordinates instead of pose variations: the configuration is the
piecewise-constant strain u_k of each of N segments, the backbone follows
by exact SE(3) exponentials from the clamped base, and the energy is

    E(u) = sum_k h (1/2 u_k^T C u_k + u_k^T Lambda_ad) + trapezoid of U(p_k) - f . p_N.

Starting from the model's strains, Newton on grad E = 0 lands on this
discretisation's own critical point (a saddle as readily as a minimum);
the index is the number of negative eigenvalues of the dense Hessian
(numpy ``eigvalsh``). Nothing here is shared with ``crhil.model.energy``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from crhil.model import Equilibrium, StaticsModel


def _skew(w):
    return ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))


def _exp_se3(xi):
    """Exact SE(3) exponential (Rodrigues), series below theta^2 = 1e-4."""
    w, v = xi[0:3], xi[3:6]
    t = ca.dot(w, w)
    safe = ca.if_else(t < 1e-4, 1.0, t)
    th = ca.sqrt(safe)
    a = ca.if_else(t < 1e-4, 1 - t / 6 + t**2 / 120 - t**3 / 5040, ca.sin(th) / th)
    b = ca.if_else(t < 1e-4, 0.5 - t / 24 + t**2 / 720 - t**3 / 40320, (1 - ca.cos(th)) / safe)
    c = ca.if_else(t < 1e-4, 1 / 6 - t / 120 + t**2 / 5040 - t**3 / 362880, (th - ca.sin(th)) / (safe * th))
    k = _skew(w)
    rot = ca.SX.eye(3) + a * k + b * k @ k
    jac = ca.SX.eye(3) + b * k + c * k @ k
    return rot, jac @ v


def oracle_energy(model: StaticsModel, tau: np.ndarray, n: int) -> ca.Function:
    """E(u) as a CasADi function of the 6n strains."""
    robot, world = model.robot, model.world
    c_diag = robot.stiffness_diag
    length = float(tau[2])
    h = length / n
    lam_ad = model.lambda_ad(tau)
    u = ca.SX.sym("u", 6 * n)
    rot, p = ca.SX.eye(3), ca.SX.zeros(3)
    nodes = [p]
    energy = 0
    for k in range(n):
        uk = u[6 * k : 6 * k + 6]
        energy += h * (0.5 * ca.dot(uk, c_diag * uk) + ca.dot(uk, lam_ad))
        d_rot, d_p = _exp_se3(h * (uk + ca.DM([0, 0, 0, 0, 0, 1])))
        p = p + rot @ d_p
        rot = rot @ d_rot
        nodes.append(p)
    for k, pk in enumerate(nodes):
        weight = h * (0.5 if k in (0, n) else 1.0)
        for ob in world.obstacles:
            a_pt, b_pt = ca.DM(ob.start_m), ca.DM(ob.end_m)
            ab = b_pt - a_pt
            s = ca.fmin(ca.fmax(ca.dot(pk - a_pt, ab) / max(float(ca.dot(ab, ab)), 1e-300), 0), 1)
            d = ca.norm_2(pk - a_pt - s * ab)
            depth = ob.field_radius_m - d
            energy += weight * ca.if_else(depth > 0, 0.5 * ob.stiffness_n_per_m2 * depth**2, 0)
    force = ca.DM(world.tip_wrench_world[3:6])
    energy -= ca.dot(force, nodes[-1])
    return ca.Function("E", [u], [energy])


def oracle_index(model: StaticsModel, eq: Equilibrium, n: int = 32) -> tuple[int, float, float]:
    """Morse index, lowest eigenvalue of the (unscaled) Hessian, and the energy at the critical point."""
    energy = oracle_energy(model, eq.tau, n)
    u_sym = ca.SX.sym("u", 6 * n)
    hess, grad = ca.hessian(energy(u_sym), u_sym)
    fn = ca.Function("hg", [u_sym], [hess, grad, energy(u_sym)])
    # The model's strain at the start of each segment (its RK4 nodes, resampled).
    shape = StaticsModel(model.robot, model.world, n_steps=4 * n).shape(eq.lam, eq.tau)
    strains = (shape.wrenches - model.lambda_ad(eq.tau)) / model.robot.stiffness_diag
    mid = 0.5 * (strains[0:-1:4] + strains[4::4])[:n]
    u = mid.reshape(-1)
    for _ in range(30):
        h_mat, g, _ = (np.array(v) for v in fn(u))
        step = np.linalg.solve(h_mat, -g.ravel())
        u = u + step
        if np.max(np.abs(step)) < 1e-12 * max(1.0, np.max(np.abs(u))):
            break
    h_mat, g, e = (np.array(v) for v in fn(u))
    eig = np.linalg.eigvalsh(h_mat)
    return int(np.count_nonzero(eig < 0)), float(eig[0]), float(e.squeeze())


def test_oracle_exponential_is_exact() -> None:
    from scipy.linalg import expm

    xi = ca.SX.sym("xi", 6)
    rot, p = _exp_se3(xi)
    fn = ca.Function("exp", [xi], [rot, p])
    for x in (np.array([0.3, -0.2, 0.1, 0.01, 0.02, 1.0]), np.array([1e-4, 0, 0, 0, 0, 1.0])):
        m = np.zeros((4, 4))
        m[0:3, 0:3] = [[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]]
        m[0:3, 3] = x[3:6]
        ref = expm(m)
        r, t = (np.array(v) for v in fn(x))
        assert np.allclose(r, ref[0:3, 0:3], atol=1e-14) and np.allclose(t.ravel(), ref[0:3, 3], atol=1e-14)


def test_oracle_finds_the_free_space_minimum() -> None:
    # A free rod is a minimum; its energy is the closed form sum of
    # h (1/2 u^T C u + u^T Lambda_ad) with the constant strain C u = lambda.
    from crhil.model import RobotParameters, World

    model = StaticsModel(RobotParameters(), World())
    eq = model.solve(np.array([20.0, -10.0, 0.06]))
    index, lowest, energy = oracle_index(model, eq, n=8)
    assert index == 0 and lowest > 0
    u = eq.lam / model.robot.stiffness_diag
    closed = 0.06 * (0.5 * u @ (model.robot.stiffness_diag * u) + u @ model.lambda_ad(eq.tau))
    assert energy == pytest.approx(closed, rel=1e-9)
