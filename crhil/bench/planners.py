"""``crhil bench planners``: the paper's Table I, side by side with our planners and OMPL.

Runs AtlasRRT*, RRT*-tau and RRT*-(lambda,tau) on scenarios 1 and 2 with
the same seeds (300 nodes each, our defaults), in the paper's rank
stability (Table I as the paper defines it: the set A-bar) and, beside it,
in energy stability (every configuration a minimum of the energy; scenario
1's start is a saddle, so none plans there), and OMPL's AtlasStateSpace +
RRTstar on the same compiled residual and validity check (one subprocess
per seed, see ``crhil.bench.ompl_peer``; stopped at its first path or the
time limit). Medians over successful runs; a progress bar on stderr.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.bench.statics import bundled_problem

PLANNERS = ("atlas-rrt-star", "rrt-star-tau", "rrt-star-lambda-tau")
OMPL_NAME = "ompl-atlas-rrtstar"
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


def _median(values: list[Any]) -> float | None:
    return float(np.median(values)) if values else None


@dataclass
class PlannerBenchReport:
    rows: list[dict[str, Any]] = field(default_factory=list)
    seeds: int = 0
    ompl_available: bool = False
    notes: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        return {"rows": self.rows, "seeds": self.seeds, "ompl_available": self.ompl_available, "notes": self.notes}

    def as_text(self) -> str:
        def f(v: Any, fmt: str) -> str:
            width = int(fmt.split(".")[0])
            return f"{'-':>{width}}" if v is None else format(v, fmt)

        head = (f"{'scenario':<10} {'planner':<22} {'success':>8} {'samples':>8} {'cost mm':>8} {'time s':>8} "
                f"{'first s':>8} {'solves':>7} | {'paper samples':>13} {'cost':>6} {'time s':>7} "
                f"| {'energy':>8} {'cost mm':>8} {'time s':>7}")
        lines = [f"Table I side by side: {self.seeds} seeds, medians over successful runs; rank stability "
                 "(the paper's), then energy stability (minima only)", head, "-" * len(head)]
        for r in self.rows:
            p = r.get("paper") or {}
            e = r.get("energy")
            energy = (f"| {e['successes']:>3}/{e['runs']:<4} {f(e['cost_mm_median'], '8.1f')} "
                      f"{f(e['time_s_median'], '7.2f')}" if e else f"| {'-':>8}")
            lines.append(
                f"{r['scenario']:<10} {r['planner']:<22} {r['successes']:>3}/{r['runs']:<4} "
                f"{f(r['samples_median'], '8.0f')} {f(r['cost_mm_median'], '8.1f')} {f(r['time_s_median'], '8.2f')} "
                f"{f(r.get('time_to_first_path_s_median'), '8.2f')} {f(r.get('projections_median'), '7.0f')} | "
                f"{f(p.get('samples'), '13.1f')} {f(p.get('cost_mm'), '6.1f')} {f(p.get('time_s'), '7.1f')} "
                + energy)
        refused = {(r["scenario"], r["energy"]["invalid_start"]) for r in self.rows
                   if r.get("energy") and r["energy"].get("invalid_start")}
        lines.extend(f"energy, {scenario}: {why}" for scenario, why in sorted(refused))
        lines.extend(self.notes)
        return "\n".join(lines)


def _ompl_run(scenario: str, seed: int, time_limit_s: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "crhil.bench.ompl_peer", scenario, str(seed), str(time_limit_s)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=time_limit_s * 3 + 60,
                             env={**os.environ, "PYTHONWARNINGS": "ignore"})
    except subprocess.TimeoutExpired:
        return {"success": False, "time_s": time_limit_s, "error": "timeout"}
    for line in reversed(out.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
    return {"success": False, "time_s": None, "error": tail}


def run_planner_bench(*, seeds: int = 10, ompl: bool = True, ompl_time_limit_s: float = 60.0,
                      progress: bool = True, max_nodes: int = 300) -> PlannerBenchReport:
    from crhil.bench.ompl_peer import available
    from crhil.commands.plan import progress_line
    from crhil.model import StaticsModel
    from crhil.planning import PlanStatus, default_config, plan
    from crhil.planning.settings import STABILITY_MODES

    report = PlannerBenchReport(seeds=seeds, ompl_available=available())
    scenarios = ("scenario1", "scenario2")
    use_ompl = ompl and report.ompl_available
    for scenario in scenarios:
        problem = bundled_problem(scenario)
        model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
        for name in PLANNERS:
            by_mode: dict[str, list[Any]] = {}
            for mode in STABILITY_MODES:
                by_mode[mode] = []
                for seed in range(seeds):
                    line = progress_line(f"{scenario} {name} {mode} seed {seed + 1}/{seeds}") if progress else None
                    r = plan(model, problem.start, [problem.goal],
                             default_config(name, max_nodes=max_nodes, stability=mode),
                             rng=np.random.default_rng(seed), seed=seed, clock=time.perf_counter, progress=line)
                    by_mode[mode].append(r)
                if progress:
                    done = sum(r.success for r in by_mode[mode])
                    sys.stderr.write(f"\r{scenario} {name} {mode}: {done}/{seeds} paths\x1b[K\n")
            runs = by_mode["rank"]
            ok = [r for r in runs if r.success]
            runs_e = by_mode["energy"]
            ok_e = [r for r in runs_e if r.success]
            invalid = sorted({r.message for r in runs_e if r.status is PlanStatus.INVALID_START})
            paper = PAPER_TABLE.get((scenario, name))
            report.rows.append({
                "scenario": scenario, "planner": name, "stability": "rank",
                "runs": len(runs), "successes": len(ok),
                "success_rate": len(ok) / len(runs),
                "samples_median": _median([r.stats.samples_to_first_path for r in ok]),
                "cost_mm_median": _median([r.cost_mm for r in ok]),
                "time_s_median": _median([r.stats.time_s for r in runs]),
                "time_to_first_path_s_median": _median([r.stats.time_to_first_path_s for r in ok]),
                "projections_median": _median([r.stats.projections for r in runs]),
                "nodes_median": _median([r.stats.nodes for r in runs]),
                "paper": None if paper is None else {"samples": paper[0], "cost_mm": paper[1], "time_s": paper[2]},
                "energy": {
                    "runs": len(runs_e), "successes": len(ok_e), "success_rate": len(ok_e) / len(runs_e),
                    "samples_median": _median([r.stats.samples_to_first_path for r in ok_e]),
                    "cost_mm_median": _median([r.cost_mm for r in ok_e]),
                    "time_s_median": _median([r.stats.time_s for r in runs_e]),
                    "projections_median": _median([r.stats.projections for r in runs_e]),
                    "invalid_start": invalid[0] if invalid else "",
                },
            })
        if use_ompl:
            runs_o = []
            for seed in range(seeds):
                if progress:
                    sys.stderr.write(f"\r{scenario} {OMPL_NAME} seed {seed + 1}/{seeds}\x1b[K")
                    sys.stderr.flush()
                runs_o.append(_ompl_run(scenario, seed, ompl_time_limit_s))
            ok_o = [r for r in runs_o if r.get("success")]
            if progress:
                sys.stderr.write(f"\r{scenario} {OMPL_NAME}: {len(ok_o)}/{seeds} paths\x1b[K\n")
            report.rows.append({
                "scenario": scenario, "planner": OMPL_NAME, "stability": "rank",
                "runs": len(runs_o), "successes": len(ok_o),
                "success_rate": len(ok_o) / len(runs_o),
                "samples_median": _median([r["nodes"] for r in ok_o if r.get("nodes") is not None]),
                "cost_mm_median": _median([r["cost_mm"] for r in ok_o]),
                "time_s_median": _median([r["time_s"] for r in runs_o if r.get("time_s") is not None]),
                "time_to_first_path_s_median": _median([r["time_s"] for r in ok_o]),
                "projections_median": None,
                "nodes_median": _median([r["nodes"] for r in runs_o if r.get("nodes") is not None]),
                "errors": sorted({r["error"] for r in runs_o if "error" in r}),
                "paper": None,
            })
    if not report.ompl_available:
        report.notes.append("OMPL: unavailable (pip install 'crhil[peers]' for the OMPL row)")
    elif use_ompl:
        report.notes.append(f"OMPL: stops at its first path or after {ompl_time_limit_s:g} s; its samples are "
                            "tree vertices at that moment, its time is the time to that first path.")
    report.notes.append("ours: time is the whole 300-node run; 'first s' is the time to the first path.")
    report.notes.append("energy: the same planners and seeds with [planner] stability = \"energy\" (the default); "
                        "OMPL's peer checks rank stability only.")
    return report


def run_from_args(args) -> PlannerBenchReport:  # type: ignore[no-untyped-def]
    return run_planner_bench(seeds=args.seeds, ompl=not getattr(args, "no_ompl", False),
                             ompl_time_limit_s=getattr(args, "ompl_time_limit", 60.0),
                             progress=not args.json and sys.stderr.isatty())
