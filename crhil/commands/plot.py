"""``crhil plot``: draw a plan as the paper's Figs. 4-5 do.

Obstacles solid (grey) with their fields transparent, sampled
configurations (the tree's nodes) blue, the path red, start magenta, goal
cyan; a 3-D view and the x-z projection side by side.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from crhil.commands import int_in
from crhil.input_limits import PLANNER_MAX_NODES


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("plot", help="draw a plan file (obstacles, sampled configurations, path) to a PNG")
    p.add_argument("plan", help="plan file (MCAP) written by crhil plan")
    p.add_argument("-o", "--output", required=True, help="image to write (.png)")
    p.add_argument("--max-samples", type=int_in(0, PLANNER_MAX_NODES), default=300,
                   help=f"tree nodes to draw, in [0, {PLANNER_MAX_NODES}] (default 300)")
    p.set_defaults(handler=run)


def _surface(ax, center, radius, color, alpha):  # type: ignore[no-untyped-def]
    import numpy as np

    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 28), np.linspace(0, np.pi, 15))
    x = center[0] + radius * np.cos(u) * np.sin(v)
    y = center[1] + radius * np.sin(u) * np.sin(v)
    z = center[2] + radius * np.cos(v)
    ax.plot_surface(x * 1e3, y * 1e3, z * 1e3, color=color, alpha=alpha, linewidth=0, shade=True)


def _cylinder(ax, a, b, radius, color, alpha):  # type: ignore[no-untyped-def]
    import numpy as np

    axis = b - a
    length = np.linalg.norm(axis)
    e = axis / length
    ref = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    n1 = np.cross(e, ref)
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(e, n1)
    t, th = np.meshgrid(np.linspace(0, length, 2), np.linspace(0, 2 * np.pi, 28))
    pts = [a[i] + e[i] * t + radius * (np.cos(th) * n1[i] + np.sin(th) * n2[i]) for i in range(3)]
    ax.plot_surface(pts[0] * 1e3, pts[1] * 1e3, pts[2] * 1e3, color=color, alpha=alpha, linewidth=0)


def run(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Circle, Rectangle

    from crhil.config import problem_from_dict
    from crhil.errors import ConfigError, PlanFileError
    from crhil.io_paths import atomic_write, check_input_file, check_output
    from crhil.model import StaticsModel
    from crhil.records.plan_file import read_plan

    out = check_output(Path(args.output), "-o", [args.plan], suffix=".png")
    check_input_file(args.plan, "plan file")
    plan = read_plan(args.plan)
    try:
        problem = problem_from_dict(plan.problem, f"{args.plan} (problem)")
    except ConfigError as exc:
        raise PlanFileError(f"{args.plan}: the stored problem is invalid: {exc}") from None
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)

    fig = plt.figure(figsize=(12, 6))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    for ob in problem.world.obstacles:
        a, b = np.array(ob.start_m), np.array(ob.end_m)
        for radius, color, alpha in ((ob.radius_m, "0.35", 0.9), (ob.field_radius_m, "tab:orange", 0.12)):
            _surface(ax3, a, radius, color, alpha)
            ax2.add_patch(Circle((a[0] * 1e3, a[2] * 1e3), radius * 1e3, color=color, alpha=alpha, lw=0))
            if ob.shape == "capsule":
                _surface(ax3, b, radius, color, alpha)
                _cylinder(ax3, a, b, radius, color, alpha)
                if abs(b[0] - a[0]) > 1e-9 or abs(b[2] - a[2]) > 1e-9:
                    ax2.add_patch(Circle((b[0] * 1e3, b[2] * 1e3), radius * 1e3, color=color, alpha=alpha, lw=0))

    def draw(lam, tau, color, lw, alpha=1.0, z=2):  # type: ignore[no-untyped-def]
        p = model.shape(lam, tau).positions_m * 1e3
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], color=color, lw=lw, alpha=alpha, zorder=z)
        ax2.plot(p[:, 0], p[:, 2], color=color, lw=lw, alpha=alpha, zorder=z)

    for node in plan.tree[: args.max_samples]:
        draw(node.lam, node.tau, "tab:blue", 0.6, 0.35, 1)
    path_nodes = [w for w in plan.waypoints if w.node_id >= 0]
    for w in path_nodes:
        draw(w.lam, w.tau, "red", 1.6, 1.0, 3)
    root = plan.tree[0]
    draw(root.lam, root.tau, "magenta", 2.5, 1.0, 4)
    goal = problem.goal
    if plan.waypoints:
        end = plan.waypoints[-1]
        draw(end.lam, end.tau, "cyan", 2.5, 1.0, 4)
    elif goal is not None:
        eq = model.solve(np.array(goal.tau), None if goal.lambda_guess is None else np.array(goal.lambda_guess))
        if eq.converged:
            draw(eq.lam, eq.tau, "cyan", 2.5, 1.0, 4)
    if plan.waypoints:
        tips = np.array([w.tip_position_m for w in plan.waypoints]) * 1e3
        ax3.plot(tips[:, 0], tips[:, 1], tips[:, 2], "r--", lw=1.0)
        ax2.plot(tips[:, 0], tips[:, 2], "r--", lw=1.0)
    ax2.add_patch(Rectangle((-3, -2), 6, 2, color="k"))
    for ax in (ax3,):
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_zlabel("z [mm]")
        ax.set_box_aspect((1, 1, 1))
        lim = 80
        ax.set_xlim(-lim / 2 - 10, lim / 2 + 10)
        ax.set_ylim(-lim / 2 - 10, lim / 2 + 10)
        ax.set_zlim(0, 110)
        ax.view_init(elev=18, azim=-60)
    ax2.set_title("x-z projection")
    ax2.set_aspect("equal")
    ax2.set_xlabel("x [mm]")
    ax2.set_ylabel("z [mm]")
    ax2.set_xlim(-90, 90)
    ax2.set_ylim(-5, 110)
    ax2.grid(alpha=0.3)
    status = f"{plan.planner_name}, seed {plan.seed}: "
    status += f"path {plan.cost_mm:.1f} mm" if plan.success else f"no path ({plan.status})"
    fig.suptitle(f"{problem.name} -- {status}; {len(plan.tree)} nodes "
                 "(blue: sampled, red: path, magenta: start, cyan: goal)")
    fig.tight_layout()
    try:
        with atomic_write(out, "-o") as fh:
            fig.savefig(fh, dpi=110, format="png")
    finally:
        plt.close(fig)
    return 0
