"""``crhil plot``: draw a plan as the paper's Figs. 4-5 do, or a run log against time.

A plan: obstacles solid (grey) with their fields transparent, sampled
configurations (the tree's nodes) blue, the path red, start magenta, goal
cyan; a 3-D view and the x-z projection side by side.

A run log (``crhil execute``; told apart by its MCAP profile): tensions and
length, setpoint against measured; the lambda estimate +-2 sigma with the
emulator's truth when simulated; each sensor group's NIS with its chi^2
bounds; the tip error; chart changes, replans, snaps and faults as marked
events. A log cut short by a kill is drawn as far as it goes.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from crhil.commands import int_in
from crhil.input_limits import PLANNER_MAX_NODES


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("plot", help="draw a plan file (obstacles, samples, path) or a run log (against time) to a PNG")
    p.add_argument("plan", help="plan file (crhil plan) or run log (crhil execute), MCAP")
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
    from crhil.io_paths import check_input_file, check_output
    from crhil.records.run_log import PROFILE as RUN_PROFILE

    # Before anything is read: a FIFO would block the profile check, and the figure may not overwrite its input.
    check_output(Path(args.output), "-o", [args.plan], suffix=".png")
    check_input_file(args.plan, "plan or run log")
    if mcap_profile(Path(args.plan)) == RUN_PROFILE:
        return _plot_run(args)
    return _plot_plan(args)


def _plot_plan(args: argparse.Namespace) -> int:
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


# ------------------------------------------------------------------ run logs

# Event kinds drawn as marks, by family: (colour, label).
EVENT_FAMILIES: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "chart": ("tab:green", "chart change", ("chart", "left_chart", "resume")),
    "replan": ("tab:purple", "replan", ("replan", "replan_failed")),
    "snap": ("tab:orange", "snap", ("snap", "plant_lost", "relocalized")),
    "fault": ("tab:red", "fault / stop", ("stop", "disable_failed", "ramp_failed", "sensor_flagged",
                                          "ramp_setpoint_refused")),
}
NIS_BOUND_PROBABILITY = 0.95  # two-sided chi^2 band drawn around each group's NIS


def mcap_profile(path: Path) -> str | None:
    """The MCAP header's profile, or None when the file is missing or not MCAP."""
    from mcap.records import Header
    from mcap.stream_reader import StreamReader

    try:
        with path.open("rb") as fh:
            for record in StreamReader(fh, skip_magic=False).records:
                return record.profile if isinstance(record, Header) else None
    except Exception:  # noqa: BLE001 — the caller's reader reports what is wrong with the file
        return None
    return None


def _series(entries: list[tuple[int, Any]], key: str, t0_ns: int) -> tuple[Any, Any]:
    import numpy as np

    rows = [(t, p[key]) for t, p in entries if p.get(key) is not None]
    if not rows:
        return np.zeros(0), np.zeros((0,))
    return (np.array([t for t, _ in rows], dtype=float) - t0_ns) / 1e9, np.array([v for _, v in rows], dtype=float)


def run_series(log: Any, *, tip_model: Any = None, goal_tip_m: Any = None) -> dict[str, Any]:
    """The time series ``crhil plot`` draws for a run log.

    Parameters
    ----------
    log
        A ``RunLog`` (``read_run_log``), complete or cut short.
    tip_model
        A ``StaticsModel`` to compute the estimated tip from each estimate (optional).
    goal_tip_m
        (3,) [m] the plan's goal tip, for the distance to the goal (optional).

    Returns
    -------
    dict
        Arrays keyed by name; every ``*_t_s`` (n,) [s] is time since the run's
        first record: ``setpoint_tensions_n`` (n, 4) [N], ``setpoint_length_m``
        (n,) [m], ``measured_tensions_n`` (n, 4), ``measured_length_m`` (n,),
        ``lambda`` (n, 6) [N m, N], ``lambda_std`` (n, 6), ``truth_lambda``
        (n, 6), ``truth_tip_m`` (n, 3), ``estimate_tip_m`` (n, 3), ``nis``
        {group: (t_s, nis, dof)}, ``events`` [(t_s, kind, message)].
    """
    import numpy as np

    from crhil.records.topics import lambda_of

    first = [entries[0][0] for entries in log.messages.values() if entries]
    t0 = min(first) if first else 0
    out: dict[str, Any] = {"t0_ns": t0}
    sp, fb = log.messages.get("/setpoints", []), log.messages.get("/feedback", [])
    out["setpoint_t_s"], out["setpoint_tensions_n"] = _series(sp, "tensions_n", t0)
    _, out["setpoint_length_m"] = _series(sp, "elongation_m", t0)
    out["measured_t_s"], out["measured_tensions_n"] = _series(fb, "tensions_n", t0)
    _, out["measured_length_m"] = _series(fb, "elongation_m", t0)
    # Older logs spelled lambda "lam" on /estimate: each record is read under either key.
    est = [(t, {**p, "lambda": lambda_of(p)}) for t, p in log.messages.get("/estimate", []) if lambda_of(p) is not None]
    out["estimate_t_s"], lam = _series(est, "lambda", t0)
    out["lambda"] = lam.reshape(-1, 6)
    _, std = _series(est, "std", t0)
    out["lambda_std"] = std.reshape(len(est), -1)[:, :6] if len(est) else np.zeros((0, 6))
    truth = log.messages.get("/truth", [])
    out["truth_t_s"], truth_lam = _series(truth, "lambda", t0)
    out["truth_lambda"] = truth_lam.reshape(-1, 6)
    _, tips = _series(truth, "tip_position_m", t0)
    out["truth_tip_m"] = tips.reshape(-1, 3)
    nis: dict[str, tuple[Any, Any, Any]] = {}
    for t, p in est:
        for g in p.get("groups", []):
            if g.get("nis") is not None:
                nis.setdefault(g["name"], ([], [], []))
                nis[g["name"]][0].append((t - t0) / 1e9)
                nis[g["name"]][1].append(g["nis"])
                nis[g["name"]][2].append(g.get("dof", 1))
    out["nis"] = {k: tuple(np.array(v, dtype=float) for v in vals) for k, vals in nis.items()}
    out["estimate_tip_m"] = np.zeros((0, 3))
    if tip_model is not None and len(est):
        tau = np.array([p["tau"] for _, p in est], dtype=float)
        out["estimate_tip_m"] = np.array([tip_model.measure(lam_k, tau_k).tip_position_m
                                          for lam_k, tau_k in zip(out["lambda"], tau, strict=True)])
    out["goal_tip_m"] = None if goal_tip_m is None else np.asarray(goal_tip_m, dtype=float)
    out["events"] = [((t - t0) / 1e9, p.get("kind", "?"), p.get("message", ""))
                     for t, p in log.messages.get("/events", [])]
    return out


def _run_model(log: Any) -> tuple[Any, Any]:
    """(model, goal tip (3,) [m]) from the plan stored in the run log's configuration, or (None, None)."""
    import numpy as np

    from crhil.config import problem_from_dict, robot_from_table
    from crhil.errors import CrhilError
    from crhil.model import StaticsModel

    plan = log.config().get("plan", {})
    try:
        robot = robot_from_table(plan["robot"], "run log", "plan robot.")
        problem = problem_from_dict(plan["problem"], "run log (plan problem)")
    except (KeyError, TypeError, CrhilError):
        return None, None
    model = StaticsModel(robot, problem.world, n_steps=problem.n_steps)
    goal_tip = None
    try:
        from crhil.execution.plan_view import ExecutionPlan

        goal_tip = np.asarray(ExecutionPlan.from_plan_file(plan["source"]).tips[-1])
    except (KeyError, TypeError, CrhilError):
        if problem.goal is not None:
            guess = None if problem.goal.lambda_guess is None else np.array(problem.goal.lambda_guess)
            eq = model.solve(np.array(problem.goal.tau), guess)
            goal_tip = np.asarray(eq.tip_position_m) if eq.converged else None
    return model, goal_tip


def _mark_events(axes: list[Any], events: list[tuple[float, str, str]]) -> None:
    drawn: set[str] = set()
    for t_s, kind, _ in events:
        for family, (color, label, kinds) in EVENT_FAMILIES.items():
            if kind in kinds:
                for k, ax in enumerate(axes):
                    ax.axvline(t_s, color=color, lw=0.9, alpha=0.7, ls="--",
                               label=label if (k == 0 and family not in drawn) else None)
                drawn.add(family)


def _plot_run(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from scipy.stats import chi2

    from crhil.io_paths import atomic_write
    from crhil.records.run_log import read_run_log

    out = Path(args.output)  # checked in run()
    log = read_run_log(args.plan)
    model, goal_tip = _run_model(log)
    s = run_series(log, tip_model=model, goal_tip_m=goal_tip)

    fig, axes = plt.subplots(6, 1, figsize=(11, 15), sharex=True)
    ax_t, ax_l, ax_m, ax_n, ax_nis, ax_tip = axes
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red"]
    for i in range(s["setpoint_tensions_n"].shape[1] if s["setpoint_tensions_n"].ndim == 2 else 0):
        ax_t.plot(s["setpoint_t_s"], s["setpoint_tensions_n"][:, i], color=colors[i % 4], ls="--", lw=1.0,
                  label=f"T{i + 1} setpoint")
    for i in range(s["measured_tensions_n"].shape[1] if s["measured_tensions_n"].ndim == 2 else 0):
        ax_t.plot(s["measured_t_s"], s["measured_tensions_n"][:, i], color=colors[i % 4], lw=0.8, alpha=0.8,
                  label=f"T{i + 1} measured")
    ax_t.set_ylabel("tension [N]")
    ax_l.plot(s["setpoint_t_s"], s["setpoint_length_m"] * 1e3, "k--", lw=1.0, label="setpoint")
    ax_l.plot(s["measured_t_s"], s["measured_length_m"] * 1e3, color="tab:blue", lw=0.8, label="measured")
    ax_l.set_ylabel("length [mm]")
    names = ["m_x", "m_y", "m_z", "n_x", "n_y", "n_z"]
    for ax, idx, unit in ((ax_m, range(0, 3), "N m"), (ax_n, range(3, 6), "N")):
        for j, i in enumerate(idx):
            c = colors[j]
            if len(s["lambda"]):
                ax.plot(s["estimate_t_s"], s["lambda"][:, i], color=c, lw=1.0, label=f"{names[i]} estimate")
                band = 2.0 * s["lambda_std"][:, i]
                ax.fill_between(s["estimate_t_s"], s["lambda"][:, i] - band, s["lambda"][:, i] + band,
                                color=c, alpha=0.2, lw=0)
            if len(s["truth_lambda"]):
                ax.plot(s["truth_t_s"], s["truth_lambda"][:, i], color=c, ls=":", lw=1.4, label=f"{names[i]} truth")
        ax.set_ylabel(f"lambda [{unit}]\n(estimate +-2 sigma)")
    for k, (name, (t_s, nis, dof)) in enumerate(sorted(s["nis"].items())):
        c = colors[k % 4]
        ax_nis.semilogy(t_s, np.maximum(nis, 1e-6), color=c, lw=0.8, label=f"NIS {name}")
        d = int(np.median(dof))
        lo, hi = chi2.ppf([(1 - NIS_BOUND_PROBABILITY) / 2, (1 + NIS_BOUND_PROBABILITY) / 2], d)
        ax_nis.axhline(lo, color=c, ls=":", lw=0.8)
        ax_nis.axhline(hi, color=c, ls=":", lw=0.8)
    ax_nis.set_ylabel(f"NIS\n(dotted: {NIS_BOUND_PROBABILITY:.0%} chi^2)")
    if len(s["estimate_tip_m"]) and len(s["truth_tip_m"]):
        true_at_est = np.array([np.interp(s["estimate_t_s"], s["truth_t_s"], s["truth_tip_m"][:, i])
                                for i in range(3)]).T
        err = np.linalg.norm(s["estimate_tip_m"] - true_at_est, axis=1) * 1e3
        ax_tip.plot(s["estimate_t_s"], err, color="tab:blue", lw=1.0, label="estimate vs truth")
    if s["goal_tip_m"] is not None:
        if len(s["estimate_tip_m"]):
            ax_tip.plot(s["estimate_t_s"], np.linalg.norm(s["estimate_tip_m"] - s["goal_tip_m"], axis=1) * 1e3,
                        color="tab:green", lw=1.0, label="estimate to goal")
        if len(s["truth_tip_m"]):
            ax_tip.plot(s["truth_t_s"], np.linalg.norm(s["truth_tip_m"] - s["goal_tip_m"], axis=1) * 1e3,
                        color="k", ls=":", lw=1.2, label="truth to goal")
    ax_tip.set_ylabel("tip error [mm]")
    ax_tip.set_xlabel("time since the run's first record [s]")
    _mark_events(list(axes), s["events"])
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, ncol=4, loc="best", framealpha=0.5)
    run_cfg = log.config().get("run", {})
    kind = "simulated" if run_cfg.get("sim") else "rig"
    state = "complete" if log.complete else "cut short (no footer)"
    fig.suptitle(f"{Path(args.plan).name}: {kind} run, {state}; {len(s['measured_t_s'])} control cycles logged")
    fig.tight_layout()
    try:
        with atomic_write(out, "-o") as fh:
            fig.savefig(fh, dpi=90, format="png")
    finally:
        plt.close(fig)
    return 0
