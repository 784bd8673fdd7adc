"""Property-based fuzzing of what a user feeds crhil: problem TOMLs, RIG.toml and argument lists.

Every example runs the real entry point (``crhil.cli.main``) on a file or
argument list hypothesis made, and the property is the CLI's contract:
the exit code is a documented one and the only thing on stderr for bad
input is one ``crhil: error:`` line, never a traceback. An exception
escaping ``main`` fails the example.

The examples are kept to commands that end quickly whatever the input:
``statics``; ``plan`` with ``--max-nodes 2``; ``sim`` for 10 ms; ``execute``
and ``plot`` with broken plan files; ``bench bus``. Valid mutations keep
the obstacle count at 0 or 1 (or far above the maximum), so no example
waits for a new compiled model: the fixture builds those first. The
per-example deadline is generous (a busy 2-core machine ran one example past
60 s) and is there to catch a hang (a blocking
read, a huge allocation), not to time anything.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import tempfile
import tomllib
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from crhil.cli import main
from tests.conftest import PLANS

SCENARIO1 = tomllib.loads((PLANS / "scenario1.toml").read_text())
FUZZ = settings(max_examples=120, deadline=timedelta(seconds=240), derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module", autouse=True)
def compiled_layouts():
    """Build the model layouts examples can reach (free space / one obstacle, with and without a tip wrench)."""
    from crhil.config import problem_from_dict
    from crhil.model import StaticsModel

    for obstacles in ([], SCENARIO1["obstacle"][:1]):
        for wrench in ([0.0] * 6, [0.1, 0, 0, 0, 0, 0]):
            problem = problem_from_dict({"obstacle": obstacles, "world": {"tip_wrench_world": wrench}})
            StaticsModel(problem.robot, problem.world)


def run_cli(args: list[str]) -> tuple[int, str, str]:
    """``main(args)`` with stdout and stderr captured; SIGINT/SIGTERM handlers restored after."""
    out, err = io.StringIO(), io.StringIO()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(args)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    return code, out.getvalue(), err.getvalue()


def check_contract(result: tuple[int, str, str], codes: set[int]) -> None:
    code, stdout, stderr = result
    assert "Traceback" not in stderr and "Traceback" not in stdout, stderr
    assert code in codes, (code, stderr)
    if code == 2:
        lines = [line for line in stderr.splitlines() if line.strip()]
        assert lines and lines[-1].startswith("crhil: error: "), stderr
        assert len(lines) == 1, stderr


# ------------------------------------------------------------- TOML from values


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_document(doc: dict[str, Any]) -> str:
    """Top-level scalars, then ``[table]`` for dicts and ``[[table]]`` for lists of dicts."""
    head, tail = [], []
    for key, value in doc.items():
        k = json.dumps(str(key))
        if isinstance(value, dict):
            tail.append(f"[{k}]")
            tail.extend(f"{json.dumps(str(a))} = {toml_value(b)}" for a, b in value.items())
        elif isinstance(value, list) and value and all(isinstance(x, dict) for x in value):
            for item in value:
                tail.append(f"[[{k}]]")
                tail.extend(f"{json.dumps(str(a))} = {toml_value(b)}" for a, b in item.items())
        else:
            head.append(f"{k} = {toml_value(value)}")
    return "\n".join(head + tail) + "\n"


SPECIAL_NUMBERS = st.sampled_from([0, -1, 1, 2, 7, 2**31, 2**63 - 1, -(2**63), 10**400, 0.0, -0.0, 1e-300,
                                   5e-324, 1e200, -1e200, 1e308, math.nan, math.inf, -math.inf, 0.5, 1e9])
SCALARS = st.one_of(
    SPECIAL_NUMBERS,
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-0.2, max_value=0.2),
    st.booleans(),
    st.text(max_size=6),
)
NUMBERS = st.one_of(
    SPECIAL_NUMBERS,
    SPECIAL_NUMBERS.map(lambda v: -v if isinstance(v, (int, float)) else v),
    st.floats(min_value=-0.2, max_value=0.2),
)
VALUES = st.one_of(
    SCALARS,
    st.lists(st.one_of(SPECIAL_NUMBERS, st.floats(min_value=-0.1, max_value=0.1)), max_size=8),
    st.lists(SCALARS, max_size=4),
    st.dictionaries(st.text(max_size=4), SCALARS, max_size=3),
)


def _leaves(doc: Any, path: tuple = ()) -> list[tuple]:
    out = [path] if path else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.extend(_leaves(v, (*path, k)))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.extend(_leaves(v, (*path, i)))
    return out


def _get(doc: Any, path: tuple) -> Any:
    for key in path:
        doc = doc[key]
    return doc


def _set(doc: Any, path: tuple, value: Any, delete: bool = False) -> None:
    for key in path[:-1]:
        doc = doc[key]
    if delete and isinstance(doc, dict):
        del doc[path[-1]]
    else:
        doc[path[-1]] = value


@st.composite
def mutated(draw: st.DrawFn, base: dict[str, Any]) -> dict[str, Any]:
    """``base`` with one to three random edits: a value replaced or deleted, a key added, a count changed."""
    doc = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 3))):
        action = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add", "obstacles"]))
        leaves = _leaves(doc)
        if action == "obstacles":
            template = (base.get("obstacle") or SCENARIO1["obstacle"])[0]
            doc["obstacle"] = [json.loads(json.dumps(template)) for _ in range(draw(st.sampled_from([0, 1, 17, 64])))]
        elif action == "add" or not leaves:
            tables = [k for k, v in doc.items() if isinstance(v, dict)]
            where = draw(st.sampled_from([None, *tables]))
            target = doc if where is None else doc[where]
            target[draw(st.sampled_from(["name", "description", "schema_version", "seed", "extra", "robot",
                                         "n_steps", "max_nodes", "tau"]))] = draw(VALUES)
        else:
            path = draw(st.sampled_from(leaves))
            old = _get(doc, path)
            numeric = isinstance(old, (int, float)) and not isinstance(old, bool)
            # A number is most often replaced by another number: that is where the range checks live.
            value = draw(st.one_of(NUMBERS, NUMBERS, VALUES) if numeric else VALUES)
            _set(doc, path, value, delete=action == "delete")
    return doc


@st.composite
def broken_text(draw: st.DrawFn, base: dict[str, Any]) -> str:
    """TOML text cut short or with a byte sequence spliced in."""
    text = toml_document(base)
    cut = draw(st.integers(0, len(text)))
    insert = draw(st.sampled_from(["", "\x00", "=", "[", "]]", '"', "\n[robot]\n", "é", "\ud800", "= = ="]))
    return text[:cut] + insert + text[cut + draw(st.integers(0, 3)):]


def _write(folder: str, name: str, text: str) -> str:
    path = os.path.join(folder, name)
    with open(path, "w", encoding="utf-8", errors="surrogatepass") as fh:
        fh.write(text)
    return path


# -------------------------------------------------------------------- problems

# Scenario 1 with every robot key spelled out (the paper's values) and a few planner keys, so
# that mutations reach each of them.
PROBLEM_BASE = {**SCENARIO1, "schema_version": 1, "description": "scenario 1, spelled out",
                "robot": {"backbone_radius_m": 1e-3, "youngs_modulus_pa": 50e9, "shear_modulus_pa": 20e9,
                          "tendon_offset_m": 0.015, "max_tension_n": 70.0, "min_length_m": 0.025,
                          "max_length_m": 0.1, "max_tension_rate_n_per_s": 20.0},
                "planner": {**SCENARIO1.get("planner", {}), "max_nodes": 300, "max_samples": 0,
                            "chart_radius": 6.0, "goal_bias": 0.05, "max_iterations": 6}}


@FUZZ
# The findings that started this file, always run first.
@example(doc={**PROBLEM_BASE, "robot": {"backbone_radius_m": 1e200}}, command="statics", tau=["3", "0", "0.08"])
@example(doc={**PROBLEM_BASE, "planner": {"max_nodes": 1_000_000_000}}, command="plan", tau=["3", "0", "0.08"])
@example(doc={**PROBLEM_BASE, "robot": {"tendon_offset_m": 10**400}}, command="statics", tau=["3", "0", "0.08"])
@given(doc=mutated(PROBLEM_BASE), command=st.sampled_from(["statics", "plan"]),
       tau=st.sampled_from([["3", "0", "0.08"], ["-12", "0", "0.085"], ["0", "0", "0.1"]]))
def test_mutated_problem_files_give_a_documented_exit(doc, command, tau):
    with tempfile.TemporaryDirectory() as folder:
        path = _write(folder, "p.toml", toml_document(doc))
        if command == "statics":
            result = run_cli(["statics", path, "--tau", *tau, "--json"])
            check_contract(result, {0, 2})
            if result[0] == 0:
                json.loads(result[1], parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
        else:
            out = os.path.join(folder, "p.mcap")
            check_contract(run_cli(["plan", path, "-o", out, "--max-nodes", "2"]), {0, 1, 2})
        assert Path(path).read_text(encoding="utf-8", errors="surrogatepass") == toml_document(doc)


@FUZZ
@given(text=broken_text(PROBLEM_BASE))
def test_broken_problem_text_gives_a_documented_exit(text):
    with tempfile.TemporaryDirectory() as folder:
        path = _write(folder, "p.toml", text)
        check_contract(run_cli(["statics", path, "--tau", "3", "0", "0.08"]), {0, 2})


# ------------------------------------------------------------------------ rigs

RIG_BASE = {"rig": {"seed": 3, "load_cell_noise_n": 0.01, "load_cell_gain": [1.0, 1.01, 0.99, 1.0],
                    "spool_radius_m": [0.005, 0.005, 0.005, 0.005], "tendon_slack_m": [0.0, 0.001, 0.0, 0.0],
                    "initial_length_m": 0.08, "watchdog_timeout_s": 0.25, "encoder_counts_per_rev": 65536,
                    "feedback_rate_hz": 500.0, "absolute_encoders": True,
                    "tension_rate_limit_n_per_s": 2000.0, "overload_tension_n": 90.0, "tick_rate_hz": 1000.0,
                    "robot": {"youngs_modulus_pa": 45e9, "backbone_radius_m": 1e-3, "max_tension_n": 70.0}}}


@FUZZ
@example(doc={"rig": {"seed": -1}})
@example(doc={"rig": {"encoder_counts_per_rev": 10**30}})
@example(doc={"rig": {"load_cell_noise_n": 10**400}})
@example(doc={"rig": {"robot": {"backbone_radius_m": 1e200}}})
@example(doc={"rig": {"spool_radius_m": [5e-324, 0.005, 0.005, 0.005]}})
@given(doc=mutated(RIG_BASE))
def test_mutated_rig_files_give_a_documented_exit(doc):
    with tempfile.TemporaryDirectory() as folder:
        path = _write(folder, "rig.toml", toml_document(doc))
        # The emulator as its own command, for 10 ms: it reads the whole rig and starts the plant.
        check_contract(run_cli(["sim", "--rig", path, "--duration", "0.01", "--interface", "virtual", "--channel", f"fuzz-{os.getpid()}"]),
                       {0, 2})


# ----------------------------------------------------------------- argument lists

NUMBER_TOKENS = st.one_of(
    st.sampled_from(["0", "-1", "1", "2", "-3.2e-22", "1e999", "nan", "-inf", "inf", "9223372036854775807",
                     "1000000000", "-0", "0x10", "1_000", "", " ", "1e-400", "--", "-", "3.", ".5", "-.5"]),
    st.integers(-(2**70), 2**70).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)


@st.composite
def argument_lists(draw: st.DrawFn, folder: str) -> list[str]:
    files = {
        "problem": str(PLANS / "scenario1.toml"),
        "missing": os.path.join(folder, "missing.toml"),
        "folder": folder,
        "garbage": os.path.join(folder, "garbage.mcap"),
        "truncated": os.path.join(folder, "truncated.mcap"),
        "fifo": os.path.join(folder, "fifo"),
        "proc": "/proc/x",
    }
    command = draw(st.sampled_from(["statics", "plan", "execute", "plot", "bench"]))
    flags = {
        "statics": ["--tau", "--guess", "--json"],
        "plan": ["-o", "--planner", "--seed", "--max-nodes", "--time-limit", "--json"],
        "execute": ["--sim", "--fast", "--log", "--rate", "--bitrate", "--interface", "--channel", "--rig",
                    "--world", "--robot", "--calibration", "--json", "--no-estimator"],
        "plot": ["-o", "--max-samples"],
        "bench": ["--rate", "--bitrate", "--json", "--seed", "--seeds", "--samples"],
    }[command]
    args = [command]
    if command == "bench":
        args.append("bus")
    elif command in ("statics", "plan"):
        args.append(draw(st.sampled_from([files["problem"], files["missing"], files["folder"], files["fifo"]])))
    else:
        args.append(draw(st.sampled_from([files["garbage"], files["truncated"], files["missing"],
                                          files["folder"], files["fifo"], files["problem"]])))
    tokens = st.one_of(st.sampled_from(flags), NUMBER_TOKENS, st.sampled_from(list(files.values())),
                       st.sampled_from(["--help", "--bogus", "-x", "atlas-rrt-star", "x.png"]))
    args.extend(draw(st.lists(tokens, max_size=10)))
    if command == "plan":
        args.extend(["--max-nodes", "2"])  # whatever else was drawn, the tree stays tiny
    return args


def _fixture_files(folder: str) -> None:
    Path(folder, "garbage.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(64))
    data = (PLANS / "scenario1.mcap").read_bytes()
    Path(folder, "truncated.mcap").write_bytes(data[: len(data) // 2])
    os.mkfifo(os.path.join(folder, "fifo"))


@FUZZ
@given(data=st.data())
def test_argument_lists_give_a_documented_exit(data):
    with tempfile.TemporaryDirectory() as folder:
        _fixture_files(folder)
        args = data.draw(argument_lists(folder))
        check_contract(run_cli(args), {0, 1, 2})
        assert Path(folder, "truncated.mcap").stat().st_size > 0
