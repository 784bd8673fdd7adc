"""The pure packages import no CAN, record files, clocks, threads or project I/O.

Two checks, because each alone can be fooled: a fresh interpreter imports
every pure package and reports what landed in ``sys.modules`` (catches an
indirect import through a dependency of ours), and a scan of their source
lists every module they name in an import statement (catches an import that
only runs inside a function).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PURE = ("crhil.model", "crhil.planning", "crhil.trajectory", "crhil.estimation")
# CAN and record libraries, the project's I/O, execution, clock and driver code.
FORBIDDEN = ("can", "cantools", "mcap", "firmware_interface", "calibration", "crhil.records",
             "crhil.execution", "crhil.clock", "crhil.config", "crhil.io_paths", "crhil.commands",
             "crhil.cli", "crhil.bench", "tomllib")
# Modules a pure package may not name itself (the standard library pulls
# threading, socket and friends in through subprocess, so their presence in
# sys.modules says nothing; their use in our source does).
FORBIDDEN_SOURCE = (*FORBIDDEN, "threading", "concurrent", "multiprocessing", "asyncio", "socket",
                    "time", "datetime", "sched", "queue", "signal")
# The compiled model builds its C library with a compiler and caches it on
# disk (documented in crhil/model/compiled.py), one builder at a time under a
# file lock: that one module may run a subprocess and write temporary files,
# nothing else may.
BUILD_ONLY = {"crhil/model/compiled.py": {"subprocess", "tempfile", "shutil", "ctypes", "platform", "hashlib", "fcntl"}}
BUILD_MODULES = {"subprocess", "tempfile", "shutil", "ctypes", "platform", "hashlib", "fcntl", "io", "open"}


def _matches(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_importing_every_pure_package_keeps_io_out_of_sys_modules() -> None:
    code = (
        "import json, sys, threading\n"
        f"import {', '.join(PURE)}\n"
        "print(json.dumps({'modules': sorted(sys.modules), 'threads': threading.active_count()}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    report = json.loads(out.stdout)
    loaded = set(report["modules"])
    assert set(PURE) <= loaded  # the packages really were imported
    bad = sorted(m for m in loaded if _matches(m, FORBIDDEN))
    assert bad == [], f"pure packages pulled in: {bad}"
    assert report["threads"] == 1, "importing the pure packages started a thread"


def test_the_check_sees_a_forbidden_import() -> None:
    # The same check on a package that does use CAN and record files must fail.
    code = "import json, sys\nimport crhil.execution.session, firmware_interface\nprint(json.dumps(sorted(sys.modules)))\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    loaded = set(json.loads(out.stdout))
    assert {"firmware_interface", "mcap", "crhil.records", "crhil.clock"} <= {m for m in loaded if _matches(m, FORBIDDEN)}


# The small hand-written C libraries (the estimator's kernel, the planner's
# swept test, the Morse index's quick test, the chart choice, the planner's
# continuation of an edge) are built and
# cached the same way, by one module (documented in crhil/model/native.py);
# their users only load them.
BUILD_ONLY["crhil/model/native.py"] = {"subprocess", "ctypes", "hashlib"}
BUILD_ONLY["crhil/estimation/kernel.py"] = {"ctypes"}
BUILD_ONLY["crhil/planning/sweep.py"] = {"ctypes"}
BUILD_ONLY["crhil/model/stability.py"] = {"ctypes"}
BUILD_ONLY["crhil/planning/atlas.py"] = {"ctypes"}
BUILD_ONLY["crhil/planning/edge_loop.py"] = {"ctypes"}


def _imported_names(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "open":
            names.add("open")
    return names


def _pure_sources() -> list[Path]:
    files = []
    for package in PURE:
        files.extend(sorted((ROOT / package.replace(".", "/")).rglob("*.py")))
    return files


@pytest.mark.parametrize("path", _pure_sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_pure_sources_name_no_io_clock_or_thread_module(path: Path) -> None:
    names = _imported_names(path)
    rel = str(path.relative_to(ROOT))
    bad = sorted(n for n in names if _matches(n, FORBIDDEN_SOURCE))
    assert bad == [], f"{rel} imports {bad}"
    build = sorted(n for n in names if n in BUILD_MODULES and n not in BUILD_ONLY.get(rel, set()))
    assert build == [], f"{rel} uses {build}; only the model's C build may"


def test_the_source_scan_sees_a_forbidden_import(tmp_path: Path) -> None:
    sample = tmp_path / "sample.py"
    sample.write_text("def f():\n    import threading\n    from mcap.writer import Writer\n    return open('x')\n")
    assert {"threading", "mcap.writer", "open"} <= _imported_names(sample)


def test_loading_the_compiled_model_keeps_subnormals() -> None:
    # A library linked with -ffast-math would switch the process to flush-to-zero.
    code = (
        "import numpy as np\n"
        "from crhil.model import RobotParameters, StaticsModel, World\n"
        "m = StaticsModel(RobotParameters(), World())\n"
        "m.solve(np.array([3.0, 0.0, 0.08]))\n"
        "print(m.compiled, (np.array([1e-310]) * np.array([1.0]))[0] > 0.0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]
