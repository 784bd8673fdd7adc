"""``crhil bench compile``: from an empty cache to a first solve, per obstacle count.

Each count runs in its own process with its own fresh cache directory
(``CRHIL_CACHE_DIR``), so nothing compiled before is reused: the time is
what a lab waits the first time it writes a world with that many objects.
The worlds are the first n objects of the bundled ``cluttered`` problem
(its start leans on the first two), solved at its start's tau. Reported per
count: wall and CPU time to the first converged solve (building the CasADi
functions, generating C, compiling the solve library), then to every
library of the layout (the Jacobians in (lambda, tau) and the energy
Hessian, which planning needs), and the size of the generated C.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crhil.errors import ConfigError
from crhil.input_limits import MAX_OBSTACLES

DEFAULT_COUNTS = (0, 1, 3, 8, 16)


def parse_counts(text: str | None) -> tuple[int, ...]:
    """``"0,1,3"`` -> (0, 1, 3); each count in [0, MAX_OBSTACLES]."""
    if text is None:
        return DEFAULT_COUNTS
    counts = []
    for item in text.split(","):
        try:
            n = int(item.strip())
        except ValueError:
            raise ConfigError(f"--obstacles: {item.strip()!r} is not an integer") from None
        if not 0 <= n <= MAX_OBSTACLES:
            raise ConfigError(f"--obstacles: {n} is outside [0, {MAX_OBSTACLES}]")
        counts.append(n)
    if not counts:
        raise ConfigError("--obstacles: no count given")
    return tuple(dict.fromkeys(counts))


def _child(n_obstacles: int) -> dict[str, Any]:
    """In a fresh process and cache: time one layout's first solve and its libraries."""
    import dataclasses

    from crhil.bench.statics import bundled_problem
    from crhil.model import StaticsModel

    problem = bundled_problem("cluttered")
    world = dataclasses.replace(problem.world, obstacles=problem.world.obstacles[:n_obstacles])
    cpu0 = time.process_time() + _children_cpu_s()
    t0 = time.perf_counter()
    model = StaticsModel(problem.robot, world)
    eq = model.solve(problem.start.tau, problem.start.lambda_guess)
    first_s = time.perf_counter() - t0
    first_cpu_s = time.process_time() + _children_cpu_s() - cpu0
    model._backend.load_all()
    all_s = time.perf_counter() - t0
    all_cpu_s = time.process_time() + _children_cpu_s() - cpu0
    cache = Path(os.environ["CRHIL_CACHE_DIR"])
    sizes = {p.name.split("_")[1]: p.stat().st_size for p in cache.glob("crhil_*.c")}
    return {
        "obstacles": n_obstacles,
        "n_steps": model.layout.n_steps,
        "compiled": bool(model.compiled),
        "converged": bool(eq.converged),
        "first_solve_s": first_s,
        "first_solve_cpu_s": first_cpu_s,
        "all_libraries_s": all_s,
        "all_libraries_cpu_s": all_cpu_s,
        "source_bytes": sizes,
        "source_bytes_total": sum(sizes.values()),
    }


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


@dataclass
class CompileReport:
    rows: list[dict[str, Any]] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        return {"rows": self.rows}

    def as_text(self) -> str:
        lines = ["cold cache, one process and one fresh cache per count (the bundled cluttered world's first n objects):",
                 f"{'obstacles':>9} {'first solve':>12} {'(CPU)':>8} {'all libraries':>14} {'(CPU)':>8}"
                 f" {'generated C':>12}  solve / full / stability"]
        for r in self.rows:
            if "error" in r:
                lines.append(f"{r['obstacles']:>9}  failed: {r['error']}")
                continue
            kinds = " / ".join(f"{r['source_bytes'].get(k, 0) / 1e6:.2f}" for k in ("solve", "full", "stability"))
            lines.append(f"{r['obstacles']:>9} {r['first_solve_s']:>10.1f} s {r['first_solve_cpu_s']:>6.1f} s"
                         f" {r['all_libraries_s']:>12.1f} s {r['all_libraries_cpu_s']:>6.1f} s"
                         f" {r['source_bytes_total'] / 1e6:>9.2f} MB  {kinds} MB"
                         + ("" if r["compiled"] else "  (CasADi VM: no compiler)")
                         + ("" if r["converged"] else "  (the solve did not converge)"))
        return "\n".join(lines)


def run_compile_bench(counts: tuple[int, ...] = DEFAULT_COUNTS) -> CompileReport:
    report = CompileReport()
    for n in counts:
        cache = tempfile.mkdtemp(prefix="crhil-bench-compile-")
        try:
            env = {**os.environ, "CRHIL_CACHE_DIR": cache}
            proc = subprocess.run(
                [sys.executable, "-c", f"import json, crhil.bench.compile as c; print(json.dumps(c._child({n})))"],
                capture_output=True, text=True, env=env, check=False,
            )
            if proc.returncode != 0:
                tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
                report.rows.append({"obstacles": n, "error": tail[:300]})
            else:
                report.rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        finally:
            shutil.rmtree(cache, ignore_errors=True)
    return report


def run_from_args(args) -> CompileReport:  # type: ignore[no-untyped-def]
    return run_compile_bench(parse_counts(getattr(args, "obstacles", None)))
