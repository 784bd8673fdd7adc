"""The rod's total potential energy and its exact second variation (CasADi).

E = int_0^l 1/2 u^T C u + u^T Lambda_ad + U(p) ds - f_tip . p(l), at fixed
tau, base clamped, tip free. It is discretised on the equilibrium's own
backbone nodes g_k (k = 0..N, from the RK4 shape) with piecewise-constant
strain per segment, xi_k = log(g_k^-1 g_{k+1}) / h, h = l / N.

Coordinates are body-frame pose variations dz_k = [d theta; d p_b] at nodes
1..N (g_k -> g_k exp(hat(dz_k)); dz_0 = 0, the clamp). The energy is a sum
of segment terms e_k(dz_k, dz_{k+1}) (elastic + actuation, from the strain
log(exp(-dz_k) exp(h xi_k) exp(dz_{k+1})) / h - xi0) and node terms (field
by the trapezoid rule, tip load at node N). The Hessian at dz = 0 is
therefore block tridiagonal with 6 x 6 blocks, each taken exactly by AD.
Its inertia follows from a block LDL^T (a discrete Riccati recursion):
D_1 = H_11, D_{k+1} = H_{k+1,k+1} - H_{k,k+1}^T D_k^-1 H_{k,k+1}, and the
Morse index is the number of negative eigenvalues of all D_k (Sylvester),
read from each D_k's own scalar LDL^T pivots (eigenvalues when a pivot is
too small to trust its sign).

Coordinates are scaled (rotations in rad, translations in units of l) so
the pivots stay well conditioned.

Modelling choices, in one place:
- exp(hat(dz)) is used to second order (I + X + X^2 / 2): the Hessian at
  dz = 0 only sees that much of it, and the log below is a smooth function
  of any nearby 4 x 4 matrix, so nothing is lost.
- The field 1/2 k (b - d)^2 has a second derivative that jumps at d = b.
  A node strictly inside (d < b) takes the inside curvature; a node exactly
  at d = b takes the outside one (zero). That is the conservative choice: it
  never adds stiffness the rod might not have, so a configuration resting
  exactly on a field boundary is called stable only if it is stable without
  that node's field stiffness.
- A dead tip force is conservative: -f . p(l) is exact. A dead tip moment in
  3D is not; it enters through the symmetric part of its load stiffness,
  which in these world-aligned exponential coordinates is zero, i.e. its
  work -m . (R(l) d theta_N) is linear in dz.
"""

from __future__ import annotations

import casadi as ca

from crhil.model.parameters import OBSTACLE_WIDTH
from crhil.model.rod import N_CORE, ROBOT_WIDTH, Layout, _closest, _hat, _rk4_step, actuation_wrench

# Below this squared angle [rad^2] the SO(3)/SE(3) log uses its series.
_SERIES_T = 0.25


def _exp2(dz: ca.SX) -> tuple[ca.SX, ca.SX]:
    """exp(hat(dz)) to second order: rotation (3, 3) and translation (3,)."""
    hw = _hat(dz[0:3])
    rot = ca.SX.eye(3) + hw + 0.5 * hw @ hw
    return rot, dz[3:6] + 0.5 * hw @ dz[3:6]


def _atan_ratio(y: ca.SX) -> ca.SX:
    """atan(sqrt(y)) / sqrt(y), smooth at y = 0."""
    safe = ca.if_else(y < 1e-3, 1.0, y)
    series = 1 - y / 3 + y**2 / 5 - y**3 / 7 + y**4 / 9 - y**5 / 11
    return ca.if_else(y < 1e-3, series, ca.atan(ca.sqrt(safe)) / ca.sqrt(safe))


def _v_inverse_coefficient(t: ca.SX) -> ca.SX:
    """(1 - (theta / 2) cot(theta / 2)) / theta^2 with t = theta^2, smooth at 0."""
    safe = ca.if_else(t < _SERIES_T, 1.0, t)
    th = ca.sqrt(safe)
    closed = (1 - 0.5 * th * ca.cos(0.5 * th) / ca.sin(0.5 * th)) / safe
    series = 1 / 12 + t / 720 + t**2 / 30240 + t**3 / 1209600 + t**4 / 47900160
    return ca.if_else(t < _SERIES_T, series, closed)


def se3_log(rot: ca.SX, p: ca.SX) -> ca.SX:
    """Twist [w; v] (6,) with exp(hat([w; v])) = (rot, p), for rotations under 90 deg.

    Written through trace and skew part only, so it is smooth in the matrix
    entries (also slightly off SO(3)) and at the identity.
    """
    c = 0.5 * (rot[0, 0] + rot[1, 1] + rot[2, 2] - 1)
    v = 0.5 * ca.vertcat(rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1])
    w = _atan_ratio(ca.dot(v, v) / c**2) / c * v
    hw = _hat(w)
    v_inv = ca.SX.eye(3) - 0.5 * hw + _v_inverse_coefficient(ca.dot(w, w)) * hw @ hw
    return ca.vertcat(w, v_inv @ p)


def _segment_hessian() -> ca.Function:
    """(T[12], C[6], Lad[6], h, l) -> H_aa, H_ab, H_bb (6x6 each, scaled), e_k [J].

    T is the relative transform g_k^-1 g_{k+1}: rotation column-major (9),
    translation (3).
    """
    t_in = ca.SX.sym("T", 12)
    c_diag = ca.SX.sym("C", 6)
    lam_ad = ca.SX.sym("Lad", 6)
    h = ca.SX.sym("h")
    length = ca.SX.sym("l")
    za = ca.SX.sym("za", 6)
    zb = ca.SX.sym("zb", 6)
    scale = ca.vertcat(1, 1, 1, length, length, length)
    rot_t, p_t = ca.reshape(t_in[0:9], 3, 3), t_in[9:12]
    ra, pa = _exp2(-(za * scale))
    rb, pb = _exp2(zb * scale)
    rot = ra @ rot_t @ rb
    p = ra @ (rot_t @ pb + p_t) + pa
    u = se3_log(rot, p) / h - ca.DM([0, 0, 0, 0, 0, 1])
    e = h * (0.5 * ca.dot(u, c_diag * u) + ca.dot(u, lam_ad))
    z = ca.vertcat(za, zb)
    hess = ca.substitute(ca.hessian(e, z)[0], z, ca.DM.zeros(12))
    e0 = ca.substitute(e, z, ca.DM.zeros(12))
    return ca.Function(
        "segment_hessian", [t_in, c_diag, lam_ad, h, length],
        [hess[0:6, 0:6], hess[0:6, 6:12], hess[6:12, 6:12], e0],
    )


def _obstacle_energy() -> ca.Function:
    """(p[3], obstacle[9]) -> one obstacle's field energy density U [J/m], its
    gradient (3,) and Hessian (3, 3) in p, and |d - b| [m].

    Mirrors ``rod._obstacle_force`` (the same regularised distance), with the
    boundary rule of the module docstring: strictly inside takes the inside
    branch, d = b takes the outside (zero) one.
    """
    p = ca.SX.sym("p", 3)
    ob = ca.SX.sym("ob", OBSTACLE_WIDTH)
    field_radius, k = ob[7], ob[8]
    diff, dist = _closest(p, ob)
    energy = ca.if_else(dist < field_radius, 0.5 * k * (field_radius - dist) ** 2, 0.0)
    hess, grad = ca.hessian(energy, p)
    return ca.Function("obstacle_energy", [p, ob], [energy, grad, hess, ca.fabs(dist - field_radius)])


def _field_energy(layout: Layout) -> ca.Function:
    """(p[3], P) -> the field energy density U [J/m] summed over the obstacles,
    its gradient (3,) and Hessian (3, 3) in p, and the least |d - b| [m] (at most 1)."""
    n = layout.n_obstacles
    p = ca.MX.sym("p", 3)
    params = ca.MX.sym("P", layout.n_params)
    if n == 0:
        return ca.Function("field_energy", [p, params], [0.0, ca.MX.zeros(3), ca.MX.zeros(3, 3), 1.0])
    obstacles = ca.reshape(params[ROBOT_WIDTH:], OBSTACLE_WIDTH, n)
    energy, grad, hess, boundary = _obstacle_energy().map(n)(p, obstacles)
    return ca.Function("field_energy", [p, params], [
        ca.sum2(energy), ca.sum2(grad), hess @ ca.repmat(ca.DM.eye(3), n, 1),
        ca.fmin(1.0, ca.mmin(boundary))])


def _node_hessian(layout: Layout) -> ca.Function:
    """(x[23], weight [m], tip flag, P, l) -> H (6x6, scaled), node energy [J], |d - b| [m].

    The field enters through its value, gradient and Hessian at the node
    (``_field_energy``): the Hessian of U(p(z)) at z = 0 needs no more, so
    the quadratic model of U about the node gives it exactly.
    """
    x = ca.SX.sym("x", N_CORE + 5)
    weight = ca.SX.sym("w")
    tip = ca.SX.sym("tip")
    robot = ca.SX.sym("robot", ROBOT_WIDTH)
    length = ca.SX.sym("l")
    u0, grad, hess_p = ca.SX.sym("U"), ca.SX.sym("g", 3), ca.SX.sym("Hp", 3, 3)
    z = ca.SX.sym("z", 6)
    scale = ca.vertcat(1, 1, 1, length, length, length)
    rot = ca.reshape(x[3:12], 3, 3)
    _, dp = _exp2(z * scale)
    dp_world = rot @ dp
    u_field = u0 + ca.dot(grad, dp_world) + 0.5 * ca.dot(dp_world, hess_p @ dp_world)
    e = weight * u_field - tip * ca.dot(robot[10:13], x[0:3] + dp_world)
    hess = ca.substitute(ca.hessian(e, z)[0], z, ca.DM.zeros(6))
    e0 = ca.substitute(e, z, ca.DM.zeros(6))
    kernel = ca.Function("node_terms", [x, weight, tip, robot, length, u0, grad, hess_p], [hess, e0])

    xm = ca.MX.sym("x", N_CORE + 5)
    wm, tm, lm = ca.MX.sym("w"), ca.MX.sym("tip"), ca.MX.sym("l")
    params = ca.MX.sym("P", layout.n_params)
    u_m, g_m, h_m, boundary = _field_energy(layout)(xm[0:3], params)
    hess_m, e_m = kernel(xm, wm, tm, params[0:ROBOT_WIDTH], lm, u_m, g_m, h_m)
    return ca.Function("node_hessian", [xm, wm, tm, params, lm], [hess_m, e_m, boundary])


def _relative_transform() -> ca.Function:
    """(x_k[23], x_k+1[23]) -> g_k^-1 g_{k+1} as T[12]."""
    xa = ca.SX.sym("xa", N_CORE + 5)
    xb = ca.SX.sym("xb", N_CORE + 5)
    ra = ca.reshape(xa[3:12], 3, 3)
    rb = ca.reshape(xb[3:12], 3, 3)
    rel = ra.T @ rb
    return ca.Function("relative", [xa, xb], [ca.vertcat(ca.vec(rel), ra.T @ (xb[0:3] - xa[0:3]))])


def _riccati_step() -> ca.Function:
    """(D_k, H_{k+1,k+1}, H_{k,k+1}) -> D_{k+1} = H_{k+1,k+1} - H_{k,k+1}^T D_k^-1 H_{k,k+1}."""
    d = ca.SX.sym("D", 6, 6)
    diag = ca.SX.sym("Hd", 6, 6)
    off = ca.SX.sym("Ho", 6, 6)
    nxt = diag - off.T @ ca.solve(d, off)
    return ca.Function("riccati", [d, diag, off], [0.5 * (nxt + nxt.T)])


def _ldl_pivots() -> ca.Function:
    """(D 6x6) -> the 6 scalar pivots of D = L diag(d) L^T (unit L, no pivoting).

    Their signs are D's inertia (Sylvester) unless a leading minor vanishes;
    the caller falls back to eigenvalues when a pivot is that small.
    """
    a = ca.SX.sym("D", 6, 6)
    low = [[ca.SX(0.0)] * 6 for _ in range(6)]
    piv: list[ca.SX] = []
    for j in range(6):
        d = a[j, j] - sum((low[j][k] ** 2 * piv[k] for k in range(j)), ca.SX(0.0))
        piv.append(d)
        for i in range(j + 1, 6):
            low[i][j] = (a[i, j] - sum((low[i][k] * low[j][k] * piv[k] for k in range(j)), ca.SX(0.0))) / d
    return ca.Function("ldl_pivots", [a], [ca.vertcat(*piv)])


def build_stability(layout: Layout) -> ca.Function:
    """``stability(L0[6], tau[3], P) -> D[6 x 6N], Hd[6 x 6N], Ho[6 x 6(N-1)], E[1], bd[1], d[6 x N]``.

    D holds the Riccati pivots D_1..D_N, d their scalar LDL^T pivots (column k for D_k), Hd the diagonal blocks H_11..H_NN,
    Ho the off-diagonal blocks H_12..H_{N-1,N} (all of the scaled Hessian),
    E the discrete total energy [J] and bd the least |d - b| over nodes and
    obstacles [m] (1 without obstacles).
    """
    n = layout.n_steps
    lam0 = ca.MX.sym("L0", 6)
    tau = ca.MX.sym("tau", 3)
    params = ca.MX.sym("P", layout.n_params)
    x0 = ca.vertcat(ca.DM.zeros(3), ca.reshape(ca.DM.eye(3), 9, 1), lam0, 1.0, ca.DM.zeros(4))
    loop = _rk4_step(layout, with_tendons=False).mapaccum("energy_steps", n)
    traj = loop(x0, ca.repmat(tau, 1, n), ca.repmat(params, 1, n))
    xs = ca.horzcat(x0, traj)  # 23 x (N+1)
    return ca.Function("stability", [lam0, tau, params], _stability_outputs(layout, xs, tau, params),
                       ["L0", "tau", "P"], STABILITY_OUTPUTS)


def build_stability_at_nodes(layout: Layout) -> ca.Function:
    """``stability_at_nodes(G[12 x N+1], tau[3], P)``: ``build_stability``'s outputs from the
    backbone's poses, rows 0:12 of ``shape`` (position, then the frame column-major), instead
    of integrating them again from Lambda(0).

    The planner has the shape of every continuation point already (its swept
    test reads the nodes): integrating it again was a third of the Morse index.
    The energy reads nothing of a node but its pose.
    """
    n = layout.n_steps
    poses = ca.MX.sym("G", 12, n + 1)
    tau = ca.MX.sym("tau", 3)
    params = ca.MX.sym("P", layout.n_params)
    xs = ca.vertcat(poses, ca.MX.zeros(N_CORE + 5 - 12, n + 1))
    return ca.Function("stability_at_nodes", [poses, tau, params], _stability_outputs(layout, xs, tau, params),
                       ["G", "tau", "P"], STABILITY_OUTPUTS)


STABILITY_OUTPUTS = ["D", "Hd", "Ho", "E", "bd", "d"]


def _stability_outputs(layout: Layout, xs: ca.MX, tau: ca.MX, params: ca.MX) -> list[ca.MX]:
    """``build_stability``'s outputs from the nodes' states ``xs`` (23 x N+1; only the poses are read)."""
    n = layout.n_steps
    length = tau[2]
    h = length / n
    lam_ad_sx = ca.SX.sym("t", 3)
    r_sx = ca.SX.sym("r")
    lam_ad = ca.Function("lam_ad", [lam_ad_sx, r_sx], [actuation_wrench(lam_ad_sx, r_sx)])(tau, params[6])

    rel = _relative_transform().map(n)(xs[:, 0:n], xs[:, 1 : n + 1])
    seg = _segment_hessian().map(n)
    h_aa, h_ab, h_bb, e_seg = seg(rel, ca.repmat(params[0:6], 1, n), ca.repmat(lam_ad, 1, n),
                                  ca.repmat(h, 1, n), ca.repmat(length, 1, n))
    weights = ca.DM([0.5] + [1.0] * (n - 1) + [0.5]).T
    tips = ca.DM([0.0] * n + [1.0]).T
    node = _node_hessian(layout).map(n + 1)
    h_node, e_node, bd = node(xs, h * weights, tips, ca.repmat(params, 1, n + 1), ca.repmat(length, 1, n + 1))

    # Node j (1..N): segment j-1 seen from its far end, segment j from its near end, the node term.
    diag = h_bb + ca.horzcat(h_aa[:, 6:], ca.MX.zeros(6, 6)) + h_node[:, 6:]
    off = h_ab[:, 6:]
    first = diag[:, 0:6]
    if n > 1:
        pivots = _riccati_step().mapaccum("riccati_steps", n - 1)(first, diag[:, 6:], off)
        pivots = ca.horzcat(first, pivots)
    else:
        pivots = first
    energy = ca.sum2(e_seg) + ca.sum2(e_node)
    scalar = _ldl_pivots().map(n)(pivots)
    return [ca.densify(pivots), ca.densify(diag), ca.densify(off), energy, ca.mmin(bd), ca.densify(scalar)]
