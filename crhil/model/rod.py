"""The Cosserat rod statics, written once, symbolically (CasADi).

Conventions (DESIGN.md): twist xi = [w; v], wrench Lambda = [m; n] in the
body frame, xi0 = e6. Along the normalised arc length sigma = s / l in [0, 1]

    p' = l R v,   R' = l R hat(w),   Lambda' = l (ad_xi^T Lambda - W),
    Lambda = C u + Lambda_ad(tau),   xi = xi0 + u,

integrated with N classic RK4 steps. The Newton variable is Lambda(0); the
reported unknown is lambda = C u(0) = Lambda(0) - Lambda_ad(tau). Everything
here builds CasADi functions; compiling and calling them lives in
``crhil.model.compiled``.

Packed parameter vector ``P`` (length 13 + 9 * n_obstacles):
``[C diag (6), tendon offset r_t (1), tip wrench world (6), obstacles...]``
with each obstacle ``[start (3), end (3), a, b, k]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca

from crhil.model.parameters import OBSTACLE_WIDTH, TENDON_ANGLES_RAD

ROBOT_WIDTH = 13
# n-hat regulariser near the obstacle centre/segment (DESIGN: eta <= 1e-5 m).
FIELD_ETA_M = 1e-6
# State: p (3), R (9, column-major), Lambda (6), clearance (1), tendon lengths (4).
# Two crossings of one step closer than this (fraction of the step) are one
# crossing point for the split points' derivative (``_split_motion``); the
# kink there is O(h^4) |theta_A - theta_B|, nothing at this distance.
TIE_THETA = 1e-9
N_CORE = 18


@dataclass(frozen=True, slots=True)
class Layout:
    """Sizes that select one compiled model."""

    n_steps: int
    n_obstacles: int
    tip_wrench: bool = False
    # Split the steps that cross a field boundary (``_boundary_step``);
    # False is the plain uniform grid, kept to measure against.
    split_boundaries: bool = True

    @property
    def pose_dependent(self) -> bool:
        """Whether the wrench equations or the residual depend on p and R."""
        return self.n_obstacles > 0 or self.tip_wrench

    @property
    def n_params(self) -> int:
        return ROBOT_WIDTH + OBSTACLE_WIDTH * self.n_obstacles


def _hat(w: ca.SX) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]),
        ca.horzcat(w[2], 0, -w[0]),
        ca.horzcat(-w[1], w[0], 0),
    )


def tendon_offsets(r_t: ca.SX) -> list[ca.SX]:
    """Body-frame tendon positions r_i in the cross-section, each (3,) [m]."""
    return [
        ca.vertcat(r_t * math.cos(a), r_t * math.sin(a), 0) for a in TENDON_ANGLES_RAD
    ]


def tendon_tensions(tau: ca.SX) -> list[ca.SX]:
    """T = (max(tau1,0), max(tau2,0), max(-tau1,0), max(-tau2,0)) [N]."""
    return [ca.fmax(tau[0], 0), ca.fmax(tau[1], 0), ca.fmax(-tau[0], 0), ca.fmax(-tau[1], 0)]


def actuation_wrench(tau: ca.SX, r_t: ca.SX) -> ca.SX:
    """Lambda_ad = sum_i T_i [r_i x e3; e3], shape (6,) (parallel routing)."""
    e3 = ca.DM([0, 0, 1])
    total = ca.SX.zeros(6)
    for t, r in zip(tendon_tensions(tau), tendon_offsets(r_t), strict=True):
        total += t * ca.vertcat(ca.cross(r, e3), e3)
    return total


def _field_force(p: ca.SX, obstacle: ca.SX, mode: ca.SX | None = None) -> tuple[ca.SX, ca.SX]:
    """World-frame force per unit length (3,) [N/m] and clearance d - a [m].

    ``mode`` (2,) = (w_auto, w_inside) weighs the depth as
    w_auto max(b - d, 0) + w_inside (b - d): (1, 0) is the field itself; a
    sub-step that ends or starts on this field's boundary (see
    ``_boundary_step``) forces its side with (0, 1) inside or (0, 0) outside,
    so no RK4 stage near the boundary sees the other branch.
    """
    a_pt, b_pt = obstacle[0:3], obstacle[3:6]
    radius, field_radius, k = obstacle[6], obstacle[7], obstacle[8]
    ab = b_pt - a_pt
    # A sphere has ab = 0: the tiny denominator term then gives t = 0, q = a.
    t = ca.dot(p - a_pt, ab) / (ca.dot(ab, ab) + 1e-30)
    t = ca.fmin(ca.fmax(t, 0), 1)
    diff = p - (a_pt + t * ab)
    dist = ca.sqrt(ca.dot(diff, diff) + FIELD_ETA_M**2)
    if mode is None:
        depth = ca.fmax(field_radius - dist, 0)
    else:
        depth = mode[0] * ca.fmax(field_radius - dist, 0) + mode[1] * (field_radius - dist)
    return k * depth * diff / dist, dist - radius


def _field(
    p: ca.SX, params: ca.SX, layout: Layout, modes: ca.SX | None = None
) -> tuple[ca.SX, ca.SX]:
    """Total world-frame field force (3,) [N/m] and least clearance [m] at p.

    ``modes`` (2 n_obstacles,): each obstacle's ``_field_force`` mode.
    """
    f_world = ca.SX.zeros(3)
    clearance = ca.SX(1.0)
    for j in range(layout.n_obstacles):
        start = ROBOT_WIDTH + OBSTACLE_WIDTH * j
        mode = None if modes is None else modes[2 * j : 2 * j + 2]
        f, c = _field_force(p, params[start : start + OBSTACLE_WIDTH], mode)
        f_world += f
        clearance = ca.fmin(clearance, c)
    return f_world, clearance


def _strains(x: ca.SX, tau: ca.SX, params: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """R (3, 3), Lambda (6,), w, v (3,) each, m, n (3,) each at state ``x``."""
    rot = ca.reshape(x[3:12], 3, 3)
    lam = x[12:18]
    u = (lam - actuation_wrench(tau, params[6])) / params[0:6]
    return rot, lam, u[0:3], ca.DM([0, 0, 1]) + u[3:6], lam[0:3], lam[3:6]


def _close_clearance(x: ca.SX, x_next: ca.SX, c0: ca.SX, params: ca.SX, layout: Layout) -> None:
    """Running minimum of the clearance over every node; the last step adds the tip."""
    if layout.n_obstacles:
        _, c1 = _field(x_next[0:3], params, layout)
        x_next[N_CORE] = ca.fmin(ca.fmin(x[N_CORE], c0), c1)
    else:
        x_next[N_CORE] = x[N_CORE]


def _rhs(
    x: ca.SX, tau: ca.SX, params: ca.SX, layout: Layout, with_tendons: bool,
    modes: ca.SX | None = None,
) -> tuple[ca.SX, ca.SX]:
    """d/dsigma of the 23-state vector, and the clearance at this point.

    Without ``with_tendons`` the tendon-length rates are left at zero: the
    residual never needs them, and they cost four square roots per stage.
    """
    rot, _, w, v, m, n = _strains(x, tau, params)
    r_t = params[6]
    length = tau[2]
    f_world, clearance = _field(x[0:3], params, layout, modes)
    f_body = rot.T @ f_world

    dp = rot @ v
    drot = rot @ _hat(w)
    dm = -ca.cross(w, m) - ca.cross(v, n)
    dn = -ca.cross(w, n) - f_body
    if with_tendons:
        dell = ca.vertcat(*[ca.norm_2(v + ca.cross(w, r)) for r in tendon_offsets(r_t)])
    else:
        dell = ca.SX.zeros(4)
    dx = length * ca.vertcat(dp, ca.reshape(drot, 9, 1), dm, dn, 0, dell)
    return dx, clearance


def _rk4(
    x: ca.SX, tau: ca.SX, params: ca.SX, layout: Layout, with_tendons: bool, h: ca.SX | float,
    modes: ca.SX | None = None,
) -> ca.SX:
    """One RK4 step of length ``h`` (in sigma) of the state; the clearance
    state takes a running min."""
    k1, c0 = _rhs(x, tau, params, layout, with_tendons, modes)
    k2, _ = _rhs(x + 0.5 * h * k1, tau, params, layout, with_tendons, modes)
    k3, _ = _rhs(x + 0.5 * h * k2, tau, params, layout, with_tendons, modes)
    k4, _ = _rhs(x + h * k3, tau, params, layout, with_tendons, modes)
    x_next = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    _close_clearance(x, x_next, c0, params, layout)
    return x_next


def _crossings(layout: Layout) -> ca.Function:
    """(x0[23], x1[23], tau, P) -> theta (n_obstacles,), inside0 (n_obstacles,).

    theta_j is where in the step x0 -> x1 the rod crosses obstacle j's field
    boundary d = b, as a fraction of the step (2 when the two nodes lie on
    one side of it); inside0_j is 1 when x0 is inside that field.

    The field force is continuous at d = b but its derivative jumps, which
    costs RK4 its order in the step that contains the crossing (uniform
    steps then need 64 to stay under 1 um at the tip). Splitting that step
    at every crossing restores 4th order (``_boundary_step``). g(theta) =
    d - b is modelled by the cubic Hermite through g and its slope
    n . dp/dsigma at both nodes; its root (three Newton steps from the chord
    root) is within O(h^4) of the true crossing. A step that enters and
    leaves one field without either node inside (a graze shallower than one
    step) is not split.
    """
    x0 = ca.SX.sym("x0", N_CORE + 5)
    x1 = ca.SX.sym("x1", N_CORE + 5)
    tau = ca.SX.sym("tau", 3)
    params = ca.SX.sym("P", layout.n_params)
    step_len = tau[2] / layout.n_steps
    rot0, _, _, v0, _, _ = _strains(x0, tau, params)
    rot1, _, _, v1, _, _ = _strains(x1, tau, params)
    # dp / d(fraction of the step) at both nodes
    slope_p0, slope_p1 = step_len * (rot0 @ v0), step_len * (rot1 @ v1)
    thetas, inside0 = [], []
    for j in range(layout.n_obstacles):
        ob = params[ROBOT_WIDTH + OBSTACLE_WIDTH * j : ROBOT_WIDTH + OBSTACLE_WIDTH * (j + 1)]
        g0, n0 = _boundary_gap(x0[0:3], ob)
        g1, n1 = _boundary_gap(x1[0:3], ob)
        s0, s1 = ca.dot(n0, slope_p0), ca.dot(n1, slope_p1)
        # Cubic Hermite g(t) = g0 + s0 t + c2 t^2 + c3 t^3 through both ends.
        c2 = 3 * (g1 - g0) - 2 * s0 - s1
        c3 = 2 * (g0 - g1) + s0 + s1
        th = g0 / (g0 - g1 + 1e-300)
        for _ in range(3):
            slope = s0 + th * (2 * c2 + 3 * c3 * th)
            nxt = th - (g0 + th * (s0 + th * (c2 + c3 * th))) / ca.if_else(ca.fabs(slope) > 0, slope, 1.0)
            th = ca.if_else(ca.logic_and(nxt > 0, nxt < 1), nxt, th)
        thetas.append(ca.if_else(g0 * g1 < 0, th, 2.0))
        inside0.append(g0 < 0)
    return ca.Function("crossings", [x0, x1, tau, params], [ca.vertcat(*thetas), ca.vertcat(*inside0)])


def _schedule(layout: Layout, n_crossings: int, later_first: bool = False) -> ca.Function:
    """(theta (n,), inside0 (n,)) -> bounds (k + 2,), modes (2 n, k + 1),
    select (k, n) for a step with k = ``n_crossings`` crossings (see
    ``_crossings``); select picks each inner bound's theta.

    The crossings are ordered by rank (ties broken by obstacle index, the
    higher index first with ``later_first``), and the sub-step between
    bounds i and i + 1 holds each crossed field on the side it has there:
    x0's side up to its own crossing, the other side after it (modes of
    ``_field_force``); fields not crossed in the step keep their own
    max(b - d, 0). Bound i + 1 is the theta of rank i, so its derivative is
    that theta's, ties included: when two crossings coincide (the symmetric
    double crossing of a slot) the zero-length sub-step between them, an
    exact identity of RK4, still holds the first crossed field on its far
    side and the second on its near side, so moving either split point
    changes the end by that field's own jump. The step is continuous when
    two crossings swap order; its derivative is not quite (see
    ``_split_motion``).
    """
    n = layout.n_obstacles
    theta = ca.SX.sym("theta", n)
    inside = ca.SX.sym("inside0", n)

    def ahead(i: int, j: int) -> ca.SX:  # obstacle i's crossing is ordered before j's
        return theta[i] <= theta[j] if (i < j) != later_first else theta[i] < theta[j]

    rank = [sum((ahead(i, j) for i in range(n) if i != j), ca.SX(0.0)) for j in range(n)]
    ends = [sum((ca.if_else(rank[j] == r, ca.fmin(theta[j], 1.0), 0.0) for j in range(n)), ca.SX(0.0))
            for r in range(n_crossings)]
    bounds = [ca.SX(0.0), *ends, ca.SX(1.0)]
    columns = []
    for i in range(n_crossings + 1):
        col = []
        for j in range(n):
            crossed = theta[j] < 1
            held = ca.if_else(rank[j] >= i, inside[j], 1 - inside[j])
            col += [1 - crossed, crossed * held]
        columns.append(ca.vertcat(*col))
    # select[r, j] = 1 when bound r + 1 is theta_j: d bounds = select d theta
    select = ca.vertcat(*[ca.horzcat(*[ca.logic_and(rank[j] == r, theta[j] < 1) for j in range(n)])
                          for r in range(n_crossings)])
    return ca.Function(f"schedule{n_crossings}{'_later' if later_first else ''}", [theta, inside],
                       [ca.vertcat(*bounds), ca.horzcat(*columns), select])


def _sub_steps(plain: ca.Function, aug: ca.SX | ca.MX, tau: ca.SX | ca.MX, params: ca.SX | ca.MX,
               bounds: ca.SX | ca.MX, modes: ca.SX | ca.MX, h: float) -> ca.SX | ca.MX:
    """The sub-steps of one split step, from ``_schedule``'s bounds and modes."""
    for i in range(modes.shape[1]):
        aug = plain(aug, tau, params, (bounds[i + 1] - bounds[i]) * h, modes[:, i])
    return aug


def _boundary_gap(p: ca.SX, obstacle: ca.SX) -> tuple[ca.SX, ca.SX]:
    """d - b [m] at p for one obstacle, and the unit direction of grad d (3,)."""
    a_pt, b_pt = obstacle[0:3], obstacle[3:6]
    ab = b_pt - a_pt
    t = ca.fmin(ca.fmax(ca.dot(p - a_pt, ab) / (ca.dot(ab, ab) + 1e-30), 0), 1)
    diff = p - (a_pt + t * ab)
    dist = ca.sqrt(ca.dot(diff, diff) + FIELD_ETA_M**2)
    return dist - obstacle[7], diff / dist


def _boundary_step(
    layout: Layout, n_aug: int, plain: ca.Function, name: str,
    motion: Callable[[int], ca.Function] | None = None,
) -> ca.Function:
    """(aug[n_aug], tau, P) -> aug after one step of 1 / N, split at every
    field boundary it crosses (see ``_crossings``).

    ``plain(aug, tau, P, h, modes)`` is one RK4 step of length h whose first
    23 rows are the state. The trial step (the fields as they are) is kept
    when it crosses nothing; a step with k crossings is redone as k + 1
    sub-steps between the ordered crossings, each holding every crossed
    field on its own side (``_schedule``), so no RK4 stage sees a kink.
    Only the (few) steps with a crossing pay for that, by a real branch in
    the generated code, one per crossing count. ``motion(k)(aug, trial, tau,
    P)`` adds to the sensitivity rows of a k-crossing step the motion of its
    split points (see ``_variational_step``).
    """
    aug = ca.MX.sym("x", n_aug)
    tau = ca.MX.sym("tau", 3)
    params = ca.MX.sym("P", layout.n_params)
    h = 1.0 / layout.n_steps
    n_obs = layout.n_obstacles
    as_is = ca.DM([1.0, 0.0] * n_obs)
    trial = plain(aug, tau, params, h, as_is)
    if not (n_obs and layout.split_boundaries):
        return ca.Function(name, [aug, tau, params], [trial])
    theta, inside = _crossings(layout)(aug[0 : N_CORE + 5], trial[0 : N_CORE + 5], tau, params)
    n_crossed = ca.sum1(theta < 1)
    a_in, t_in = ca.MX.sym("a", n_aug), ca.MX.sym("t", n_aug)
    th_in, ins_in = ca.MX.sym("theta", n_obs), ca.MX.sym("inside0", n_obs)
    tau_in, p_in = ca.MX.sym("tau", 3), ca.MX.sym("P", layout.n_params)
    ins = [a_in, t_in, th_in, ins_in, tau_in, p_in]
    branches = [ca.Function(f"{name}_keep", ins, [t_in])]
    for k in range(1, n_obs + 1):
        bounds, modes, _ = _schedule(layout, k)(th_in, ins_in)
        out = _sub_steps(plain, a_in, tau_in, p_in, bounds, modes, h)
        if motion is not None:
            moved = motion(k)(a_in, t_in, tau_in, p_in)
            out = ca.vertcat(out[0 : N_CORE + 5], out[N_CORE + 5 :] + moved)
        branches.append(ca.Function(f"{name}_split{k}", ins, [out]))
    # conditional's index: the crossing count; the last branch is the default
    switch = ca.Function.conditional(f"{name}_switch", branches[:-1], branches[-1])
    out = switch(n_crossed, aug, trial, theta, inside, tau, params)
    near = ca.Function(f"{name}_near", [aug, tau, params], [out])
    # Far from every field (no stage can reach one) the force and its
    # Jacobian are exactly zero: a step without them gives the same numbers
    # at a fraction of the cost (the sparse sensitivities of an untouched
    # obstacle), and needs no trial.
    a_sx, tau_sx, p_sx = ca.SX.sym("a", n_aug), ca.SX.sym("tau", 3), ca.SX.sym("P", layout.n_params)
    free = ca.Function(f"{name}_free", [a_sx, tau_sx, p_sx],
                       [plain(a_sx, tau_sx, p_sx, h, ca.DM.zeros(2 * n_obs))])
    far_switch = ca.Function.conditional(f"{name}_far", [near], free)
    far = _far_from_fields(layout)(aug[0 : N_CORE + 5], tau, params)
    return ca.Function(name, [aug, tau, params], [far_switch(far, aug, tau, params)])


def _far_from_fields(layout: Layout) -> ca.Function:
    """(x[23], tau, P) -> 1 when every obstacle's field is more than 1.5 step
    lengths from the node (so no RK4 stage of the step can reach it), else 0."""
    x = ca.SX.sym("x", N_CORE + 5)
    tau = ca.SX.sym("tau", 3)
    params = ca.SX.sym("P", layout.n_params)
    _, _, _, v, _, _ = _strains(x, tau, params)
    margin = 1.5 * tau[2] / layout.n_steps * ca.norm_2(v)
    far = ca.SX(1.0)
    for j in range(layout.n_obstacles):
        ob = params[ROBOT_WIDTH + OBSTACLE_WIDTH * j : ROBOT_WIDTH + OBSTACLE_WIDTH * (j + 1)]
        gap, _ = _boundary_gap(x[0:3], ob)
        far = ca.logic_and(far, gap > margin)
    # conditional's index: 0 selects the near branch, anything else the free one
    return ca.Function("far_from_fields", [x, tau, params], [far])


def _rk4_step(layout: Layout, with_tendons: bool = True) -> ca.Function:
    """(x[23], tau, P) -> x after one node-to-node step (1 / N of the rod)."""
    x = ca.SX.sym("x", N_CORE + 5)
    tau = ca.SX.sym("tau", 3)
    params = ca.SX.sym("P", layout.n_params)
    h = ca.SX.sym("h")
    modes = ca.SX.sym("modes", 2 * layout.n_obstacles)
    plain = ca.Function(
        "rk4", [x, tau, params, h, modes], [_rk4(x, tau, params, layout, with_tendons, h, modes)]
    )
    return _boundary_step(layout, N_CORE + 5, plain, "rk4_step")


def _field_and_jacobian(layout: Layout) -> ca.Function:
    """(p, P, modes) -> field force f (3,) and its exact Jacobian df/dp (3, 3)."""
    p = ca.SX.sym("p", 3)
    params = ca.SX.sym("P", layout.n_params)
    modes = ca.SX.sym("modes", 2 * layout.n_obstacles)
    f_world, _ = _field(p, params, layout, modes)
    return ca.Function("field", [p, params, modes], [f_world, ca.jacobian(f_world, p)])


def _variational_rhs(
    x: ca.SX, sens: ca.SX, tau: ca.SX, dtau: ca.DM | ca.SX, params: ca.SX, layout: Layout,
    with_tendons: bool, modes: ca.SX,
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """State rate, and the rate of the sensitivities in Lie-algebra form.

    Rows of ``sens`` (pose-dependent layouts): the body-frame pose variation
    delta zeta = g^-1 delta g = [d theta (3); d p_b (3)], then d Lambda (6),
    then (with tendons) d tendon lengths (4). Without obstacles or tip wrench
    Lambda never sees the pose, so only d Lambda (and d lengths) are kept.
    Column j is the direction whose actuation change is ``dtau[:, j]``.
    The variational equations, in sigma = s / l:
        d zeta' = l (d xi - ad_xi d zeta) + dl xi
        d Lambda' = l (ad_xi^T d Lambda + ad_dxi^T Lambda - d W) + dl (ad_xi^T Lambda - W)
    with d xi = C^-1 (d Lambda - D Lambda_ad d tau) and
    d W = [0; -d theta x f_b + R^T Df R d p_b]. A 3-row rotation variation
    replaces the 9 rows of d R: half the work of differentiating the RK4 map.
    """
    dx, clearance = _rhs(x, tau, params, layout, with_tendons, modes)
    rot, lam, w, v, m, n = _strains(x, tau, params)
    c_diag = params[0:6]
    r_t = params[6]
    length = tau[2]
    n_dirs = sens.shape[1]
    pose = layout.pose_dependent
    k = 6 if pose else 0
    d_lam = sens[k : k + 6, :]
    dl = dtau[2, :]
    jac_ad = ca.jacobian(actuation_wrench(tau, r_t), tau)
    d_u = (d_lam - jac_ad @ dtau) / ca.repmat(c_diag, 1, n_dirs)
    d_w, d_v = d_u[0:3, :], d_u[3:6, :]
    hat_w, hat_v, hat_m, hat_n = _hat(w), _hat(v), _hat(m), _hat(n)
    d_m, d_n = d_lam[0:3, :], d_lam[3:6, :]
    # ad_xi^T dLambda + ad_dxi^T Lambda:  m-part  -w x dm - v x dn - dw x m - dv x n
    adm = -hat_w @ d_m - hat_v @ d_n + hat_m @ d_w + hat_n @ d_v
    adn = -hat_w @ d_n + hat_n @ d_w
    rate_m = -ca.cross(w, m) - ca.cross(v, n)
    rate_n = -ca.cross(w, n)
    rows = []
    if pose:
        d_th, d_pb = sens[0:3, :], sens[3:6, :]
        f_world, f_jac = _field_and_jacobian(layout)(x[0:3], params, modes)
        f_body = rot.T @ f_world
        stiff = rot.T @ f_jac @ rot
        d_fb = _hat(f_body) @ d_th + stiff @ d_pb
        rows.append(length * (d_w - hat_w @ d_th) + w @ dl)
        rows.append(length * (d_v - hat_v @ d_th - hat_w @ d_pb) + v @ dl)
        rate_n = rate_n - f_body
        adn = adn - d_fb
    rows.append(length * adm + rate_m @ dl)
    rows.append(length * adn + rate_n @ dl)
    if with_tendons:
        for r in tendon_offsets(r_t):
            t_vec = v + ca.cross(w, r)
            speed = ca.norm_2(t_vec)
            d_t = d_v - _hat(r) @ d_w  # d(w x r) = dw x r = -r x dw
            rows.append(length * (t_vec.T / speed) @ d_t + speed * dl)
    return dx, ca.vertcat(*rows), clearance


def _variational_step(
    layout: Layout, dtau: ca.DM, with_tendons: bool
) -> tuple[ca.Function, int]:
    """One RK4 step of the state and its Lie-algebra sensitivities (see
    ``_variational_rhs``); returns the step and the number of sensitivity rows.

    The sensitivities are advanced with the same RK4 stages (the same stage
    states), which makes them the derivative of the discrete map itself, kinks
    of the field boundary included. Integrating them on a coarser grid was
    tried: 20 % cheaper, but 2 % off near the kinks.

    At a split step (``_boundary_step``) each sub-step holds the crossed
    fields on their sides, and every split point theta_j moves with both
    nodes and with tau. Their motion enters the sensitivities as
    (d x_end / d theta) d theta (``_split_motion``), d theta from the
    crossing function's gradient and the start and trial sensitivities. Measured on scenario 2 (F_lambda, F_tau against
    CasADi AD of the residual): without the held sides and without the term
    F_lambda was 2 % off and Newton converged linearly; with the term alone
    F_tau's length column was 1 % off (the term cancels a large one); with
    the sides alone 80 % off (that column is a strong cancellation along
    the rod and the small motion term still matters).
    """
    n_dirs = dtau.shape[1]
    n_rows = (6 if layout.pose_dependent else 0) + 6 + (4 if with_tendons else 0)
    x = ca.SX.sym("x", N_CORE + 5)
    sens = ca.SX.sym("S", n_rows, n_dirs)
    tau = ca.SX.sym("tau", 3)
    params = ca.SX.sym("P", layout.n_params)
    h = ca.SX.sym("h")
    modes = ca.SX.sym("modes", 2 * layout.n_obstacles)

    def f(xx: ca.SX, ss: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        return _variational_rhs(xx, ss, tau, dtau, params, layout, with_tendons, modes)

    k1, s1, c0 = f(x, sens)
    k2, s2, _ = f(x + 0.5 * h * k1, sens + 0.5 * h * s1)
    k3, s3, _ = f(x + 0.5 * h * k2, sens + 0.5 * h * s2)
    k4, s4, _ = f(x + h * k3, sens + h * s3)
    x_next = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    s_next = sens + (h / 6.0) * (s1 + 2 * s2 + 2 * s3 + s4)
    _close_clearance(x, x_next, c0, params, layout)
    aug = ca.vertcat(x, ca.vec(sens))
    aug_next = ca.vertcat(x_next, ca.vec(s_next))
    plain = ca.Function("var_rk4", [aug, tau, params, h, modes], [aug_next])
    state_plain = ca.Function(
        "rk4", [x, tau, params, h, modes], [_rk4(x, tau, params, layout, with_tendons, h, modes)]
    )

    def motion(n_crossings: int) -> ca.Function:
        return _split_motion(layout, state_plain, n_crossings, n_rows, dtau, with_tendons)

    return _boundary_step(layout, aug.shape[0], plain, "var_step", motion), n_rows


def _split_motion(
    layout: Layout, state_plain: ca.Function, n_crossings: int, n_rows: int, dtau: ca.DM,
    with_tendons: bool,
) -> ca.Function:
    """(aug, trial, tau, P) -> the split points' motion in the sensitivity
    rows of a step with ``n_crossings`` crossings, vec (n_rows x dirs).

    Every split point theta_j is a function of the step's start, its trial
    end and tau (``_crossings``); the sub-steps' end moves by
    (d x_end / d theta) d theta, d theta from those three sensitivities.

    Where two crossings coincide the step has a kink: RK4 sub-steps do not
    commute, so the end depends on |theta_A - theta_B| at O(h^4) (on the
    passage's slot, a relative 8e-4 of one entry of a step's Jacobian).
    There d x_end / d theta is the mean of both orders' (each order's is
    taken exactly; away from ties they are one and the same, and only one
    is computed): the mean of the one-sided derivatives, which is what
    central differences see, and the only choice that keeps a
    mirror-symmetric rod's Jacobian symmetric. The derivative is taken in
    the k inner bounds, not in every obstacle's theta (k <= n columns).
    """
    n_state, n_dirs, k = N_CORE + 5, dtau.shape[1], n_crossings
    n_aug = n_state + n_rows * n_dirs
    a_in, t_in = ca.SX.sym("a", n_aug), ca.SX.sym("t", n_aug)
    tau, params = ca.SX.sym("tau", 3), ca.SX.sym("P", layout.n_params)
    x0, x1 = a_in[0:n_state], t_in[0:n_state]
    theta, inside = _crossings(layout)(x0, x1, tau, params)
    s0 = ca.reshape(a_in[n_state:], n_rows, n_dirs)
    s1 = ca.reshape(t_in[n_state:], n_rows, n_dirs)
    d_theta = (
        ca.jacobian(theta, x0) @ _full_sensitivity(x0, s0, layout, with_tendons)
        + ca.jacobian(theta, x1) @ _full_sensitivity(x1, s1, layout, with_tendons)
        + ca.jacobian(theta, tau) @ dtau
    )
    # The sub-steps' end as a function of the k inner bounds (the modes fixed).
    inner = ca.SX.sym("bounds", k)
    held = ca.SX.sym("modes", 2 * layout.n_obstacles, k + 1)
    ends = _sub_steps(state_plain, x0, tau, params, ca.vertcat(0, inner, 1), held,
                      1.0 / layout.n_steps)
    chain = ca.Function("chain", [inner, held, a_in, tau, params], [ends, ca.jacobian(ends, inner)])

    def motion(orders: tuple[bool, ...]) -> ca.SX:
        total = ca.SX.zeros(n_rows, n_dirs)
        for later_first in orders:
            bounds, modes, select = _schedule(layout, k, later_first)(theta, inside)
            x_end, x_end_b = chain(bounds[1 : k + 1], modes, a_in, tau, params)
            move = ca.horzcat(*[_lie_rows(x_end, x_end_b[:, r], with_tendons) for r in range(k)])
            total += (move @ (select @ d_theta)) / len(orders)
        return ca.vec(total)

    ins = [a_in, t_in, tau, params]
    single = ca.Function(f"var_step_motion{k}", ins, [motion((False,))])
    if k < 2:
        return single
    mean = ca.Function(f"var_step_motion{k}_tie", ins, [motion((False, True))])
    ties = ca.Function(f"var_step_ties{k}", ins, [_any_tie(theta)])
    a_mx, t_mx = ca.MX.sym("a", n_aug), ca.MX.sym("t", n_aug)
    tau_mx, p_mx = ca.MX.sym("tau", 3), ca.MX.sym("P", layout.n_params)
    pick = ca.Function.conditional(f"var_step_motion{k}_pick", [single], mean)
    return ca.Function(
        f"var_step_motion{k}_any", [a_mx, t_mx, tau_mx, p_mx],
        [pick(ties(a_mx, t_mx, tau_mx, p_mx), a_mx, t_mx, tau_mx, p_mx)],
    )


def _any_tie(theta: ca.SX) -> ca.SX:
    """1 when two crossings of one step share a theta (see ``_split_motion``).

    Share within ``TIE_THETA``: the mirror-symmetric crossings of a slot are
    computed on mirrored coordinates, which the compiled code (fused
    multiply-adds) may round apart by a few ulps.
    """
    n = theta.shape[0]
    tie = ca.SX(0.0)
    for i in range(n):
        for j in range(i + 1, n):
            close = ca.fabs(theta[i] - theta[j]) <= TIE_THETA
            tie = ca.logic_or(tie, ca.logic_and(close, theta[i] < 1))
    return tie


def _lie_rows(x: ca.SX, dx: ca.SX, with_tendons: bool) -> ca.SX:
    """A variation of the 23 stored states -> the sensitivity rows of a
    pose-dependent layout: [d theta = vee(R^T d R); d p_b = R^T d p; d Lambda; d lengths]."""
    rot = ca.reshape(x[3:12], 3, 3)
    w = rot.T @ ca.reshape(dx[3:12], 3, 3)
    d_th = 0.5 * ca.vertcat(w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1])
    rows = [d_th, rot.T @ dx[0:3], dx[12:18]]
    if with_tendons:
        rows.append(dx[N_CORE + 1 : N_CORE + 5])
    return ca.vertcat(*rows)


def _full_sensitivity(x_end: ca.MX | ca.SX, s_rows: ca.MX | ca.SX, layout: Layout,
                      with_tendons: bool) -> ca.MX | ca.SX:
    """Lie-algebra sensitivities at the tip -> sensitivities of the 23 stored
    states (d p = R d p_b, d R = R hat(d theta)), for the residual's chain rule."""
    n_dirs = s_rows.shape[1]
    zeros = type(s_rows).zeros(1, n_dirs)
    full = [zeros] * (N_CORE + 5)
    k = 0
    if layout.pose_dependent:
        rot = ca.reshape(x_end[3:12], 3, 3)
        d_th, d_pb = s_rows[0:3, :], s_rows[3:6, :]
        d_p = rot @ d_pb
        for i in range(3):
            full[i] = d_p[i, :]
        # column c of d R = R hat(d theta) e_c = R (d theta x e_c) = -R hat(e_c) d theta
        for c in range(3):
            e = [0.0, 0.0, 0.0]
            e[c] = 1.0
            col = -rot @ _hat_dm(e) @ d_th
            for i in range(3):
                full[3 + 3 * c + i] = col[i, :]
        k = 6
    for i in range(6):
        full[12 + i] = s_rows[k + i, :]
    if with_tendons:
        for i in range(4):
            full[N_CORE + 1 + i] = s_rows[k + 6 + i, :]
    return ca.vertcat(*full)


def _hat_dm(e: list[float]) -> ca.DM:
    return ca.DM([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])


def _initial_state(lam0: ca.MX) -> ca.MX:
    eye = ca.DM.eye(3)
    return ca.vertcat(ca.DM.zeros(3), ca.reshape(eye, 9, 1), lam0, 1.0, ca.DM.zeros(4))


def _tip_residual(layout: Layout) -> ca.Function:
    """F = Lambda(l) - W+(g(l)) and dF/dx(l); the tip wrench is world-frame."""
    x_end = ca.SX.sym("x", N_CORE + 5)
    params = ca.SX.sym("P", layout.n_params)
    rot = ca.reshape(x_end[3:12], 3, 3)
    w_plus = params[7:13]
    res = x_end[12:18] - ca.vertcat(rot.T @ w_plus[0:3], rot.T @ w_plus[3:6])
    return ca.Function("tip_residual", [x_end, params], [res, ca.jacobian(res, x_end)])


def _integrate(layout: Layout, step: ca.Function, aug0: ca.MX, tau: ca.MX, params: ca.MX) -> ca.MX:
    """Final augmented state after N steps (a C loop, not unrolled code)."""
    loop = step.mapaccum("steps", layout.n_steps)
    traj = loop(aug0, ca.repmat(tau, 1, layout.n_steps), ca.repmat(params, 1, layout.n_steps))
    return traj[:, -1]


def build_functions(layout: Layout) -> list[ca.Function]:
    """All CasADi functions of one model layout.

    - ``fj(L0[6], tau[3], P) -> F[6], J_L[6x6], tip[12], clear[1]``: residual
      and its Jacobian in Lambda(0); tip = p(l) (3) and R(l) column-major (9);
      clear = min over the backbone of (d - a) over all obstacles [m].
    - ``fe(L0[6], tau[3], P) -> F[6], tip[12], clear[1]``: the residual alone.
    - ``fjt(lam[6], tau[3], P) -> F[6], F_lam[6x6], F_tau[6x3], tip[12], clear[1]``:
      the manifold Jacobian in the reported variables (lambda, tau).
    - ``measure(lam[6], tau[3], P) -> F[6], J_F[6x9], e[4], J_e[4x9], tip[12]``:
      tendon excursions e_i = (tendon path length - l) [m] with their exact
      Jacobian in (lambda, tau), for the estimator and the emulator.
    - ``shape(L0[6], tau[3], P) -> X[23 x (N+1)]``: the state at every node.
    """
    n_state = N_CORE + 5
    lam0 = ca.MX.sym("L0", 6)
    tau = ca.MX.sym("tau", 3)
    params = ca.MX.sym("P", layout.n_params)
    r_t_mx = params[6]

    def lambda_ad_mx(t: ca.MX) -> ca.MX:
        t_sx = ca.SX.sym("t", 3)
        r_sx = ca.SX.sym("r")
        f = ca.Function("lam_ad", [t_sx, r_sx], [actuation_wrench(t_sx, r_sx)])
        return f(t, r_t_mx)

    def lambda_ad_jac_mx(t: ca.MX) -> ca.MX:
        t_sx = ca.SX.sym("t", 3)
        r_sx = ca.SX.sym("r")
        jac = ca.jacobian(actuation_wrench(t_sx, r_sx), t_sx)
        return ca.Function("lam_ad_jac", [t_sx, r_sx], [jac])(t, r_t_mx)

    residual = _tip_residual(layout)

    def propagate(
        x0: ca.MX, seed_lam: ca.MX | ca.DM, dtau: ca.DM, with_tendons: bool
    ) -> tuple[ca.MX, ca.MX]:
        """x(l) and the full (23 x dirs) sensitivity at the tip.

        ``seed_lam`` (6 x dirs) is d Lambda(0) per direction, ``dtau`` (3 x dirs)
        its actuation change; the base pose never varies.
        """
        step, n_rows = _variational_step(layout, dtau, with_tendons)
        k = 6 if layout.pose_dependent else 0
        n_dirs = dtau.shape[1]
        seed = ca.vertcat(ca.MX.zeros(k, n_dirs), seed_lam, ca.MX.zeros(n_rows - k - 6, n_dirs))
        aug0 = ca.vertcat(x0, ca.vec(seed))
        end = _integrate(layout, step, aug0, tau, params)
        x_end = end[0:n_state]
        s_rows = ca.reshape(end[n_state:], n_rows, n_dirs)
        return x_end, _full_sensitivity(x_end, s_rows, layout, with_tendons)

    # fj: sensitivities in Lambda(0) only (Newton).
    x_end, s_end = propagate(_initial_state(lam0), ca.DM.eye(6), ca.DM.zeros(3, 6), False)
    res, dres = residual(x_end, params)
    fj = ca.Function(
        "fj",
        [lam0, tau, params],
        [res, dres @ s_end, x_end[0:12], x_end[N_CORE]],
        ["L0", "tau", "P"],
        ["F", "J", "tip", "clear"],
    )

    # fe: the residual alone (quasi-Newton iterations).
    step = _rk4_step(layout, with_tendons=False)
    x_end = _integrate(layout, step, _initial_state(lam0), tau, params)
    res, _ = residual(x_end, params)
    fe = ca.Function(
        "fe", [lam0, tau, params], [res, x_end[0:12], x_end[N_CORE]],
        ["L0", "tau", "P"], ["F", "tip", "clear"],
    )

    # fjt / measure: sensitivities in (lambda, tau); Lambda(0) = lambda + Lambda_ad(tau).
    lam = ca.MX.sym("lam", 6)
    seed_lt = ca.horzcat(ca.DM.eye(6), lambda_ad_jac_mx(tau))
    dtau_lt = ca.horzcat(ca.DM.zeros(3, 6), ca.DM.eye(3))
    x_lam0 = _initial_state(lam + lambda_ad_mx(tau))
    x_end, s_end = propagate(x_lam0, seed_lt, dtau_lt, False)
    res, dres = residual(x_end, params)
    jac_res = dres @ s_end
    fjt = ca.Function(
        "fjt",
        [lam, tau, params],
        [res, jac_res[:, 0:6], jac_res[:, 6:9], x_end[0:12], x_end[N_CORE]],
        ["lam", "tau", "P"],
        ["F", "F_lam", "F_tau", "tip", "clear"],
    )
    x_end, s_end = propagate(x_lam0, seed_lt, dtau_lt, True)
    res, dres = residual(x_end, params)
    excursion = x_end[N_CORE + 1 : N_CORE + 5] - tau[2]
    jac_exc = s_end[N_CORE + 1 : N_CORE + 5, :] - ca.horzcat(ca.DM.zeros(4, 8), ca.DM.ones(4, 1))
    measure = ca.Function(
        "measure",
        [lam, tau, params],
        [res, dres @ s_end, excursion, jac_exc, x_end[0:12]],
        ["lam", "tau", "P"],
        ["F", "J_F", "e", "J_e", "tip"],
    )

    # shape: every node along the backbone.
    step = _rk4_step(layout)
    loop = step.mapaccum("shape_steps", layout.n_steps)
    x0 = _initial_state(lam0)
    traj = loop(x0, ca.repmat(tau, 1, layout.n_steps), ca.repmat(params, 1, layout.n_steps))
    shape = ca.Function(
        "shape", [lam0, tau, params], [ca.horzcat(x0, traj)], ["L0", "tau", "P"], ["X"]
    )
    lam_ad = ca.Function("lambda_ad", [tau, params], [lambda_ad_mx(tau)], ["tau", "P"], ["L_ad"])
    functions = [fj, fe, fjt, measure, shape, lam_ad]
    if not layout.pose_dependent:
        functions.append(_fj_at_rest(layout))
    return [_dense(f) for f in functions]


def _matrix_power(m: ca.SX, n: int) -> ca.SX:
    """m^n (n >= 1) by repeated squaring."""
    result = None
    while True:
        if n & 1:
            result = m if result is None else result @ m
        n >>= 1
        if not n:
            return result
        m = m @ m


def _fj_at_rest(layout: Layout) -> ca.Function:
    """``fj`` at Lambda(0) = 0 of a layout without obstacles or tip wrench:
    ``fj_rest(tau[3], P) -> F[6], J_L[6x6], tip[12], clear[1]``, the same
    discrete map in closed form.

    With no load, Lambda(0) = 0 is the equilibrium: Lambda stays 0 at every
    RK4 stage, the strains xi = xi0 - C^-1 Lambda_ad(tau) are constant, and
    both the pose g' = g (l xi^) and the sensitivities
    d Lambda' = l [[-w^, -v^], [0, -w^]] d Lambda (``_variational_rhs`` at
    m = n = 0) are linear with constant coefficients. One RK4 step of
    y' = Z y of length h is exactly y -> T(h Z) y with T the degree-4
    Taylor polynomial of exp, so N steps are T(h Z)^N: a few 6x6 and 4x4
    products instead of N variational steps (equal to ``fj`` to rounding).
    """
    assert not layout.pose_dependent
    tau = ca.SX.sym("tau", 3)
    params = ca.SX.sym("P", layout.n_params)
    u = -actuation_wrench(tau, params[6]) / params[0:6]
    w, v = u[0:3], ca.DM([0, 0, 1]) + u[3:6]
    hl = tau[2] / layout.n_steps

    def taylor4(z: ca.SX) -> ca.SX:
        eye = ca.SX.eye(z.shape[0])
        return eye + z @ (eye + z @ (eye + z @ (eye + z / 4) / 3) / 2)

    zeros3 = ca.SX.zeros(3, 3)
    a = ca.vertcat(ca.horzcat(-_hat(w), -_hat(v)), ca.horzcat(zeros3, -_hat(w)))
    sens = _matrix_power(taylor4(hl * a), layout.n_steps)
    twist = ca.vertcat(ca.horzcat(_hat(w), v), ca.SX.zeros(1, 4))
    pose = _matrix_power(taylor4(hl * twist), layout.n_steps)
    x_end = ca.vertcat(pose[0:3, 3], ca.reshape(pose[0:3, 0:3], 9, 1), ca.SX.zeros(6), 1.0,
                       ca.SX.zeros(4))
    res, dres = _tip_residual(layout)(x_end, params)
    jac = dres @ _full_sensitivity(x_end, sens, layout, False)
    return ca.Function("fj_rest", [tau, params], [res, jac, x_end[0:12], x_end[N_CORE]])


def _dense(f: ca.Function) -> ca.Function:
    """The same function with dense outputs: C callers read plain arrays."""
    args = f.mx_in()
    outs = [ca.densify(o) for o in f.call(args)]
    return ca.Function(f.name(), args, outs, f.name_in(), f.name_out())
