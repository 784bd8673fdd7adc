"""The planning modules import in any order: no circle among them, not even through an import inside a function.

Two checks: each module is imported first in a fresh interpreter (a circle
that matters only for some first import fails there), and a scan of every
import statement in the source, wherever it stands, finds no cycle (a
circle that no start order trips today would trip one tomorrow).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "crhil.planning"
SOURCE = ROOT / "crhil" / "planning"


def _module_name(path: Path) -> str:
    return PACKAGE if path.name == "__init__.py" else f"{PACKAGE}.{path.stem}"


MODULES = {_module_name(p): p for p in sorted(SOURCE.glob("*.py"))}


def _imports(path: Path) -> set[str]:
    """The planning modules ``path`` names in an import statement anywhere (a function's included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            # ``from crhil.planning import sweep`` imports the submodule, not the package's names.
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in MODULES else node.module
                     for a in node.names]
        else:
            continue
        found.update(n for n in names if n in MODULES)
    return found - {_module_name(path)}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of modules, or None."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)) is not None:
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)) is not None:
            return found
    return None


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_planning_module_imports_in_a_circle() -> None:
    graph = {m: _imports(p) for m, p in MODULES.items()}
    assert "crhil.planning.registry" in graph["crhil.planning.settings"]  # the scan sees imports
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_the_registry_imports_no_planner() -> None:
    assert _imports(MODULES["crhil.planning.registry"]) == set()


@pytest.mark.parametrize("module", sorted(MODULES))
def test_each_planning_module_imports_first_in_a_fresh_interpreter(module: str) -> None:
    done = subprocess.run([sys.executable, "-c", f"import {module}"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr


def test_every_registered_runner_and_extender_resolves() -> None:
    from crhil.planning.registry import REGISTRY, resolve

    for spec in REGISTRY.values():
        assert callable(resolve(spec.runner)), spec.name
        if spec.extender:
            assert callable(resolve(spec.extender)), spec.name
