"""Same inputs and seed, same result: on a busy machine, twice, and against the shipped files.

On the simulated clock nothing that decides an outcome reads the wall
clock: the planner stops on its node budget, local replanning on its
node and sample budget. So the README's main command gives the same run
(summary, every CAN frame, every event) beside a CPU-burning process as
on a quiet machine, and the documented plan commands rewrite the shipped
plans byte for byte.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from crhil.records.run_log import read_run_log
from tests.conftest import PLANS, ROOT

# Wall-clock and CPU-time measurements in `crhil execute --json`; every other field is
# decided by the inputs alone. (The log path differs by construction.)
_MEASURED = {"cycle_us_p50", "cycle_us_p99", "cycle_cpu_us_p99", "log"}


@contextlib.contextmanager
def _busy_loop() -> Iterator[None]:
    """A process spinning on a core beside the test, as a loaded machine would have."""
    proc = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
    try:
        yield
    finally:
        proc.kill()
        proc.wait()


def _demo(run_crhil, out) -> tuple[dict, object]:  # type: ignore[no-untyped-def]
    result = run_crhil("demo", "--fast", "--json", "--out", out)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    return summary, read_run_log(out / "bar-run.mcap")


@pytest.mark.slow
def test_demo_fast_is_the_same_run_beside_a_busy_loop(run_crhil, tmp_path) -> None:
    quiet, quiet_log = _demo(run_crhil, tmp_path / "quiet")
    with _busy_loop():
        busy, busy_log = _demo(run_crhil, tmp_path / "busy")
    assert quiet["completed"] and quiet["limit_violations"] == 0 and quiet["final_tip_error_mm"] < 1.0
    # The demo's plan passes only minima of the energy: the rig follows it
    # without a snap or a replan (replanning's work budget is tested in
    # tests/unit/test_chart_monitor.py on a simulated clock).
    assert quiet["replans"] == 0 and quiet["plant_events"] == 0
    assert {k: v for k, v in quiet.items() if k not in _MEASURED} == \
        {k: v for k, v in busy.items() if k not in _MEASURED}
    # The plans are the same file, and the runs the same CAN traffic and events.
    assert (tmp_path / "quiet" / "bar.mcap").read_bytes() == (tmp_path / "busy" / "bar.mcap").read_bytes()
    assert quiet_log.frames() == busy_log.frames()
    events = [[(t, e["kind"], e.get("rejoin"), e.get("nodes"), e.get("samples"))
               for t, e in log.messages["/events"]] for log in (quiet_log, busy_log)]
    assert events[0] == events[1]
    assert [e[1] for e in events[0]].count("replan") == quiet["replans"]


def _documented_plan_commands() -> list[tuple[str, list[str]]]:
    """(plan file name, crhil arguments) for every example plan plans/README.md says how to write."""
    text = (PLANS / "README.md").read_text()
    found = re.findall(r"^\s*crhil (plan plans/\S+\.toml -o plans/(\S+\.mcap)(?: .*)?)$", text, re.MULTILINE)
    return [(name, command.split()) for command, name in found]


def test_plans_readme_documents_a_command_for_every_shipped_plan() -> None:
    shipped = sorted(p.name for p in PLANS.glob("*.mcap"))
    assert shipped and sorted(name for name, _ in _documented_plan_commands()) == shipped


@pytest.mark.parametrize("name, args", [pytest.param(n, a, id=n) for n, a in _documented_plan_commands()])
def test_shipped_plans_regenerate_identical_from_the_documented_commands(run_crhil, tmp_path, name, args) -> None:
    out = tmp_path / name
    args = [str(out) if a == f"plans/{name}" else a for a in args]
    # One of them beside a busy loop: the machine's load must not matter.
    with _busy_loop() if name == "bar.mcap" else contextlib.nullcontext():
        result = run_crhil(*args, "--json", cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["deadline_hit"] is False
    # Byte for byte where the arithmetic is the one that wrote the shipped
    # file. The model is compiled with -march=native -ffast-math, so another
    # CPU (or the CasADi VM) rounds differently: there the plan must still be
    # the same one, every record equal up to rounding, except two kinds of
    # number that a flipped step halving inside an edge may move (measured
    # VM vs compiled: the same 300 nodes, parents and charts, positions
    # within 1.3e-11, one edge's tip length 0.06 mm longer).
    if out.read_bytes() != (PLANS / name).read_bytes():
        _assert_same_plan(out, PLANS / name)


def _records(path: Path) -> list[tuple[str, int, Any]]:
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        reader = make_reader(fh)
        out: list[tuple[str, int, Any]] = [("metadata", 0, (m.name, dict(m.metadata))) for m in reader.iter_metadata()]
        # JSON records compare value by value. The binary ones (protobuf
        # scenes) are drawn from the waypoints, which are compared, and hold
        # floats whose bytes another CPU's rounding changes: topic and time only.
        out.extend((channel.topic, message.log_time,
                    json.loads(message.data) if channel.message_encoding == "json" else None)
                   for _, channel, message in reader.iter_messages(log_time_order=False))
    return out


# Numbers an edge's step count decides: tree costs, and the work counters.
_ROUNDING_MAY_MOVE = re.compile(r"\.nodes\[\d+\]\.cost_mm$|\.stats\.")


def _same(a: Any, b: Any, where: str) -> None:
    if _ROUNDING_MAY_MOVE.search(where):
        return
    if isinstance(a, float) or isinstance(b, float):
        assert isinstance(a, (int, float)) and isinstance(b, (int, float)), where
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9), f"{where}: {a!r} != {b!r}"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), f"{where}: lengths differ"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def _assert_same_plan(written: Path, shipped: Path) -> None:
    a, b = _records(written), _records(shipped)
    hint = f"{shipped} is not what its documented command writes today; rerun plans/README.md's commands"
    assert [r[:2] for r in a] == [r[:2] for r in b], hint
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        _same(x[2], y[2], f"{hint}: record {k} ({x[0]})")


def test_a_wall_time_cap_that_binds_is_reported(run_crhil, tmp_path) -> None:
    # 1 ms cannot hold 300 nodes (each costs several solves): the cap, not
    # the node budget, ends this run, and the output must say so.
    out = tmp_path / "capped.mcap"
    result = run_crhil("plan", PLANS / "bar.toml", "-o", out, "--time-limit", "0.001", "--json")
    assert result.returncode == 1, result.stderr
    summary = json.loads(result.stdout)
    assert summary["deadline_hit"] is True and summary["status"] == "timeout" and summary["nodes"] < 300
    # crhil never replaces a file: the second run writes a new one.
    text = run_crhil("plan", PLANS / "bar.toml", "-o", tmp_path / "capped-text.mcap", "--time-limit", "0.001")
    assert "wall-time cap" in text.stdout
