"""``crhil bench planners``: every planner on every bundled problem, Table I side by side, and OMPL.

Two tables from one run, the same seeds everywhere (300 nodes each):

- **the suite**: every planner of ``crhil.planning.registry`` on every
  bundled problem (``crhil.bench.statics.BUNDLED_PROBLEMS``) with our
  settings, in energy stability except scenario 1 (rank: its start is a
  saddle of the energy). The row of the planner ``crhil plan`` uses by
  default carries ``default: true``. OMPL's best planners per problem on
  AtlasStateSpace (``crhil.bench.ompl_peer.candidates``, the best one or
  two measured there; any set with ``--ompl-planners``, ``all`` for every
  one; the best that ran flagged ``ompl_best: true``) run on the same
  problems, modes, tension box and validity check, one subprocess per seed
  (``--jobs`` at once: each measures its own CPU time), stopped at its
  first path or its CPU limit.
  ``vs_ompl`` puts the default planner's time to its first path beside
  OMPL's best, per problem (CPU time, and wall).
- **Table I**: the paper's three planners and our default on scenarios 1
  and 2 in the paper's rank stability, with the paper's settings
  (``--paper-settings``) and with ours side by side, next to the paper's
  published numbers.

Medians over successful runs; ``time_s`` is the whole run, ``first_s`` the
wall time to the first path, ``first_cpu_s_median`` its CPU time (ours:
only with ``--first-path``, where a run's CPU time is that to its path).
A progress line per row on stderr on a TTY.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.bench.statics import BUNDLED_PROBLEMS, bundled_problem
from crhil.planning.registry import DEFAULT_PLANNER, PAPER_PLANNERS, PLANNERS

TABLE_I_PROBLEMS = ("scenario1", "scenario2")
# Scenario 1's start is a saddle of the energy: it plans in the paper's rank stability.
SUITE_STABILITY = {"scenario1": "rank"}
OMPL_PREFIX = "ompl-atlas-"
# Wang & Chen, Table I (Matlab, 8 cores, 5 seeds, 300 nodes): samples before
# a path, path cost [mm], total time [s]; None where RRT*-tau found no path.
PAPER_TABLE = {
    ("scenario1", "rrt-star-tau"): (None, None, 2242.9),
    ("scenario1", "rrt-star-lambda-tau"): (49.6, 106.6, 1514.4),
    ("scenario1", "atlas-rrt-star"): (54.6, 93.2, 763.1),
    ("scenario2", "rrt-star-tau"): (None, None, 2974.7),
    ("scenario2", "rrt-star-lambda-tau"): (127.2, 125.4, 2305.7),
    ("scenario2", "atlas-rrt-star"): (92.6, 153.4, 897.7),
}


def suite_stability(problem: str) -> str:
    """The stability a problem is benchmarked in: a bundled problem's suite mode; a file's ``[planner]``
    ``stability`` (default energy)."""
    if problem in BUNDLED_PROBLEMS:
        return SUITE_STABILITY.get(problem, "energy")
    return str(load_bench_problem(problem).planner.get("stability", "energy"))


def load_bench_problem(problem: str):  # type: ignore[no-untyped-def]
    """A bundled problem by name, else the problem file at that path (``crhil.config.load_problem``)."""
    if problem in BUNDLED_PROBLEMS:
        return bundled_problem(problem)
    from crhil.config import load_problem

    return load_problem(problem)


def _median(values: list[Any]) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def summarise(runs: list[Any], cpu_s: list[float] | None = None, first_path: bool = False) -> dict[str, Any]:
    """The medians of a list of ``PlanResult`` (one per seed); ``cpu_s``: each run's process CPU time [s].

    ``first_path``: the runs stopped at their first path, so a successful
    run's CPU time is its CPU time to the first path.
    """
    from crhil.planning import PlanStatus

    ok = [r for r in runs if r.success]
    ok_cpu = [c for r, c in zip(runs, cpu_s or [], strict=False) if r.success]
    invalid = sorted({r.message for r in runs if r.status is PlanStatus.INVALID_START})
    return {
        "runs": len(runs), "successes": len(ok), "success_rate": len(ok) / len(runs) if runs else 0.0,
        "samples_median": _median([r.stats.samples_to_first_path for r in ok]),
        "cost_mm_median": _median([r.cost_mm for r in ok]),
        "time_s_median": _median([r.stats.time_s for r in runs]),
        # Wall time on a shared machine counts the other jobs too; CPU time much less so.
        "cpu_s_median": _median(list(cpu_s)) if cpu_s else None,
        "time_to_first_path_s_median": _median([r.stats.time_to_first_path_s for r in ok]),
        "first_cpu_s_median": _median(ok_cpu) if first_path else None,
        "projections_median": _median([r.stats.projections for r in runs]),
        "nodes_median": _median([r.stats.nodes for r in runs]),
        "invalid_start": invalid[0] if invalid else "",
    }


def _summarise_ompl(runs: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in runs if r.get("success")]
    return {
        "runs": len(runs), "successes": len(ok), "success_rate": len(ok) / len(runs) if runs else 0.0,
        "samples_median": _median([r.get("nodes") for r in ok]),
        "cost_mm_median": _median([r.get("cost_mm") for r in ok]),
        "time_s_median": _median([r.get("time_s") for r in runs]),
        "cpu_s_median": _median([r.get("cpu_s") for r in runs]),
        "time_to_first_path_s_median": _median([r.get("time_s") for r in ok]),
        "first_cpu_s_median": _median([r.get("cpu_s") for r in ok]),
        "projections_median": None,
        "nodes_median": _median([r.get("nodes") for r in runs]),
        # OMPL checks validity at its states only: its paths re-checked with crhil's continuation edge test.
        "paths_valid": sum(bool(r.get("path_valid")) for r in ok),
        "errors": sorted({r["error"] for r in runs if "error" in r}),
    }


def _ompl_better(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether OMPL row ``a`` beats ``b``: more successes, then less CPU time to the first path."""
    inf = float("inf")
    ka = (-a["successes"], a["first_cpu_s_median"] if a["first_cpu_s_median"] is not None else inf)
    kb = (-b["successes"], b["first_cpu_s_median"] if b["first_cpu_s_median"] is not None else inf)
    return ka < kb


def vs_ompl(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per problem, the default planner's row beside OMPL's best row (when both ran)."""
    out = []
    for problem in dict.fromkeys(r["problem"] for r in rows):
        ours = next((r for r in rows if r["problem"] == problem and r.get("default")), None)
        best = next((r for r in rows if r["problem"] == problem and r.get("ompl_best")), None)
        if ours is None or best is None:
            continue
        out.append({"problem": problem, "ours": ours["planner"], "ompl": best["planner"],
                    "ours_successes": ours["successes"], "ompl_successes": best["successes"],
                    "runs": ours["runs"],
                    "ours_first_cpu_s": ours.get("first_cpu_s_median"), "ompl_first_cpu_s": best["first_cpu_s_median"],
                    "ours_first_s": ours["time_to_first_path_s_median"], "ompl_first_s": best["time_to_first_path_s_median"],
                    # OMPL's median over ours: > 1 where ours is faster.
                    "cpu_ratio": _ratio(best.get("first_cpu_s_median"), ours.get("first_cpu_s_median")),
                    "wall_ratio": _ratio(best.get("time_to_first_path_s_median"),
                                         ours.get("time_to_first_path_s_median"))})
    return out


def _ratio(theirs: float | None, ours: float | None) -> float | None:
    return None if theirs is None or ours is None or ours <= 0.0 else float(theirs / ours)


@dataclass
class PlannerBenchReport:
    rows: list[dict[str, Any]] = field(default_factory=list)
    table_i: list[dict[str, Any]] = field(default_factory=list)
    seeds: int = 0
    max_nodes: int = 300
    ompl_available: bool = False
    first_path: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def vs_ompl(self) -> list[dict[str, Any]]:
        return vs_ompl(self.rows)

    def as_json(self) -> dict[str, Any]:
        return {"rows": self.rows, "table_i": self.table_i, "vs_ompl": self.vs_ompl, "seeds": self.seeds,
                "max_nodes": self.max_nodes, "first_path": self.first_path,
                "default_planner": DEFAULT_PLANNER, "ompl_available": self.ompl_available, "notes": self.notes}

    def as_text(self) -> str:
        def f(v: Any, fmt: str) -> str:
            width = int(fmt.split(".")[0])
            return f"{'-':>{width}}" if v is None else format(v, fmt)

        def cells(s: dict[str, Any]) -> str:
            return (f"{s['successes']:>3}/{s['runs']:<4} {f(s['samples_median'], '7.0f')} "
                    f"{f(s['cost_mm_median'], '8.1f')} {f(s['time_to_first_path_s_median'], '7.2f')} "
                    f"{f(s['time_s_median'], '7.2f')}")

        stat_head = f"{'success':>8} {'nodes1':>7} {'cost mm':>8} {'first s':>7} {'time s':>7}"
        head = (f"{'problem':<10} {'planner':<24} {'mode':<6} {stat_head} {'cpu s':>7} {'1st cpu':>7} "
                f"{'solves':>7} {'valid':>5}")
        settings = "the paper's settings" if any(r.get("settings") == "paper" for r in self.rows) else "our settings"
        lines = [f"The suite: {self.seeds} seeds, {self.max_nodes} nodes, {settings}, medians over successful "
                 "runs (* the default planner, + OMPL's best; valid: OMPL's paths that pass crhil's edge test)",
                 head, "-" * len(head)]
        for r in self.rows:
            mark = "*" if r.get("default") else "+" if r.get("ompl_best") else " "
            valid = f"{r['paths_valid']}/{r['successes']}" if "paths_valid" in r else "-"
            lines.append(f"{r['problem']:<10} {r['planner'] + mark:<24} {r['stability']:<6} {cells(r)} "
                         f"{f(r.get('cpu_s_median'), '7.2f')} {f(r.get('first_cpu_s_median'), '7.2f')} "
                         f"{f(r.get('projections_median'), '7.0f')} {valid:>5}")
        if self.vs_ompl:
            lines += ["", "Time to the first path, the default planner beside OMPL's best (medians over successes; "
                      "ratio = OMPL / ours)"]
            for v in self.vs_ompl:
                lines.append(f"{v['problem']:<10} {v['ours']} {v['ours_successes']}/{v['runs']} "
                             f"cpu {f(v['ours_first_cpu_s'], '5.2f')} s wall {f(v['ours_first_s'], '5.2f')} s | "
                             f"{v['ompl']} {v['ompl_successes']}/{v['runs']} cpu {f(v['ompl_first_cpu_s'], '5.2f')} s "
                             f"wall {f(v['ompl_first_s'], '5.2f')} s | ratio cpu {f(v['cpu_ratio'], '5.1f')} "
                             f"wall {f(v['wall_ratio'], '5.1f')}")
        if self.table_i:
            head = (f"{'problem':<10} {'planner':<24} | paper settings {stat_head} | ours {stat_head} "
                    f"| {'paper samples':>13} {'cost':>6} {'time s':>7}")
            lines += ["", "Table I (rank stability): the paper's settings and ours side by side, the paper's numbers",
                      head, "-" * len(head)]
            for r in self.table_i:
                p = r.get("paper") or {}
                mark = "*" if r.get("default") else " "
                lines.append(f"{r['problem']:<10} {r['planner'] + mark:<24} | {'':14} {cells(r['paper_settings'])} "
                             f"| {'':4} {cells(r['ours'])} | {f(p.get('samples'), '13.1f')} "
                             f"{f(p.get('cost_mm'), '6.1f')} {f(p.get('time_s'), '7.1f')}")
        refused = {(r["problem"], r["invalid_start"]) for r in self.rows if r.get("invalid_start")}
        lines.extend(f"{problem}: {why}" for problem, why in sorted(refused))
        lines.extend(self.notes)
        return "\n".join(lines)


def _ompl_run(problem: str, seed: int, cpu_limit_s: float, planner: str, stability: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "crhil.bench.ompl_peer", problem, str(seed), str(cpu_limit_s), planner, stability]
    try:
        # The limit is CPU time: a busy machine stretches the wall time, so the timeout is generous.
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=cpu_limit_s * 10 + 300,
                             env={**os.environ, "PYTHONWARNINGS": "ignore"})
    except subprocess.TimeoutExpired:
        return {"success": False, "time_s": None, "cpu_s": None, "error": "timeout"}
    for line in reversed(out.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)  # type: ignore[no-any-return]
    if out.returncode < 0:  # OMPL's AORRTC segfaults on some problems
        import signal

        return {"success": False, "time_s": None, "cpu_s": None,
                "error": f"the OMPL process died of {signal.Signals(-out.returncode).name}"}
    tail = (out.stderr.strip().splitlines() or [f"no output (exit {out.returncode})"])[-1]
    return {"success": False, "time_s": None, "cpu_s": None, "error": tail}


def _ompl_rows(problems: Sequence[str], ompl_planners: Sequence[str] | None, seeds: int, cpu_limit_s: float,
               jobs: int, progress: bool) -> list[dict[str, Any]]:
    """OMPL's rows: every (problem, planner, seed) a subprocess, ``jobs`` at once; the best per problem flagged."""
    from concurrent.futures import ThreadPoolExecutor

    from crhil.bench.ompl_peer import candidates

    tasks = [(p, name, suite_stability(p), seed) for p in problems
             for name in (ompl_planners or candidates(p)) for seed in range(seeds)]
    done = 0

    def one(task: tuple[str, str, str, int]) -> dict[str, Any]:
        nonlocal done
        result = _ompl_run(task[0], task[3], cpu_limit_s, task[1], task[2])
        done += 1
        if progress:
            sys.stderr.write(f"\rOMPL {done}/{len(tasks)} runs ({task[0]} {task[1]} seed {task[3]})\x1b[K")
            sys.stderr.flush()
        return result

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(one, tasks))
    if progress:
        sys.stderr.write("\n")
    rows: list[dict[str, Any]] = []
    for p in problems:
        mine = []
        for name in ompl_planners or candidates(p):
            runs_o = [r for t, r in zip(tasks, results, strict=True) if t[0] == p and t[1] == name]
            mine.append({"problem": p, "planner": OMPL_PREFIX + name.lower(), "default": False,
                         "stability": suite_stability(p), "settings": "ompl", "ompl_best": False,
                         **_summarise_ompl(runs_o)})
        best = mine[0]
        for row in mine[1:]:
            best = row if _ompl_better(row, best) else best
        best["ompl_best"] = True
        rows += mine
    return rows


def run_planner_bench(*, seeds: int = 10, ompl: bool = True, ompl_time_limit_s: float = 10.0,
                      progress: bool = True, max_nodes: int = 300,
                      problems: Sequence[str] = BUNDLED_PROBLEMS, planners: Sequence[str] = PLANNERS,
                      table_i: bool = True, ompl_planners: Sequence[str] | None = None,
                      first_path: bool = False, ompl_only: bool = False, jobs: int = 1,
                      paper_settings: bool = False) -> PlannerBenchReport:
    """Run the bench; ``ompl_only`` runs OMPL's rows alone (no planner of ours, no Table I);
    ``paper_settings``: the suite's rows with each planner's paper settings (``crhil plan --paper-settings``)."""
    from crhil.bench.ompl_peer import available
    from crhil.commands.plan import progress_line
    from crhil.model import StaticsModel
    from crhil.planning import config_from_mapping, plan

    report = PlannerBenchReport(seeds=seeds, max_nodes=max_nodes, ompl_available=available(), first_path=first_path)
    use_ompl = ompl and report.ompl_available
    if ompl_only:
        planners, table_i = (), False
    cache: dict[tuple[str, str, str, bool], list[Any]] = {}
    cpu: dict[tuple[str, str, str, bool], list[float]] = {}

    def summary(name: str, problem_name: str, mode: str, paper: bool) -> dict[str, Any]:
        return summarise(runs(name, problem_name, mode, paper), cpu[(problem_name, name, mode, paper)], first_path)

    def runs(name: str, problem_name: str, mode: str, paper: bool) -> list[Any]:
        key = (problem_name, name, mode, paper)
        if key in cache:
            return cache[key]
        problem = load_bench_problem(problem_name)
        model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
        source = f"<bundled {problem_name}.toml>" if problem_name in BUNDLED_PROBLEMS else problem.source
        config = config_from_mapping(problem.planner, source, paper=paper,
                                     planner=name, max_nodes=max_nodes, stability=mode,
                                     stop_at_first_path=first_path or None)
        settings = "paper" if paper else "ours"
        out = []
        cpu[key] = []
        for seed in range(seeds):
            line = (progress_line(f"{problem_name} {name} {mode} {settings} seed {seed + 1}/{seeds}")
                    if progress else None)
            cpu0 = time.process_time()
            out.append(plan(model, problem.start, [problem.goal], config, rng=np.random.default_rng(seed),
                            seed=seed, clock=time.perf_counter, progress=line))
            cpu[key].append(time.process_time() - cpu0)
        if progress:
            done = sum(r.success for r in out)
            sys.stderr.write(f"\r{problem_name} {name} {mode} {settings}: {done}/{seeds} paths\x1b[K\n")
        cache[key] = out
        return out

    ompl_rows = _ompl_rows(problems, ompl_planners, seeds, ompl_time_limit_s, jobs, progress) if use_ompl else []
    for problem_name in problems:
        mode = suite_stability(problem_name)
        for name in planners:
            report.rows.append({"problem": problem_name, "planner": name, "default": name == DEFAULT_PLANNER,
                                "stability": mode, "settings": "paper" if paper_settings else "ours",
                                **summary(name, problem_name, mode, paper_settings)})
        report.rows += [r for r in ompl_rows if r["problem"] == problem_name]
    if table_i:
        for problem_name in (p for p in TABLE_I_PROBLEMS if p in problems):
            for name in (*PAPER_PLANNERS, DEFAULT_PLANNER):
                if name not in planners:
                    continue
                paper = PAPER_TABLE.get((problem_name, name))
                report.table_i.append({
                    "problem": problem_name, "planner": name, "default": name == DEFAULT_PLANNER,
                    "stability": "rank",
                    "paper_settings": summary(name, problem_name, "rank", True),
                    "ours": summary(name, problem_name, "rank", False),
                    "paper": None if paper is None else {"samples": paper[0], "cost_mm": paper[1], "time_s": paper[2]},
                })
    if not report.ompl_available:
        report.notes.append("OMPL: unavailable (pip install 'crhil[peers]' for the OMPL rows)")
    elif use_ompl:
        report.notes.append(f"OMPL: AtlasStateSpace, crhil's residual, tension box and Check at OMPL's states (delta "
                            f"0.5); stops at its first path or after {ompl_time_limit_s:g} s of CPU time ({jobs} "
                            "at once); nodes1 is its graph at that moment; valid: its paths that pass crhil's "
                            "continuation edge test.")
    if first_path:
        report.notes.append(f"--first-path: each run stops at its first path (within {max_nodes} nodes): success, "
                            f"nodes1 and first s are those of the {max_nodes}-node run (nothing before the first "
                            "path depends on what follows), cost is the first path's, time s is first s, 1st cpu "
                            "its CPU time.")
    else:
        report.notes.append(f"ours: time s is the whole {max_nodes}-node run (wall); cpu s its process CPU time; "
                            "first s the wall time to the first path; nodes1 the nodes in the tree(s) when it "
                            "appeared.")
    return report


def _names(text: str | None, known: Sequence[str], flag: str) -> tuple[str, ...]:
    from crhil.errors import ConfigError

    if not text:
        return tuple(known)
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise ConfigError(f"{flag}: unknown {', '.join(unknown) or 'empty list'} (known: {', '.join(known)})")
    return names


def problem_names(text: str | None) -> tuple[str, ...]:
    """``--problems``: bundled names and problem files (each file read and checked here, one line if it fails)."""
    from crhil.errors import ConfigError

    if not text:
        return BUNDLED_PROBLEMS
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise ConfigError("--problems: empty list")
    for name in names:
        if name in BUNDLED_PROBLEMS:
            continue
        if not name.endswith(".toml") and "/" not in name:
            raise ConfigError(f"--problems: {name} is neither a bundled problem ({', '.join(BUNDLED_PROBLEMS)}) "
                              "nor a problem file (a path ending in .toml)")
        load_bench_problem(name)  # a ConfigError names the file and key
    return names


def run_from_args(args) -> PlannerBenchReport:  # type: ignore[no-untyped-def]
    from crhil.bench.ompl_peer import OMPL_PLANNERS

    problems = problem_names(getattr(args, "problems", None))
    planners = _names(getattr(args, "planners", None), PLANNERS, "--planners")
    from crhil.errors import ConfigError

    text = getattr(args, "ompl_planners", None)
    ompl_planners = OMPL_PLANNERS if text == "all" else \
        _names(text, OMPL_PLANNERS, "--ompl-planners") if text else None
    no_ompl, ompl_only = getattr(args, "no_ompl", False), getattr(args, "ompl_only", False)
    if no_ompl and ompl_only:
        raise ConfigError("--no-ompl and --ompl-only exclude each other")
    return run_planner_bench(seeds=args.seeds, ompl=not no_ompl,
                             ompl_time_limit_s=getattr(args, "ompl_time_limit", 10.0),
                             progress=not args.json and sys.stderr.isatty(), problems=problems, planners=planners,
                             table_i=not getattr(args, "no_table_i", False), ompl_planners=ompl_planners,
                             first_path=getattr(args, "first_path", False), ompl_only=ompl_only,
                             jobs=getattr(args, "jobs", None) or 1, paper_settings=getattr(args, "paper_settings", False),
                             max_nodes=getattr(args, "max_nodes", 300))
