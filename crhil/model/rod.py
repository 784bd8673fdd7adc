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

Structure, so that the generated code does not grow with the obstacle
count: every per-obstacle term (the field force and its Jacobian, the
distances, the boundary crossing, the field energy) is an SX kernel of one
obstacle, mapped or folded over the obstacles (a loop in the C); the RK4
stage rate is one SX kernel fed the summed field; a step split at its k
field crossings is one loop over one sub-step (``_sub_step``), run n + 1
times with the sub-steps past k + 1 skipped. Flattening all of this into
one SX expression, as an earlier version did, doubled the code with each
obstacle (22 MB of C for four); this keeps 1.5 MB for sixteen, at a cost of
about 15 % on a contact solve (the kernels' calls).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import casadi as ca

from crhil.model.parameters import OBSTACLE_WIDTH, TENDON_ANGLES_RAD

ROBOT_WIDTH = 13
# n-hat regulariser near the obstacle centre/segment (DESIGN: eta <= 1e-5 m).
FIELD_ETA_M = 1e-6
# State: p (3), R (9, column-major), Lambda (6), clearance (1), tendon lengths (4).
# Two crossings of one step closer than this (fraction of the step) are one
# crossing point for the split points' derivative (``_boundary_step``); the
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


# -- one obstacle ------------------------------------------------------------
# Every per-obstacle term is an SX kernel of one obstacle, called through
# ``map`` over the obstacles (a loop in the generated C). The code therefore
# holds each term once, whatever the obstacle count; only the loop bounds
# change with it.


def _closest(p: ca.SX, obstacle: ca.SX) -> tuple[ca.SX, ca.SX]:
    """p - q (3,) [m] from the closest point q of the obstacle's centre or
    segment, and the regularised distance d = sqrt(|p - q|^2 + eta^2) [m]."""
    a_pt, b_pt = obstacle[0:3], obstacle[3:6]
    ab = b_pt - a_pt
    # A sphere has ab = 0: the tiny denominator term then gives t = 0, q = a.
    t = ca.dot(p - a_pt, ab) / (ca.dot(ab, ab) + 1e-30)
    t = ca.fmin(ca.fmax(t, 0), 1)
    diff = p - (a_pt + t * ab)
    return diff, ca.sqrt(ca.dot(diff, diff) + FIELD_ETA_M**2)


@cache
def _obstacle_force(with_jacobian: bool) -> ca.Function:
    """(p[3], obstacle[9], mode[2]) -> world-frame force per unit length f
    (3,) [N/m] and (with the Jacobian) df/dp (3, 3).

    ``mode`` = (w_auto, w_inside) weighs the depth as
    w_auto max(b - d, 0) + w_inside (b - d): (1, 0) is the field itself; a
    sub-step that ends or starts on this field's boundary (see
    ``_boundary_step``) forces its side with (0, 1) inside or (0, 0) outside,
    so no RK4 stage near the boundary sees the other branch.
    """
    p = ca.SX.sym("p", 3)
    obstacle = ca.SX.sym("ob", OBSTACLE_WIDTH)
    mode = ca.SX.sym("mode", 2)
    field_radius, k = obstacle[7], obstacle[8]
    diff, dist = _closest(p, obstacle)
    depth = mode[0] * ca.fmax(field_radius - dist, 0) + mode[1] * (field_radius - dist)
    force = k * depth * diff / dist
    outs = [force, ca.jacobian(force, p)] if with_jacobian else [force]
    name = "obstacle_force_jac" if with_jacobian else "obstacle_force"
    return ca.Function(name, [p, obstacle, mode], outs)


@cache
def _obstacle_distances() -> ca.Function:
    """(p[3], obstacle[9]) -> clearance d - a [m], gap to the field boundary d - b [m]."""
    p = ca.SX.sym("p", 3)
    obstacle = ca.SX.sym("ob", OBSTACLE_WIDTH)
    _, dist = _closest(p, obstacle)
    return ca.Function("obstacle_distances", [p, obstacle], [dist - obstacle[6], dist - obstacle[7]])


def _obstacles(params: ca.MX, layout: Layout) -> ca.MX:
    """The packed obstacles as a matrix (9, n_obstacles), one column each."""
    return ca.reshape(params[ROBOT_WIDTH:], OBSTACLE_WIDTH, layout.n_obstacles)


@cache
def _field(layout: Layout, with_jacobian: bool) -> ca.Function:
    """(p[3], P, modes[2 n], active[n]) -> total world-frame field force (3,)
    [N/m] and (with the Jacobian) its df/dp (3, 3).

    ``modes`` holds each obstacle's ``_obstacle_force`` mode in turn. One
    kernel adds one obstacle's terms to the running sums, folded over the
    obstacles; an obstacle that is not ``active`` (its field out of the
    step's reach, ``_far_from_fields``, so its force and Jacobian are
    exactly zero) is skipped.
    """
    n = layout.n_obstacles
    width = 12 if with_jacobian else 3
    acc, p_s = ca.SX.sym("acc", width), ca.SX.sym("p", 3)
    ob_s, mode_s = ca.SX.sym("ob", OBSTACLE_WIDTH), ca.SX.sym("mode", 2)
    terms = _obstacle_force(with_jacobian)(p_s, ob_s, mode_s)
    terms = list(terms) if with_jacobian else [terms]
    sums = ca.vertcat(acc[0:3] + terms[0], *([acc[3:12] + ca.vec(terms[1])] if with_jacobian else []))
    name = "add_obstacle_jac" if with_jacobian else "add_obstacle"
    add = ca.Function(name, [acc, p_s, ob_s, mode_s], [sums])
    skip = ca.Function(f"{name}_skip", [acc, p_s, ob_s, mode_s], [acc])
    # conditional's index: 0 (the obstacle is out of reach) skips it
    maybe = ca.Function.conditional(f"{name}_if_active", [skip], add)
    acc_m, on_m, p_m = ca.MX.sym("acc", width), ca.MX.sym("active"), ca.MX.sym("p", 3)
    ob_m, mode_m = ca.MX.sym("ob", OBSTACLE_WIDTH), ca.MX.sym("mode", 2)
    body = ca.Function(f"{name}_masked", [acc_m, on_m, p_m, ob_m, mode_m],
                       [maybe(on_m, acc_m, p_m, ob_m, mode_m)])
    p = ca.MX.sym("p", 3)
    params = ca.MX.sym("P", layout.n_params)
    modes, active = ca.MX.sym("modes", 2 * n), ca.MX.sym("active", n)
    total = body.fold(n)(ca.DM.zeros(width), active.T, p, _obstacles(params, layout), ca.reshape(modes, 2, n))
    result = [total[0:3]] + ([ca.reshape(total[3:12], 3, 3)] if with_jacobian else [])
    return ca.Function("field_jac" if with_jacobian else "field", [p, params, modes, active], result)


@cache
def _clearance(layout: Layout) -> ca.Function:
    """(p[3], P) -> least clearance d - a over the obstacles [m] (at most 1)."""
    p = ca.MX.sym("p", 3)
    params = ca.MX.sym("P", layout.n_params)
    clearance, _ = _obstacle_distances().map(layout.n_obstacles)(p, _obstacles(params, layout))
    return ca.Function("clearance", [p, params], [ca.fmin(1.0, ca.mmin(clearance))])


# -- the rod between fields ----------------------------------------------------


def _strains(x: ca.SX, tau: ca.SX, params: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """R (3, 3), Lambda (6,), w, v (3,) each, m, n (3,) each at state ``x``."""
    rot = ca.reshape(x[3:12], 3, 3)
    lam = x[12:18]
    u = (lam - actuation_wrench(tau, params[6])) / params[0:6]
    return rot, lam, u[0:3], ca.DM([0, 0, 1]) + u[3:6], lam[0:3], lam[3:6]


def _state_rate(x: ca.SX, tau: ca.SX, robot: ca.SX, f_world: ca.SX, with_tendons: bool) -> ca.SX:
    """d/dsigma of the 23-state vector under the world-frame field force
    ``f_world`` (3,) [N/m] at the node's position.

    Without ``with_tendons`` the tendon-length rates are left at zero: the
    residual never needs them, and they cost four square roots per stage.
    """
    rot, _, w, v, m, n = _strains(x, tau, robot)
    r_t = robot[6]
    length = tau[2]
    f_body = rot.T @ f_world

    dp = rot @ v
    drot = rot @ _hat(w)
    dm = -ca.cross(w, m) - ca.cross(v, n)
    dn = -ca.cross(w, n) - f_body
    if with_tendons:
        dell = ca.vertcat(*[ca.norm_2(v + ca.cross(w, r)) for r in tendon_offsets(r_t)])
    else:
        dell = ca.SX.zeros(4)
    return length * ca.vertcat(dp, ca.reshape(drot, 9, 1), dm, dn, 0, dell)


def _variational_rate(
    x: ca.SX, sens: ca.SX, tau: ca.SX, dtau: ca.DM | ca.SX, robot: ca.SX, f_world: ca.SX,
    f_jac: ca.SX, layout: Layout, with_tendons: bool,
) -> tuple[ca.SX, ca.SX]:
    """State rate, and the rate of the sensitivities in Lie-algebra form,
    under the field force ``f_world`` (3,) and its Jacobian ``f_jac`` (3, 3).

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
    dx = _state_rate(x, tau, robot, f_world, with_tendons)
    rot, lam, w, v, m, n = _strains(x, tau, robot)
    c_diag = robot[0:6]
    r_t = robot[6]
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
    return dx, ca.vertcat(*rows)


def _sensitivity_rows(layout: Layout, with_tendons: bool) -> int:
    return (6 if layout.pose_dependent else 0) + 6 + (4 if with_tendons else 0)


def _rk4(layout: Layout, dtau: ca.DM | None, with_tendons: bool, *, fields: bool = True,
         end_clearance: bool = False) -> ca.Function:
    """One RK4 step of length ``h`` (in sigma): ``(aug, tau, P, h, modes) -> aug``;
    with fields also ``active`` (n,) (``_field``) and ``c0``, the least
    clearance at the step's start, after ``modes``.

    ``aug`` is the 23-state, followed (with ``dtau``, shape (3, dirs)) by the
    Lie-algebra sensitivities of ``_variational_rate``, advanced with the
    same stages (the same stage states), which makes them the derivative of
    the discrete map itself, kinks of the field boundary included.
    Integrating them on a coarser grid was tried: 20 % cheaper, but 2 % off
    near the kinks. Without ``fields`` the step feels no field (exactly
    what it feels far from every field, ``_boundary_step``) and leaves the
    clearance state to its caller. With fields the clearance state takes a
    running min with ``c0``; with ``end_clearance`` with the step's end
    too (the next step's start, so only the shape, which reports it at
    every node, needs it).
    """
    n_state = N_CORE + 5
    n_rows = _sensitivity_rows(layout, with_tendons) if dtau is not None else 0
    n_dirs = dtau.shape[1] if dtau is not None else 0
    n_obs = layout.n_obstacles
    fields = fields and n_obs > 0

    # The rate at one stage, an SX kernel fed the field at the stage's node.
    xs, ss = ca.SX.sym("x", n_state), ca.SX.sym("S", n_rows, n_dirs)
    taus, robot = ca.SX.sym("tau", 3), ca.SX.sym("robot", ROBOT_WIDTH)
    f_s, j_s = ca.SX.sym("f", 3), ca.SX.sym("Df", 3, 3)
    # Without a field the rate is built with a zero force, so its code drops
    # every field term (the far steps' whole saving).
    f_in, j_in = (f_s, j_s) if fields else (ca.SX.zeros(3), ca.SX.zeros(3, 3))
    field_ins = [f_s, j_s] if fields else []
    suffix = "" if fields else "_free"
    if dtau is None:
        rate = ca.Function(f"state_rate{suffix}", [xs, taus, robot, *field_ins[:1]],
                           [_state_rate(xs, taus, robot, f_in, with_tendons)])
    else:
        dx, ds = _variational_rate(xs, ss, taus, dtau, robot, f_in, j_in, layout, with_tendons)
        rate = ca.Function(f"var_rate{suffix}", [xs, ss, taus, robot, *field_ins], [dx, ca.vec(ds)])

    # Without obstacles the step is one flat SX expression (nothing repeats);
    # with them it calls the kernels (``_field``), so its code stays one step.
    sym = ca.MX if n_obs else ca.SX
    aug = sym.sym("aug", n_state + n_rows * n_dirs)
    tau, params = sym.sym("tau", 3), sym.sym("P", layout.n_params)
    h, modes = sym.sym("h"), sym.sym("modes", 2 * n_obs)
    active, c0 = sym.sym("active", n_obs), sym.sym("c0")
    head = params[0:ROBOT_WIDTH]
    field = _field(layout, dtau is not None) if fields else None

    def stage(y: ca.MX) -> ca.MX:
        x = y[0:n_state]
        if field is not None:
            ins = field(x[0:3], params, modes, active)
            ins = list(ins) if isinstance(ins, (list, tuple)) else [ins]
        else:
            ins = []
        if dtau is None:
            return rate(x, tau, head, *ins)
        dx, ds = rate(x, ca.reshape(y[n_state:], n_rows, n_dirs), tau, head, *ins)
        return ca.vertcat(dx, ds)

    name = ("var_rk4" if dtau is not None else "rk4") + ("" if fields else "_free")
    if dtau is None and n_obs:
        nxt = _state_stages(rate, aug, tau, head, h, field, params, modes, active, name)
    else:
        k1 = stage(aug)
        k2 = stage(aug + 0.5 * h * k1)
        k3 = stage(aug + 0.5 * h * k2)
        k4 = stage(aug + h * k3)
        nxt = aug + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    if not fields:
        return ca.Function(name, [aug, tau, params, h, modes], [nxt])
    running = ca.fmin(aug[N_CORE], c0)
    if end_clearance:
        running = ca.fmin(running, _clearance(layout)(nxt[0:3], params))
    nxt = ca.vertcat(nxt[0:N_CORE], running, nxt[N_CORE + 1 :])
    return ca.Function(name, [aug, tau, params, h, modes, active, c0], [nxt])


def _state_stages(rate: ca.Function, aug: ca.MX, tau: ca.MX, head: ca.MX, h: ca.MX, field: ca.Function | None,
                  params: ca.MX, modes: ca.MX, active: ca.MX, name: str) -> ca.MX:
    """The four stages of a state-only RK4 step with obstacles, each one SX
    kernel (the rate, its weight in the sum and the next stage's state) fed
    the field at its own node; without ``field`` the whole step is one flat
    SX kernel. The state is small, so these kernels cost little code, and
    they spare the step's arithmetic the calls between them."""
    n_state = N_CORE + 5
    aug_s, y_s, acc_s = ca.SX.sym("aug", n_state), ca.SX.sym("y", n_state), ca.SX.sym("acc", n_state)
    tau_s, head_s, h_s = ca.SX.sym("tau", 3), ca.SX.sym("robot", ROBOT_WIDTH), ca.SX.sym("h")
    if field is None:
        k1 = rate(aug_s, tau_s, head_s)
        k2 = rate(aug_s + 0.5 * h_s * k1, tau_s, head_s)
        k3 = rate(aug_s + 0.5 * h_s * k2, tau_s, head_s)
        k4 = rate(aug_s + h_s * k3, tau_s, head_s)
        core = ca.Function(f"{name}_core", [aug_s, tau_s, head_s, h_s],
                           [aug_s + (h_s / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)])
        return core(aug, tau, head, h)
    f_s, w_s, c_s = ca.SX.sym("f", 3), ca.SX.sym("w"), ca.SX.sym("c")
    k = rate(y_s, tau_s, head_s, f_s)
    stage = ca.Function(f"{name}_stage", [aug_s, y_s, acc_s, f_s, tau_s, head_s, h_s, w_s, c_s],
                        [acc_s + w_s * k, aug_s + c_s * h_s * k])
    last = ca.Function(f"{name}_last", [aug_s, y_s, acc_s, f_s, tau_s, head_s, h_s],
                       [aug_s + (h_s / 6.0) * (acc_s + k)])
    acc, y = ca.MX.zeros(n_state), aug
    for w, c in ((1.0, 0.5), (2.0, 0.5), (2.0, 1.0)):
        acc, y = stage(aug, y, acc, field(y[0:3], params, modes, active), tau, head, h, w, c)
    return last(aug, y, acc, field(y[0:3], params, modes, active), tau, head, h)


# -- field boundaries: where a step crosses them, and the split step ----------


def _crossing_nodes(layout: Layout, dtau: ca.DM | None = None, with_tendons: bool = False) -> ca.Function:
    """(x0[aug], x1[aug], tau, robot[13]) -> q = [p0, p1, dp0, dp1] (12,):
    both nodes' positions and dp / d(fraction of the step), the inputs of
    every obstacle's crossing. With ``dtau`` the nodes carry their
    Lie-algebra sensitivities, and the kernel also gives dq along them
    (12, dirs): dq/d(x0, x1, tau) applied to both nodes' sensitivities and
    to ``dtau``."""
    n_state = N_CORE + 5
    n_rows = _sensitivity_rows(layout, with_tendons) if dtau is not None else 0
    n_dirs = dtau.shape[1] if dtau is not None else 0
    a0, a1 = ca.SX.sym("x0", n_state + n_rows * n_dirs), ca.SX.sym("x1", n_state + n_rows * n_dirs)
    tau, robot = ca.SX.sym("tau", 3), ca.SX.sym("robot", ROBOT_WIDTH)
    x0, x1 = a0[0:n_state], a1[0:n_state]
    step_len = tau[2] / layout.n_steps
    rot0, _, _, v0, _, _ = _strains(x0, tau, robot)
    rot1, _, _, v1, _, _ = _strains(x1, tau, robot)
    q = ca.vertcat(x0[0:3], x1[0:3], step_len * (rot0 @ v0), step_len * (rot1 @ v1))
    if dtau is None:
        return ca.Function("crossing_nodes", [a0, a1, tau, robot], [q])
    seeds = ca.vertcat(
        _full_sensitivity(x0, ca.reshape(a0[n_state:], n_rows, n_dirs), layout, with_tendons),
        _full_sensitivity(x1, ca.reshape(a1[n_state:], n_rows, n_dirs), layout, with_tendons), dtau)
    return ca.Function("crossing_nodes_seeded", [a0, a1, tau, robot],
                       [q, ca.jacobian(q, ca.vertcat(x0, x1, tau)) @ seeds])


@cache
def _obstacle_crossing(with_gradient: bool) -> ca.Function:
    """(q[12], obstacle[9]) -> theta, inside0 (and with the gradient dtheta/dq (1, 12)).

    theta is where in the step the rod crosses the obstacle's field boundary
    d = b, as a fraction of the step (2 when the two nodes lie on one side
    of it); inside0 is 1 when the step's start is inside that field.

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
    q = ca.SX.sym("q", 12)
    obstacle = ca.SX.sym("ob", OBSTACLE_WIDTH)
    g0, n0 = _boundary_gap(q[0:3], obstacle)
    g1, n1 = _boundary_gap(q[3:6], obstacle)
    s0, s1 = ca.dot(n0, q[6:9]), ca.dot(n1, q[9:12])
    # Cubic Hermite g(t) = g0 + s0 t + c2 t^2 + c3 t^3 through both ends.
    c2 = 3 * (g1 - g0) - 2 * s0 - s1
    c3 = 2 * (g0 - g1) + s0 + s1
    th = g0 / (g0 - g1 + 1e-300)
    for _ in range(3):
        slope = s0 + th * (2 * c2 + 3 * c3 * th)
        nxt = th - (g0 + th * (s0 + th * (c2 + c3 * th))) / ca.if_else(ca.fabs(slope) > 0, slope, 1.0)
        th = ca.if_else(ca.logic_and(nxt > 0, nxt < 1), nxt, th)
    theta = ca.if_else(g0 * g1 < 0, th, 2.0)
    if not with_gradient:
        return ca.Function("obstacle_crossing", [q, obstacle], [theta, g0 < 0])
    return ca.Function("obstacle_crossing_grad", [q, obstacle], [theta, g0 < 0, ca.jacobian(theta, q)])


def _boundary_gap(p: ca.SX, obstacle: ca.SX) -> tuple[ca.SX, ca.SX]:
    """d - b [m] at p for one obstacle, and the unit direction of grad d (3,)."""
    diff, dist = _closest(p, obstacle)
    return dist - obstacle[7], diff / dist


def _crossings(layout: Layout, x0: ca.MX, x1: ca.MX, tau: ca.MX, params: ca.MX,
               active: ca.MX) -> tuple[ca.MX, ca.MX]:
    """Each obstacle's crossing of the step x0 -> x1 (``_obstacle_crossing``):
    theta (n,), inside0 (n,). An obstacle out of the step's reach (not
    ``active``) is not crossed and not entered: theta 2, inside0 0."""
    q = _crossing_nodes(layout)(x0, x1, tau, params[0:ROBOT_WIDTH])
    kernel = _obstacle_crossing(False)
    q_s, ob_s = ca.SX.sym("q", 12), ca.SX.sym("ob", OBSTACLE_WIDTH)
    none = ca.Function("obstacle_not_crossed", [q_s, ob_s], [2.0, 0.0])
    # conditional's index: 0 (out of reach) is not crossed
    maybe = ca.Function.conditional("obstacle_crossing_if_active", [none], kernel)
    theta, inside = maybe.map(layout.n_obstacles)(active.T, q, _obstacles(params, layout))
    return theta.T, inside.T


def _crossing_motion(layout: Layout, a0: ca.MX, a1: ca.MX, tau: ca.MX, params: ca.MX, dtau: ca.DM,
                     with_tendons: bool) -> ca.MX:
    """d theta (n, dirs) of every obstacle's crossing along the sensitivity
    directions that the step's start ``a0`` and trial end ``a1`` carry."""
    n = layout.n_obstacles
    q, dq = _crossing_nodes(layout, dtau, with_tendons)(a0, a1, tau, params[0:ROBOT_WIDTH])
    _, _, grad = _obstacle_crossing(True).map(n)(q, _obstacles(params, layout))
    return ca.reshape(grad, 12, n).T @ dq


def _ranks(theta: ca.MX, n: int, later_first: bool) -> ca.MX:
    """Each crossing's place (n,) in the order of the step: rank_j = the
    number of crossings ordered before obstacle j's.

    Ties are broken by obstacle index, the higher index first with
    ``later_first``. Obstacles the step does not cross (theta = 2) rank
    after every crossing.
    """
    before = ca.repmat(theta, 1, n)  # [i, j] = theta_i
    after = ca.repmat(theta.T, n, 1)  # [i, j] = theta_j
    order = ca.DM([[float((i < j) != later_first) for j in range(n)] for i in range(n)])
    others = ca.DM.ones(n, n) - ca.DM.eye(n)
    ahead = order * (before <= after) + (1 - order) * (before < after)
    return ca.sum1(ahead * others).T


def _any_tie(theta: ca.MX, n: int) -> ca.MX:
    """1 when two crossings of one step share a theta (see ``_boundary_step``).

    Share within ``TIE_THETA``: the mirror-symmetric crossings of a slot are
    computed on mirrored coordinates, which the compiled code (fused
    multiply-adds) may round apart by a few ulps.
    """
    before = ca.repmat(theta, 1, n)
    after = ca.repmat(theta.T, n, 1)
    upper = ca.DM([[float(i < j) for j in range(n)] for i in range(n)])
    close = ca.fabs(before - after) <= TIE_THETA
    return ca.sum1(ca.sum2(upper * close * (before < 1))) > 0


def _sub_step(layout: Layout, plain: ca.Function, n_rows: int, n_dirs: int,
              length_rate: ca.Function | None, with_tendons: bool) -> ca.Function:
    """Sub-step i of a split step: ``(aug, i, theta, inside0, rank, k,
    dtheta, tau, P, active) -> aug`` (``dtheta`` (n, dirs) as a column).

    The step's k crossings, in rank order, bound k + 1 sub-steps; sub-step i
    runs from bound i to bound i + 1 (bound 0 is the step's start, bound
    k + 1 its end, bound r the crossing of rank r - 1) and holds each
    crossed field on the side it has there: the start's side up to its own
    crossing, the other side after it (modes of ``_obstacle_force``);
    fields not crossed in the step keep their own max(b - d, 0). A
    zero-length sub-step (two crossings at one theta) is an exact identity.

    With ``length_rate`` (the variational step) every split point also moves
    with both nodes and with tau: d theta. The sub-step's end then moves by
    (d x_end / d length) (d bound_{i+1} - d bound_i) h, which is added to its
    sensitivity rows and carried through the later sub-steps like any other
    variation, so the step's sensitivities are the derivative of the split
    map, split points included. Measured on scenario 2 (F_lambda, F_tau
    against CasADi AD of the residual): without the held sides and without
    this term F_lambda was 2 % off and Newton converged linearly; with the
    term alone F_tau's length column was 1 % off (the term cancels a large
    one); with the sides alone 80 % off (that column is a strong
    cancellation along the rod and the small motion term still matters).
    """
    n = layout.n_obstacles
    n_state = N_CORE + 5
    aug = ca.MX.sym("aug", n_state + n_rows * n_dirs)
    index = ca.MX.sym("i")
    theta, inside, rank = ca.MX.sym("theta", n), ca.MX.sym("inside0", n), ca.MX.sym("rank", n)
    k = ca.MX.sym("k")
    d_theta = ca.MX.sym("dtheta", n * n_dirs)
    tau, params = ca.MX.sym("tau", 3), ca.MX.sym("P", layout.n_params)
    active = ca.MX.sym("active", n)
    h = 1.0 / layout.n_steps
    crossed = theta < 1
    kept = rank >= index
    held = kept * inside + (1 - kept) * (1 - inside)
    modes = ca.vec(ca.horzcat(1 - crossed, crossed * held).T)
    at_lo = (rank == index - 1) * crossed
    at_hi = (rank == index) * crossed
    lo = ca.dot(at_lo, theta)
    hi = ca.dot(at_hi, theta) + (index >= k)
    out = plain(aug, tau, params, (hi - lo) * h, modes, active, _clearance(layout)(aug[0:3], params))
    if length_rate is not None:
        d_len = ((at_hi - at_lo).T @ ca.reshape(d_theta, n, n_dirs)) * h  # (1, dirs)
        rate = length_rate(aug[0:n_state], tau, params, (hi - lo) * h, modes, active)
        out = _moved(n_state, n_rows, n_dirs, with_tendons)(out, rate, d_len)
    name = "var_sub_step" if length_rate is not None else "sub_step"
    return ca.Function(name, [aug, index, theta, inside, rank, k, d_theta, tau, params, active], [out])


def _moved(n_state: int, n_rows: int, n_dirs: int, with_tendons: bool) -> ca.Function:
    """(aug, dx_end/d length (23,), d length (1, dirs)) -> aug with the
    sub-step end's motion added to its sensitivity rows."""
    aug = ca.SX.sym("aug", n_state + n_rows * n_dirs)
    rate, d_len = ca.SX.sym("rate", n_state), ca.SX.sym("dlen", 1, n_dirs)
    moved = _lie_rows(aug[0:n_state], rate, with_tendons) @ d_len
    return ca.Function("move_split_point", [aug, rate, d_len],
                       [ca.vertcat(aug[0:n_state], aug[n_state:] + ca.vec(moved))])


def _boundary_step(layout: Layout, n_rows: int, n_dirs: int, dtau: ca.DM | None, with_tendons: bool,
                   name: str, end_clearance: bool = False) -> ca.Function:
    """(aug, tau, P) -> aug after one step of 1 / N, split at every field
    boundary it crosses (see ``_obstacle_crossing``).

    The trial step (the fields as they are) is kept when it crosses nothing;
    a step with k crossings is redone as k + 1 sub-steps between the ordered
    crossings (``_sub_step``), so no RK4 stage sees a kink. Only the (few)
    steps with a crossing pay for that, by a real branch in the generated
    code, one per crossing count; each is one loop over one sub-step.

    Where two crossings coincide the step has a kink: RK4 sub-steps do not
    commute, so the end depends on |theta_A - theta_B| at O(h^4) (on the
    passage's slot, a relative 8e-4 of one entry of a step's Jacobian).
    There the sensitivities are the mean of both orders' (each order's is
    taken exactly; away from ties they are one and the same, and only one
    is computed): the mean of the one-sided derivatives, which is what
    central differences see, and the only choice that keeps a
    mirror-symmetric rod's Jacobian symmetric.
    """
    n_state = N_CORE + 5
    n_aug = n_state + n_rows * n_dirs
    plain = _rk4(layout, dtau, with_tendons, end_clearance=end_clearance)
    aug = ca.MX.sym("x", n_aug)
    tau = ca.MX.sym("tau", 3)
    params = ca.MX.sym("P", layout.n_params)
    h = 1.0 / layout.n_steps
    n_obs = layout.n_obstacles
    as_is = ca.DM([1.0, 0.0] * n_obs)
    if not n_obs:
        return ca.Function(name, [aug, tau, params], [plain(aug, tau, params, h, as_is)])
    if not layout.split_boundaries:
        c_all = _clearance(layout)(aug[0:3], params)
        return ca.Function(name, [aug, tau, params], [plain(aug, tau, params, h, as_is, ca.DM.ones(n_obs), c_all)])
    active, c0 = ca.MX.sym("active", n_obs), ca.MX.sym("c0")
    trial = plain(aug, tau, params, h, as_is, active, c0)

    length_rate = None
    if dtau is not None:
        xs, hs, ms = ca.MX.sym("x", n_state), ca.MX.sym("h"), ca.MX.sym("modes", 2 * n_obs)
        on = ca.MX.sym("active", n_obs)
        end = _rk4(layout, None, with_tendons)(xs, tau, params, hs, ms, on, 1.0)
        length_rate = ca.Function("rk4_length_rate", [xs, tau, params, hs, ms, on], [ca.jacobian(end, hs)])
    sub = _sub_step(layout, plain, n_rows, n_dirs, length_rate, with_tendons)

    a_in, t_in = ca.MX.sym("a", n_aug), ca.MX.sym("t", n_aug)
    th_in, ins_in = ca.MX.sym("theta", n_obs), ca.MX.sym("inside0", n_obs)
    tau_in, p_in = ca.MX.sym("tau", 3), ca.MX.sym("P", layout.n_params)
    on_in = ca.MX.sym("active", n_obs)
    ins = [a_in, t_in, th_in, ins_in, tau_in, p_in, on_in]
    if dtau is not None:
        d_theta = ca.vec(_crossing_motion(layout, a_in, t_in, tau_in, p_in, dtau, with_tendons))
    else:
        d_theta = ca.MX.zeros(0, 1)

    # One loop over n + 1 sub-steps; those past the step's k + 1 are skipped.
    skip_ins = [ca.MX.sym(f"in{i}", *sub.size_in(i)) for i in range(sub.n_in())]
    skip = ca.Function(f"{name}_skip", skip_ins, [skip_ins[0]])
    # conditional's index: i > k skips; otherwise the sub-step runs
    guarded = ca.Function.conditional(f"{name}_guarded", [sub], skip)
    g_ins = [ca.MX.sym(f"in{i}", *sub.size_in(i)) for i in range(sub.n_in())]
    body = ca.Function(f"{name}_sub_step_or_skip", g_ins, [guarded(g_ins[1] > g_ins[5], *g_ins)])
    loop = body.mapaccum(f"{name}_sub_steps", n_obs + 1)
    n_crossed = ca.sum1(th_in < 1)

    def split(later_first: bool) -> ca.MX:
        const = [th_in, ins_in, _ranks(th_in, n_obs, later_first), n_crossed, d_theta, tau_in, p_in, on_in]
        out = loop(a_in, ca.DM(list(range(n_obs + 1))).T, *[ca.repmat(c, 1, n_obs + 1) for c in const])
        return out[:, -1]

    first = split(False)
    if dtau is not None and n_obs > 1:
        f_in = ca.MX.sym("first", n_aug)
        second = split(True)
        mean = ca.vertcat(f_in[0:n_state], 0.5 * (f_in[n_state:] + second[n_state:]))
        one = ca.Function(f"{name}_one_order", [f_in, *ins], [f_in])
        both = ca.Function(f"{name}_both_orders", [f_in, *ins], [mean])
        pick = ca.Function.conditional(f"{name}_tie", [one], both)
        first = pick(_any_tie(th_in, n_obs), first, *ins)
    branches = [ca.Function(f"{name}_keep", ins, [t_in]), ca.Function(f"{name}_split", ins, [first])]
    # conditional's index: 0 crossings keeps the trial, any other count splits
    switch = ca.Function.conditional(f"{name}_switch", branches[:-1], branches[-1])
    theta, inside = _crossings(layout, aug[0:n_state], trial[0:n_state], tau, params, active)
    out = switch(ca.sum1(theta < 1), aug, trial, theta, inside, tau, params, active)
    near = ca.Function(f"{name}_near", [aug, tau, params, c0, active], [out])
    # Far from every field (no stage can reach one) the force and its
    # Jacobian are exactly zero: a step without them gives the same numbers
    # at a fraction of the cost, and needs no trial.
    # The far test's clearance at the node is every step's start clearance.
    free_end = _rk4(layout, dtau, with_tendons, fields=False)(aug, tau, params, h, ca.DM.zeros(2 * n_obs))
    running = ca.fmin(aug[N_CORE], c0)
    if end_clearance:
        running = ca.fmin(running, _clearance(layout)(free_end[0:3], params))
    free = ca.Function(f"{name}_free", [aug, tau, params, c0, active],
                       [ca.vertcat(free_end[0:N_CORE], running, free_end[N_CORE + 1 :])])
    far_switch = ca.Function.conditional(f"{name}_far", [near], free)
    far, clearance, reach = _far_from_fields(layout)(aug[0:n_state], tau, params)
    return ca.Function(name, [aug, tau, params], [far_switch(far, aug, tau, params, clearance, reach)])


def _far_from_fields(layout: Layout) -> ca.Function:
    """(x[23], tau, P) -> 1 when every obstacle's field is more than 1.5 step
    lengths from the node (so no RK4 stage of the step can reach it), else 0;
    the node's least clearance [m] (at most 1); and (n,) 1 for each
    obstacle whose field the step may reach (the others add nothing)."""
    xs, taus, robot = ca.SX.sym("x", N_CORE + 5), ca.SX.sym("tau", 3), ca.SX.sym("robot", ROBOT_WIDTH)
    _, _, _, v, _, _ = _strains(xs, taus, robot)
    margin = ca.Function("far_margin", [xs, taus, robot], [1.5 * taus[2] / layout.n_steps * ca.norm_2(v)])
    x, tau, params = ca.MX.sym("x", N_CORE + 5), ca.MX.sym("tau", 3), ca.MX.sym("P", layout.n_params)
    clearance, gap = _obstacle_distances().map(layout.n_obstacles)(x[0:3], _obstacles(params, layout))
    reach = margin(x, tau, params[0:ROBOT_WIDTH])
    far = ca.mmin(gap) > reach
    # conditional's index: 0 selects the near branch, anything else the free one
    return ca.Function("far_from_fields", [x, tau, params],
                       [far, ca.fmin(1.0, ca.mmin(clearance)), (gap <= reach).T])


def _rk4_step(layout: Layout, with_tendons: bool = True, end_clearance: bool = False) -> ca.Function:
    """(x[23], tau, P) -> x after one node-to-node step (1 / N of the rod);
    the clearance state holds the least clearance up to the step's start
    (with ``end_clearance``, up to its end)."""
    return _boundary_step(layout, 0, 0, None, with_tendons, "rk4_step", end_clearance)


def _variational_step(
    layout: Layout, dtau: ca.DM, with_tendons: bool
) -> tuple[ca.Function, int]:
    """One RK4 step of the state and its Lie-algebra sensitivities (see
    ``_variational_rate``), split at the field boundaries it crosses;
    returns the step and the number of sensitivity rows."""
    n_rows = _sensitivity_rows(layout, with_tendons)
    return _boundary_step(layout, n_rows, dtau.shape[1], dtau, with_tendons, "var_step"), n_rows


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
    - ``fx(lam[6], tau[3], P) -> F[6], e[4], tip[12]``: the residual and the
      excursions alone (differences in P, for the world filter).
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

    def least_clearance(x_end: ca.MX) -> ca.MX:
        """The running clearance of the steps with the tip's own."""
        if not layout.n_obstacles:
            return x_end[N_CORE]
        return ca.fmin(x_end[N_CORE], _clearance(layout)(x_end[0:3], params))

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
        [res, dres @ s_end, x_end[0:12], least_clearance(x_end)],
        ["L0", "tau", "P"],
        ["F", "J", "tip", "clear"],
    )

    # fe: the residual alone (quasi-Newton iterations).
    step = _rk4_step(layout, with_tendons=False)
    x_end = _integrate(layout, step, _initial_state(lam0), tau, params)
    res, _ = residual(x_end, params)
    fe = ca.Function(
        "fe", [lam0, tau, params], [res, x_end[0:12], least_clearance(x_end)],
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
        [res, jac_res[:, 0:6], jac_res[:, 6:9], x_end[0:12], least_clearance(x_end)],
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

    # fx: the residual and the excursions at (lambda, tau) alone, for differences in P
    # (the world filter's derivatives in the world's parameters: no sensitivities needed).
    step = _rk4_step(layout)
    x_end = _integrate(layout, step, x_lam0, tau, params)
    res, _ = residual(x_end, params)
    fx = ca.Function("fx", [lam, tau, params], [res, x_end[N_CORE + 1 : N_CORE + 5] - tau[2], x_end[0:12]],
                     ["lam", "tau", "P"], ["F", "e", "tip"])

    # shape: every node along the backbone.
    step = _rk4_step(layout, end_clearance=True)
    loop = step.mapaccum("shape_steps", layout.n_steps)
    x0 = _initial_state(lam0)
    traj = loop(x0, ca.repmat(tau, 1, layout.n_steps), ca.repmat(params, 1, layout.n_steps))
    shape = ca.Function(
        "shape", [lam0, tau, params], [ca.horzcat(x0, traj)], ["L0", "tau", "P"], ["X"]
    )
    lam_ad = ca.Function("lambda_ad", [tau, params], [lambda_ad_mx(tau)], ["tau", "P"], ["L_ad"])
    functions = [fj, fe, fjt, measure, fx, shape, lam_ad]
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
    d Lambda' = l [[-w^, -v^], [0, -w^]] d Lambda (``_variational_rate`` at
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
