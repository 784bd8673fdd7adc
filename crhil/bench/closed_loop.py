"""``crhil bench closed-loop``: the closed loop under model error, against the open loop.

A lab's world is never its problem file. For each problem this draws
seeded true worlds and rigs that differ from the plan's the way a lab's
do, and runs the plan in each twice through the command a user runs,
``crhil execute PLAN --sim --fast --world W.toml --rig R.toml --json``:
once open loop (``--no-estimator``) and once closed loop. It reports what
a lab would ask of the loop:

- the fraction of runs whose true tip ended within the goal tolerance;
- replans (median and total);
- false successes: a run judged complete (by its exit, or by what its
  estimate alone would have said, ``completed_by_estimate``: the rig's
  rule) while the true tip is out of tolerance;
- NEES consistency: of the ``/estimate`` samples after the first second,
  the fraction of normalised lambda errors against ``/truth`` within 3
  sigma, per component (on a consistent filter, 99.7 %);
- failed ramp-downs (the summary's ``ramp_failed``, or the event).

With ``--tip-tracker NOISE_MM`` a third mode, ``tracked``, runs the closed
loop with an emulated tip tracker (``TRACKER_RATE_HZ``, white noise of
that sigma, a registration offset drawn per world from
``--registration-mm``, which the host's robot file states as its sigma):
the same worlds, the same rigs otherwise.

The perturbations, per world (each drawn independently):

- every obstacle shifted by a vector of uniform direction and a length
  uniform in [0, ``SHIFT_M``];
- its stiffness times a factor log-uniform in [1/``STIFFNESS_FACTOR``,
  ``STIFFNESS_FACTOR``];
- its field radius times U(1 - ``FIELD_RADIUS_FRACTION``, 1 +
  ``FIELD_RADIUS_FRACTION``), kept above ``SOLID_MARGIN`` times its solid
  radius;
- the backbone's Young's modulus times U(1 - ``MODULUS_FRACTION``, 1 +
  ``MODULUS_FRACTION``), in the rig file (``[rig.robot]``).

A world whose true start collides (or has no equilibrium near the plan's)
is redrawn; the report says how many were. Everything is seeded and runs
on the simulated clock, so the same seed gives the same report on any
machine (the rod model's arithmetic aside, as for plans). Plans: the
shipped ``plans/NAME.mcap`` where it exists and was made for the bundled
problem; otherwise (and for a user's problem file) ``crhil plan`` with
the default planner and seed ``PLAN_SEED`` into a temporary directory.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import zlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from crhil.errors import ConfigError

DEFAULT_PROBLEMS = ("scenario2", "bar", "branches", "excursion")
SHIFT_M = 5e-3
STIFFNESS_FACTOR = 2.0
FIELD_RADIUS_FRACTION = 0.15
SOLID_MARGIN = 1.05
MODULUS_FRACTION = 0.10
PLAN_SEED = 0
# Redraws allowed per world before the bench gives up on a problem.
MAX_REDRAWS = 50
# NEES samples: after this much of the estimate's time; estimates interpolated
# to a truth sample only between neighbours this close.
NEES_SKIP_S = 1.0
NEES_BRACKET_S = 0.025
NEES_BOUND_SIGMA = 3.0
JOBS = 2
MODES = ("open", "closed")
TRACKED = "tracked"
# An EM tracker's rate (NDI Aurora: 40 Hz).
TRACKER_RATE_HZ = 40.0
_REPO_PLANS = Path(__file__).resolve().parent.parent.parent / "plans"


@dataclass(frozen=True, slots=True)
class BenchProblem:
    """One problem to run: its name, its file, the plan, and where the plan came from."""

    name: str
    path: Path
    plan_path: Path
    plan_source: str


@dataclass(frozen=True, slots=True)
class TrueWorld:
    """One drawn world: the problem file and rig file it was written to, and what was drawn
    (with a tracker: the rig with the tracker and the host's robot file that states it)."""

    index: int
    world_path: Path
    rig_path: Path
    drawn: dict[str, Any]
    tracked_rig_path: Path | None = None
    tracked_robot_path: Path | None = None


@dataclass(frozen=True, slots=True)
class Tracker:
    """The bench's tip tracker: its noise and its registration's sigma, per axis [m]."""

    noise_std_m: float
    registration_std_m: float


def parse_problems(text: str | None) -> list[str]:
    """The ``--problems`` list: bundled names and problem files (PATH.toml), comma-separated."""
    from crhil.bench.statics import BUNDLED_PROBLEMS

    if text is None:
        return list(DEFAULT_PROBLEMS)
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ConfigError("--problems: give at least one bundled problem or problem file")
    for item in items:
        if item not in BUNDLED_PROBLEMS and not Path(item).is_file():
            raise ConfigError(f"--problems: {item!r} is neither a bundled problem "
                              f"({', '.join(BUNDLED_PROBLEMS)}) nor a problem file")
    return items


def _problem_file(item: str, tmp: Path) -> Path:
    from importlib import resources

    from crhil.bench.statics import BUNDLED_PROBLEMS

    if item in BUNDLED_PROBLEMS and not Path(item).is_file():
        path = tmp / f"{item}.toml"
        path.write_text(resources.files("crhil.problems").joinpath(f"{item}.toml").read_text())
        return path
    return Path(item)


def _load(path: Path):  # type: ignore[no-untyped-def]
    from crhil.config import load_problem

    problem = load_problem(str(path))
    if problem.start is None or problem.goal is None:
        raise ConfigError(f"{path}: a closed-loop benchmark needs a [start] and a [goal]")
    return problem


def _shipped_plan_matches(plan_path: Path, problem: Any) -> bool:
    """Whether a shipped plan was made for this problem: its robot, world and ends."""
    from crhil.execution.plan_view import ExecutionPlan

    try:
        plan = ExecutionPlan.from_plan_file(plan_path)
    except Exception:  # noqa: BLE001 — an unreadable shipped plan is planned afresh
        return False
    return bool(plan.world == problem.world and problem.robot.matches(plan.robot)
                and np.allclose(plan.taus[0], problem.start.tau, atol=1e-12)
                and np.allclose(plan.taus[-1], problem.goal.tau, atol=1e-12))


def _crhil(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "crhil", *args], capture_output=True, text=True, check=False)


def prepare_problem(item: str, tmp: Path) -> BenchProblem:
    """The problem's file and a plan for it (shipped, or planned here)."""
    from crhil.bench.statics import BUNDLED_PROBLEMS

    path = _problem_file(item, tmp)
    problem = _load(path)
    name = item if item in BUNDLED_PROBLEMS else path.stem
    shipped = _REPO_PLANS / f"{item}.mcap"
    if item in BUNDLED_PROBLEMS and shipped.is_file() and _shipped_plan_matches(shipped, problem):
        return BenchProblem(name, path, shipped, f"shipped {shipped.name}")
    plan_path = tmp / f"{name}-{zlib.crc32(str(path).encode()):08x}.mcap"
    out = _crhil("plan", str(path), "-o", str(plan_path), "--seed", str(PLAN_SEED), "--json")
    if out.returncode != 0 or not plan_path.is_file():
        why = (out.stderr.strip().splitlines() or [f"exit {out.returncode}"])[-1]
        raise ConfigError(f"{path}: planning failed ({why})")
    return BenchProblem(name, path, plan_path, f"planned here (default planner, seed {PLAN_SEED})")


def _perturbed_obstacle(obstacle: Any, rng: np.random.Generator) -> tuple[Any, dict[str, float]]:
    direction = rng.normal(size=3)
    direction /= max(float(np.linalg.norm(direction)), 1e-300)
    shift = direction * rng.uniform(0.0, SHIFT_M)
    stiffness = math.exp(rng.uniform(-math.log(STIFFNESS_FACTOR), math.log(STIFFNESS_FACTOR)))
    field = rng.uniform(1.0 - FIELD_RADIUS_FRACTION, 1.0 + FIELD_RADIUS_FRACTION)
    field_radius = max(obstacle.field_radius_m * field, SOLID_MARGIN * obstacle.radius_m)
    moved = replace(obstacle, start_m=tuple(float(v) for v in np.add(obstacle.start_m, shift)),
                    end_m=tuple(float(v) for v in np.add(obstacle.end_m, shift)),
                    stiffness_n_per_m2=obstacle.stiffness_n_per_m2 * stiffness, field_radius_m=field_radius)
    return moved, {"shift_mm": float(np.linalg.norm(shift) * 1e3), "shift_m": [float(v) for v in shift],
                   "stiffness_factor": stiffness,
                   "field_radius_factor": field_radius / obstacle.field_radius_m}


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(float(value))


def world_toml(world: Any, name: str) -> str:
    """A problem file holding ``world`` alone (what ``--world`` reads)."""
    lines = [f"name = {json.dumps(name)}", ""]
    for obstacle in world.obstacles:
        lines.append("[[obstacle]]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in obstacle.as_dict().items()]
        lines.append("")
    lines += ["[world]", f"tip_wrench_world = {_toml_value(world.tip_wrench_world)}", ""]
    return "\n".join(lines)


def _start_is_free(problem: Any, world: Any, robot: Any, plan: Any) -> bool:
    """The true start: an equilibrium near the plan's at the start's tau, clear of every solid."""
    from crhil.model import StaticsModel

    model = StaticsModel(robot, world, n_steps=plan.n_steps)
    eq = model.solve(np.asarray(plan.taus[0], dtype=float), np.asarray(plan.lams[0], dtype=float))
    return bool(eq.converged and eq.clearance_m > 0.0)


def _goal_reachable(world: Any, robot: Any, plan: Any) -> tuple[bool, str]:
    """Whether the true world has a usable equilibrium, on the goal's branch, whose tip is the goal's,
    and if not, why: ``"inside a core"`` (a minimum reaches the tip only with the backbone in an
    object's solid core, the planner's keep-out) or ``"no minimum found"`` (the search finds none).

    A shifted object can put the goal's tip inside its solid, or leave no
    minimum of the energy there: no controller reaches such a goal, and the
    figures say how many of the misses are of that kind. The search is the
    closed loop's own (``goal_search``), in the true world.
    """
    from crhil.execution.goal import goal_search
    from crhil.model import StaticsModel
    from crhil.model.stability import Check, Verdict, morse_index

    model = StaticsModel(robot, world, n_steps=plan.n_steps)
    tip, lam, tau = plan.tips[-1], np.asarray(plan.lams[-1], dtype=float), np.asarray(plan.taus[-1], dtype=float)
    if goal_search(model, tip, lam, tau, Check(explain=False), tolerance_m=1e-4) is not None:
        return True, ""
    # The same search among minima whatever their clearance.
    def minimum_anywhere(m: Any, eq: Any) -> Verdict:
        return Verdict(bool(eq.converged and eq.rank_stable and morse_index(m, eq) == 0), "")

    inside = goal_search(model, tip, lam, tau, minimum_anywhere, tolerance_m=1e-4)
    return False, ("inside a core" if inside is not None and not inside.collision_free else "no minimum found")


def draw_worlds(bench: BenchProblem, n: int, seed: int, tmp: Path,
                tracker: Tracker | None = None) -> tuple[list[TrueWorld], int]:
    """``n`` true worlds and rigs for ``bench`` (files in ``tmp``), and how many draws were redrawn.

    The tracker's offsets come from a generator of their own: the worlds are
    the same with and without one."""
    from crhil.execution.plan_view import ExecutionPlan

    problem = _load(bench.path)
    plan = ExecutionPlan.from_plan_file(bench.plan_path)
    rng = np.random.default_rng([seed, zlib.crc32(bench.name.encode())])
    offsets = np.random.default_rng([seed, zlib.crc32(bench.name.encode()), 1])
    worlds: list[TrueWorld] = []
    redrawn = 0
    for index in range(n):
        for _ in range(MAX_REDRAWS):
            drawn: dict[str, Any] = {"obstacles": []}
            obstacles = []
            for obstacle in plan.world.obstacles:
                moved, what = _perturbed_obstacle(obstacle, rng)
                obstacles.append(moved)
                drawn["obstacles"].append(what)
            modulus = rng.uniform(1.0 - MODULUS_FRACTION, 1.0 + MODULUS_FRACTION)
            drawn["youngs_modulus_factor"] = modulus
            world = replace(plan.world, obstacles=tuple(obstacles))
            robot = replace(plan.robot, youngs_modulus_pa=plan.robot.youngs_modulus_pa * modulus)
            if _start_is_free(problem, world, robot, plan):
                break
            redrawn += 1
        else:
            raise ConfigError(f"{bench.path}: {MAX_REDRAWS} draws in a row put the true start in a collision")
        drawn["goal_reachable"], drawn["goal_unreachable_why"] = _goal_reachable(world, robot, plan)
        world_path = tmp / f"{bench.name}-world{index}.toml"
        rig_path = tmp / f"{bench.name}-rig{index}.toml"
        world_path.write_text(world_toml(world, f"{bench.name} true world {index}"))
        rig = f"[rig]\nseed = {index}\n\n[rig.robot]\nyoungs_modulus_pa = {robot.youngs_modulus_pa!r}\n"
        rig_path.write_text(rig)
        tracked_rig = tracked_robot = None
        if tracker is not None:
            offset = offsets.normal(0.0, tracker.registration_std_m, 3)
            drawn["tracker_offset_m"] = [float(v) for v in offset]
            tracked_rig = tmp / f"{bench.name}-rig{index}-tracked.toml"
            tracked_rig.write_text(rig + tracker_rig_toml(tracker, offset))
            tracked_robot = tmp / f"{bench.name}-robot-tracked.toml"
            if not tracked_robot.is_file():
                tracked_robot.write_text(tracker_robot_toml(plan.robot, tracker))
        worlds.append(TrueWorld(index, world_path, rig_path, drawn, tracked_rig, tracked_robot))
    return worlds, redrawn


def tracker_rig_toml(tracker: Tracker, offset: np.ndarray) -> str:
    """The emulated tracker's table of a rig file: its rate, noise and registration error."""
    return (f"\n[tip_tracker]\nrate_hz = {TRACKER_RATE_HZ!r}\nnoise_std_m = {tracker.noise_std_m!r}\n"
            f"registration_offset_m = {_toml_value([float(v) for v in offset])}\n")


def tracker_robot_toml(robot: Any, tracker: Tracker) -> str:
    """The host's robot file: the plan's robot and what the host knows of the tracker."""
    lines = ["[robot]"] + [f"{k} = {v!r}" for k, v in robot.fingerprint().items()]
    lines += ["", "[tip_tracker]", f"noise_std_m = {tracker.noise_std_m!r}",
              f"registration_std_m = {tracker.registration_std_m!r}", f"rate_hz = {TRACKER_RATE_HZ!r}", ""]
    return "\n".join(lines)


def nees_within(log_path: Path) -> tuple[int, np.ndarray]:
    """(samples, per-component count within 3 sigma) of the run's lambda estimate against its truth.

    Each ``/truth`` sample after the first ``NEES_SKIP_S`` of estimates is
    compared with the estimate interpolated to its time (the instant the
    emulator's plant computed it) between the two estimates around it (at
    most ``NEES_BRACKET_S`` apart).
    """
    from crhil.records.run_log import read_run_log

    log = read_run_log(log_path)
    estimates = [(t, p) for t, p in log.messages.get("/estimate", []) if p.get("std") is not None]
    within = np.zeros(6, dtype=int)
    if not estimates:
        return 0, within
    times = np.array([t for t, _ in estimates], dtype=float) / 1e9
    lam = np.array([p.get("lam", p.get("lambda"))[:6] for _, p in estimates], dtype=float)
    std = np.array([[math.nan if s is None else s for s in p["std"][:6]] for _, p in estimates], dtype=float)
    samples = 0
    for t_ns, truth in log.messages.get("/truth", []):
        # The truth of the instant the plant computed it (it runs below the drives' rate).
        t = (t_ns - truth.get("plant_age_ns", 0)) / 1e9
        if t < times[0] + NEES_SKIP_S:
            continue
        k = int(np.searchsorted(times, t))
        if k == 0 or k >= len(times) or times[k] - times[k - 1] > NEES_BRACKET_S:
            continue
        w = (t - times[k - 1]) / (times[k] - times[k - 1])
        est = (1 - w) * lam[k - 1] + w * lam[k]
        sigma = (1 - w) * std[k - 1] + w * std[k]
        error = np.abs(est - np.asarray(truth["lambda"], dtype=float)) / sigma
        samples += 1
        within += (error <= NEES_BOUND_SIGMA)
    return samples, within


def run_one(bench: BenchProblem, world: TrueWorld, mode: str, tmp: Path, tolerance_mm: float) -> dict[str, Any]:
    """One ``crhil execute`` run; its outcome (no wall-clock figure among them)."""
    log_path = tmp / f"{bench.name}-world{world.index}-{mode}.mcap"
    rig = world.tracked_rig_path if mode == TRACKED else world.rig_path
    args = ["execute", str(bench.plan_path), "--sim", "--fast", "--world", str(world.world_path),
            "--rig", str(rig), "--log", str(log_path), "--json"]
    if mode == "open":
        args.append("--no-estimator")
    if mode == TRACKED:
        args += ["--robot", str(world.tracked_robot_path)]
    out = _crhil(*args)
    try:
        summary = json.loads(out.stdout)
    except json.JSONDecodeError:
        why = (out.stderr.strip().splitlines() or [f"exit {out.returncode}"])[-1]
        return {"world": world.index, "mode": mode, "goal_reachable": world.drawn["goal_reachable"],
                "goal_unreachable_why": world.drawn.get("goal_unreachable_why", ""),
                "exit_code": out.returncode, "reason": "no summary",
                "message": why, "within_tolerance": False, "false_success": False, "replans": 0,
                "ramp_failed": False, "nees_samples": 0, "nees_within": [0] * 6,
                "theta_excited": 0, "theta_within": 0}
    error = summary.get("final_tip_error_mm")
    within = error is not None and error <= tolerance_mm
    claimed = bool(summary.get("completed")) or bool(summary.get("completed_by_estimate"))
    ramp_failed = summary.get("ramp_failed") is not None
    samples, nees = (0, np.zeros(6, dtype=int))
    theta_within = (0, 0)
    if log_path.is_file():
        from crhil.records.run_log import read_run_log

        log = read_run_log(log_path)
        ramp_failed = ramp_failed or any(e.get("kind") == "ramp_failed" for e in log.payloads("/events"))
        if mode != "open":
            samples, nees = nees_within(log_path)
            theta_within = _world_within(log, world.drawn)
        log_path.unlink()  # a run log is tens of MB; the outcome is kept
    return {
        "world": world.index, "mode": mode, "goal_reachable": world.drawn["goal_reachable"],
                "goal_unreachable_why": world.drawn.get("goal_unreachable_why", ""),
        "exit_code": summary.get("exit_code", out.returncode),
        "reason": summary.get("reason"), "completed": bool(summary.get("completed")),
        "completed_by_estimate": summary.get("completed_by_estimate"),
        "final_tip_error_mm": error,
        "final_tip_error_estimated_mm": summary.get("final_tip_error_estimated_mm"),
        "final_tip_error_estimated_sigma_mm": summary.get("final_tip_error_estimated_sigma_mm"),
        "within_tolerance": within, "false_success": claimed and not within,
        "replans": int(summary.get("replans") or 0), "ramp_failed": ramp_failed,
        "nees_samples": samples, "nees_within": [int(v) for v in nees],
        "theta_excited": theta_within[0], "theta_within": theta_within[1],
    }


def _world_within(log: Any, drawn: dict[str, Any]) -> tuple[int, int]:
    """(excited parameters, those within 3 sigma of the drawn truth) of the run's last world estimate.

    The truth in the filter's parameters: each object's shift, log
    stiffness factor and log field-radius factor, the log modulus factor.
    """
    worlds = [p["world"] for p in log.payloads("/estimate") if p.get("world")]
    if not worlds:
        return 0, 0
    last = worlds[-1]
    truth = []
    for ob in drawn["obstacles"]:
        truth += [*ob["shift_m"], math.log(ob["stiffness_factor"]), math.log(ob["field_radius_factor"])]
    truth.append(math.log(drawn["youngs_modulus_factor"]))
    if any(name.startswith("tracker.") for name in last["names"]):
        truth += drawn["tracker_offset_m"]
    excited = set(last["excited"])
    pairs = [(t, v, sd) for name, t, v, sd in zip(last["names"], truth, last["theta"], last["std"], strict=True)
             if name in excited and sd]
    return len(pairs), sum(abs(v - t) <= 3.0 * sd for t, v, sd in pairs)


def _mode_figures(runs: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(runs)
    replans = [r["replans"] for r in runs]
    samples = sum(r["nees_samples"] for r in runs)
    within = np.sum([r["nees_within"] for r in runs], axis=0) if runs else np.zeros(6)
    exits: dict[str, int] = {}
    for r in runs:
        exits[str(r["exit_code"])] = exits.get(str(r["exit_code"]), 0) + 1
    reachable = [r for r in runs if r["goal_reachable"]]
    return {
        "runs": n,
        "within_tolerance": sum(r["within_tolerance"] for r in runs) / n if n else None,
        "goal_reachable": len(reachable),
        "goal_unreachable_why": {why: sum(r.get("goal_unreachable_why") == why for r in runs)
                                 for why in sorted({r.get("goal_unreachable_why") or "" for r in runs} - {""})},
        "within_tolerance_reachable": (sum(r["within_tolerance"] for r in reachable) / len(reachable)
                                       if reachable else None),
        "replans_median": float(np.median(replans)) if replans else None,
        "replans_total": int(sum(replans)),
        "false_successes": sum(r["false_success"] for r in runs),
        "nees_samples": samples,
        "nees_within_3sigma": float(np.sum(within) / (6 * samples)) if samples else None,
        "nees_within_3sigma_per_component": [float(w / samples) for w in within] if samples else None,
        "failed_ramps": sum(r["ramp_failed"] for r in runs),
        "theta_within_3sigma": (sum(r["theta_excited"] and r["theta_within"] for r in runs)
                                / max(1, sum(r["theta_excited"] for r in runs))) if any(
                                    r["theta_excited"] for r in runs) else None,
        "exit_codes": dict(sorted(exits.items())),
    }


@dataclass(frozen=True, slots=True)
class ClosedLoopReport:
    """Per problem and mode, the figures; the runs themselves in ``as_json``."""

    seed: int
    worlds: int
    tolerance_mm: float
    problems: list[dict[str, Any]]
    tracker: Tracker | None = None

    @property
    def modes(self) -> tuple[str, ...]:
        return MODES + ((TRACKED,) if self.tracker is not None else ())

    def as_json(self) -> dict[str, Any]:
        return {"bench": "closed-loop", "seed": self.seed, "worlds": self.worlds,
                "goal_tip_tolerance_mm": self.tolerance_mm,
                "tip_tracker": None if self.tracker is None else {
                    "rate_hz": TRACKER_RATE_HZ, "noise_std_m": self.tracker.noise_std_m,
                    "registration_std_m": self.tracker.registration_std_m},
                "perturbation": {"shift_max_mm": SHIFT_M * 1e3, "stiffness_factor": [1 / STIFFNESS_FACTOR,
                                 STIFFNESS_FACTOR], "field_radius_fraction": FIELD_RADIUS_FRACTION,
                                 "youngs_modulus_fraction": MODULUS_FRACTION},
                "problems": self.problems}

    def as_text(self) -> str:
        lines = [f"closed loop under model error: {self.worlds} true worlds per problem, seed {self.seed}; "
                 f"shifts <= {SHIFT_M * 1e3:g} mm, stiffness x{1 / STIFFNESS_FACTOR:g}-{STIFFNESS_FACTOR:g}, "
                 f"field radius +-{FIELD_RADIUS_FRACTION:.0%}, E +-{MODULUS_FRACTION:.0%}; "
                 f"tolerance {self.tolerance_mm:g} mm (ground truth)"
                 + ("" if self.tracker is None else
                    f"; tracked: the closed loop with a tip tracker, {self.tracker.noise_std_m * 1e3:g} mm noise, "
                    f"registration sigma {self.tracker.registration_std_m * 1e3:g} mm, {TRACKER_RATE_HZ:g} Hz"),
                 f"{'problem':<12} {'mode':<7} {'runs':>4} {'within':>7} {'reach':>5} {'within/reach':>12} "
                 f"{'replans':>11} {'false':>5} "
                 f"{'NEES 3sig':>9} {'theta 3sig':>10} {'ramps':>5}  exit codes"]
        for p in self.problems:
            for mode in self.modes:
                f = p["modes"][mode]
                within = "-" if f["within_tolerance"] is None else f"{f['within_tolerance']:.0%}"
                nees = "-" if f["nees_within_3sigma"] is None else f"{f['nees_within_3sigma']:.0%}"
                replans = "-" if f["replans_median"] is None else f"{f['replans_median']:g}/{f['replans_total']}"
                exits = " ".join(f"{k}:{v}" for k, v in f["exit_codes"].items())
                reach = ("-" if f["within_tolerance_reachable"] is None
                         else f"{f['within_tolerance_reachable']:.0%}")
                theta = "-" if f["theta_within_3sigma"] is None else f"{f['theta_within_3sigma']:.0%}"
                lines.append(f"{p['problem']:<12} {mode:<7} {f['runs']:>4} {within:>7} {f['goal_reachable']:>5} "
                             f"{reach:>12} {replans:>11} "
                             f"{f['false_successes']:>5} {nees:>9} {theta:>10} {f['failed_ramps']:>5}  {exits}")
        lines.append("within: true tip within the tolerance; reach: worlds whose goal tip a usable equilibrium "
                     "on the goal's branch reaches (within/reach: the fraction within among them); replans: median/total; false: completed (by exit or "
                     "by the estimate's 3-sigma verdict) with the truth out of tolerance; NEES 3sig: lambda samples "
                     "after the first second within 3 sigma of the truth (closed loop only); theta 3sig: the last world "
                     "estimate's excited parameters within 3 sigma of the drawn world; ramps: failed ramp-downs")
        for p in self.problems:
            why = p["modes"][MODES[0]]["goal_unreachable_why"]
            unreachable = sum(why.values())
            lines.append(f"{p['problem']}: plan {p['plan']}; {p['redrawn']} draws redrawn (no true start "
                         "equilibrium from the plan's, or one in a collision); "
                         + (f"{unreachable} goals out of reach (" + ", ".join(f"{k}: {v}" for k, v in why.items())
                            + ")" if unreachable else "every goal reachable"))
        return "\n".join(lines)


def run_closed_loop_bench(problems: Sequence[str], *, worlds: int, seed: int, jobs: int = JOBS,
                          progress: bool = True, tracker: Tracker | None = None) -> ClosedLoopReport:
    """Draw, run and tally (see the module docstring)."""
    from crhil.execution.executor import ExecutionSettings

    if worlds <= 0:
        raise ConfigError(f"--worlds must be a positive integer, got {worlds}")
    tolerance = ExecutionSettings().goal_tip_tolerance_mm
    results = []
    with tempfile.TemporaryDirectory(prefix="crhil-bench-closed-loop-") as tmp_name:
        tmp = Path(tmp_name)
        for item in problems:
            bench = prepare_problem(item, tmp)
            drawn, redrawn = draw_worlds(bench, worlds, seed, tmp, tracker)
            modes = MODES + ((TRACKED,) if tracker is not None else ())
            tasks = [(w, mode) for w in drawn for mode in modes]
            with ThreadPoolExecutor(max_workers=jobs) as pool:
                runs = list(pool.map(lambda task, b=bench: run_one(b, task[0], task[1], tmp, tolerance), tasks))
            if progress:
                done = sum(r["within_tolerance"] for r in runs if r["mode"] == "closed")
                sys.stderr.write(f"closed-loop bench: {bench.name}: {len(runs)} runs, closed loop within "
                                 f"tolerance {done}/{worlds}\n")
                sys.stderr.flush()
            results.append({
                "problem": bench.name, "plan": bench.plan_source, "redrawn": redrawn,
                "modes": {mode: _mode_figures([r for r in runs if r["mode"] == mode]) for mode in modes},
                "worlds": [w.drawn for w in drawn],
                "runs": runs,
            })
    return ClosedLoopReport(seed=seed, worlds=worlds, tolerance_mm=tolerance, problems=results, tracker=tracker)


def run_from_args(args: argparse.Namespace) -> ClosedLoopReport:
    tracker = (None if getattr(args, "tip_tracker", None) is None
               else Tracker(args.tip_tracker * 1e-3, args.registration_mm * 1e-3))
    return run_closed_loop_bench(parse_problems(args.problems), worlds=args.worlds, seed=args.seed,
                                 jobs=args.jobs if args.jobs is not None else JOBS, progress=not args.json,
                                 tracker=tracker)
