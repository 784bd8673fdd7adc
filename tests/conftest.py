"""Shared fixtures. Tests never read the user's CAN configuration."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PLANS = ROOT / "plans"

# python-can reads ~/.canrc and CAN_* variables; a test must not.
for _name in list(os.environ):
    if _name.startswith("CAN_"):
        del os.environ[_name]
os.environ["CAN_CONFIG"] = "{}"  # python-can reads it as JSON: an empty configuration


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware", action="store_true", help="run tests that need a real rig")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs a real rig: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session", autouse=True)
def _compiled_models() -> None:
    """Every bundled problem's compiled model, and free space's, built before the first test.

    A cold cache (a fresh machine) compiles them here, two at a time. Inside
    the tests the first compile of a layout ran under whichever test needed
    it first, often in a subprocess with a timeout, and on a slow machine
    the compile alone outlasted it. Each library is built once, whoever asks
    (the build lock in crhil.model.compiled); the tests only load them.
    """
    from concurrent.futures import ThreadPoolExecutor

    from crhil.bench.statics import BUNDLED_PROBLEMS, bundled_problem
    from crhil.model import RobotParameters, World
    from crhil.model.statics import StaticsModel, backend_for

    worlds = {0: (RobotParameters(), World(), None)}
    for problem in map(bundled_problem, BUNDLED_PROBLEMS):
        worlds.setdefault(len(problem.world.obstacles), (problem.robot, problem.world, problem.n_steps))

    def build(robot, world, n_steps) -> None:  # type: ignore[no-untyped-def]
        backend_for(StaticsModel(robot, world, n_steps=n_steps).layout).load_all()

    with ThreadPoolExecutor(max_workers=2) as pool:  # the largest layouts first
        for future in [pool.submit(build, *worlds[n]) for n in sorted(worlds, reverse=True)]:
            future.result()


@pytest.fixture(scope="session")
def scenario1():
    from crhil.config import load_problem

    return load_problem(PLANS / "scenario1.toml")


@pytest.fixture(scope="session")
def scenario2():
    from crhil.config import load_problem

    return load_problem(PLANS / "scenario2.toml")


@pytest.fixture(scope="session")
def bar():
    from crhil.config import load_problem

    return load_problem(PLANS / "bar.toml")


def _crhil_command() -> list[str]:
    import shutil
    import sys

    exe = Path(sys.executable).parent / "crhil"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("crhil")
    return [found] if found else [sys.executable, "-m", "crhil"]


@pytest.fixture(scope="session")
def run_crhil():
    """Run the installed ``crhil`` console script; returns CompletedProcess."""
    import subprocess

    base = _crhil_command()

    def run(*args: str, timeout: float = 600, **kwargs):
        return subprocess.run([*base, *map(str, args)], capture_output=True, text=True, timeout=timeout, **kwargs)

    return run


def straight_line_plan(problem, count):  # type: ignore[no-untyped-def]
    """An ExecutionPlan along the straight tau line from ``problem``'s start to its goal, by continuation."""
    import numpy as np

    from crhil.execution.plan_view import ExecutionPlan
    from crhil.model import StaticsModel

    model = StaticsModel(problem.robot, problem.world)
    states, lam = [], None
    for tau in np.linspace(problem.start.tau, problem.goal.tau, count):
        eq = model.solve(tau, lam)
        assert eq.rank_valid
        lam = eq.lam
        states.append(eq)
    return ExecutionPlan.through(states, robot=problem.robot, world=problem.world, source="line")


def write_plan_file(problem, path, seed=0, planner=None):
    """Plan ``problem`` with its planner settings and write the plan file (tests' fixture helper)."""
    import time

    import numpy as np

    from crhil import __version__
    from crhil.model import StaticsModel
    from crhil.planning import config_from_mapping, plan
    from crhil.records.plan_file import write_plan

    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    result = plan(model, problem.start, [problem.goal], config_from_mapping(problem.planner, planner=planner),
                  rng=np.random.default_rng(seed), seed=seed, clock=time.perf_counter)
    assert result.success, result.status
    backbones = [model.shape(w.lam, w.tau).positions_m for w in result.path]
    write_plan(path, result, robot=problem.robot.fingerprint(), problem=problem.as_dict(),
               backbones_m=backbones, crhil_version=__version__)
    return path


@pytest.fixture(scope="session")
def scenario2_plan(scenario2, tmp_path_factory):
    return write_plan_file(scenario2, tmp_path_factory.mktemp("plans") / "scenario2.mcap")


def signal_while_executing(proc, signum):  # type: ignore[no-untyped-def]
    """Send ``signum`` to a ``crhil execute`` subprocess while its execute phase runs.

    Waits for the first progress line of the execute phase on its stderr
    (``text=True`` pipe), so the signal lands mid-motion however slow the
    machine is; returns the stderr read so far. Raises AssertionError if the
    process ends first.
    """
    seen: list[str] = []
    for line in proc.stderr:
        seen.append(line)
        if line.lstrip().startswith("execute ["):
            proc.send_signal(signum)
            return "".join(seen)
    raise AssertionError("crhil execute ended before its execute phase:\n" + "".join(seen))
