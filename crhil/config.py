"""Read robot and problem TOML files into frozen values, validated once.

Every message names the file and the key. A key the schema does not know
is an error, so a typo never passes silently, and every number must lie in
a documented, physically sane range (``ROBOT_RANGES``, ``OBSTACLE_RANGES``,
``MAX_OBSTACLES``, ``PLANNER_INT_RANGES`` in ``crhil.input_limits``): a value outside it is a one-line
error, never an overflow or an allocation deep inside the solver.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from crhil.errors import ConfigError
from crhil.input_limits import (
    LAMBDA_GUESS_MAX,
    MAX_OBSTACLES,
    OBSTACLE_RANGES,
    PLANNER_INT_RANGES,
    PLANNER_NUMBER_MAX,
    ROBOT_RANGES,
    TIP_WRENCH_MAX,
)
from crhil.model.configuration import Endpoint
from crhil.model.parameters import Obstacle, RobotParameters, World

PROBLEM_SCHEMA_VERSION = 1
"""The problem-file schema this version reads and writes (``schema_version``; optional)."""


@dataclass(frozen=True, slots=True)
class Problem:
    """A planning problem: robot, world, start, goal and planner settings."""

    name: str
    robot: RobotParameters
    world: World
    start: Endpoint | None
    goal: Endpoint | None
    n_steps: int | None = None
    planner: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<memory>"
    uncertainty: Any = None  # crhil.estimation.world.WorldUncertainty, when the file states one

    def as_dict(self) -> dict[str, Any]:
        """The resolved problem (written into plan and run files)."""
        d: dict[str, Any] = {
            "schema_version": PROBLEM_SCHEMA_VERSION,
            "name": self.name,
            "robot": self.robot.fingerprint(),
            "obstacle": [o.as_dict() for o in self.world.obstacles],
            "world": {"tip_wrench_world": list(self.world.tip_wrench_world),
                      **({} if self.uncertainty is None else {"uncertainty": self.uncertainty.as_dict()})},
            "model": {"n_steps": self.n_steps},
            "planner": dict(self.planner),
        }
        if self.start is not None:
            d["start"] = self.start.as_dict()
        if self.goal is not None:
            d["goal"] = self.goal.as_dict()
        return d


def _where(source: str, key: str) -> str:
    return f"{source}: {key}"


def _number(value: Any, source: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{_where(source, key)} must be a finite number, got {value!r}")
    try:
        number = float(value)  # a TOML integer may be too large for a float
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise ConfigError(f"{_where(source, key)} must be a finite number, got {value!r}")
    return number


def _in_range(value: float, low: float, high: float, source: str, key: str, *, low_open: bool = False) -> float:
    if value > high or value < low or (low_open and value == low):
        bracket = "(" if low_open else "["
        raise ConfigError(f"{_where(source, key)} must lie in {bracket}{low:g}, {high:g}], got {value!r}")
    return value


def _vector(value: Any, n: int, source: str, key: str, bound: float | None = None) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(f"{_where(source, key)} must be a list of {n} numbers, got {value!r}")
    out = tuple(_number(v, source, f"{key}[{i}]") for i, v in enumerate(value))
    if bound is not None:
        for i, v in enumerate(out):
            _in_range(v, -bound, bound, source, f"{key}[{i}]")
    return out


def _check_keys(table: Mapping[str, Any], allowed: set[str], source: str, prefix: str) -> None:
    for key in table:
        if key not in allowed:
            known = ", ".join(sorted(allowed))
            raise ConfigError(f"{_where(source, prefix + key)} is not a known key (known: {known})")


def robot_from_table(table: Mapping[str, Any], source: str, prefix: str = "robot.") -> RobotParameters:
    """RobotParameters from a ``[robot]`` table; missing keys take the paper's values."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{_where(source, prefix.rstrip('.'))} must be a table")
    allowed = {f.name for f in fields(RobotParameters)}
    _check_keys(table, allowed, source, prefix)
    values = {k: _number(v, source, prefix + k) for k, v in table.items()}
    for k, v in values.items():
        _in_range(v, *ROBOT_RANGES[k], source, prefix + k)
    try:
        return RobotParameters(**values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


_OBSTACLE_KEYS = {"shape", "center_m", "start_m", "end_m", "radius_m", "field_radius_m", "stiffness_n_per_m2", "name"}


def _obstacle(table: Any, source: str, key: str) -> Obstacle:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{_where(source, key)} must be a table")
    _check_keys(table, _OBSTACLE_KEYS, source, key + ".")
    shape = table.get("shape")
    if shape not in ("sphere", "capsule"):
        raise ConfigError(f"{_where(source, key + '.shape')} must be 'sphere' or 'capsule', got {shape!r}")
    for required in ("radius_m", "field_radius_m", "stiffness_n_per_m2"):
        if required not in table:
            raise ConfigError(f"{_where(source, key + '.' + required)} is missing")
    radius = _number(table["radius_m"], source, key + ".radius_m")
    field_radius = _number(table["field_radius_m"], source, key + ".field_radius_m")
    stiffness = _number(table["stiffness_n_per_m2"], source, key + ".stiffness_n_per_m2")
    if radius <= 0:
        raise ConfigError(f"{_where(source, key + '.radius_m')} must be positive, got {radius}")
    _in_range(radius, *OBSTACLE_RANGES["radius_m"], source, key + ".radius_m", low_open=True)
    _in_range(field_radius, *OBSTACLE_RANGES["field_radius_m"], source, key + ".field_radius_m", low_open=True)
    if field_radius <= radius:
        raise ConfigError(
            f"{_where(source, key + '.field_radius_m')} ({field_radius}) must exceed radius_m ({radius})"
        )
    if stiffness < 0:
        raise ConfigError(f"{_where(source, key + '.stiffness_n_per_m2')} must not be negative")
    _in_range(stiffness, *OBSTACLE_RANGES["stiffness_n_per_m2"], source, key + ".stiffness_n_per_m2")
    coordinate_max = OBSTACLE_RANGES["coordinate_m"][1]
    if shape == "sphere":
        for bad in ("start_m", "end_m"):
            if bad in table:
                raise ConfigError(f"{_where(source, key + '.' + bad)} is for capsules; a sphere has center_m")
        if "center_m" not in table:
            raise ConfigError(f"{_where(source, key + '.center_m')} is missing")
        center = _vector(table["center_m"], 3, source, key + ".center_m", coordinate_max)
        return Obstacle.sphere(
            center_m=center,  # type: ignore[arg-type]
            radius_m=radius,
            field_radius_m=field_radius,
            stiffness_n_per_m2=stiffness,
        )
    if "center_m" in table:
        raise ConfigError(f"{_where(source, key + '.center_m')} is for spheres; a capsule has start_m and end_m")
    for required in ("start_m", "end_m"):
        if required not in table:
            raise ConfigError(f"{_where(source, key + '.' + required)} is missing")
    start = _vector(table["start_m"], 3, source, key + ".start_m", coordinate_max)
    end = _vector(table["end_m"], 3, source, key + ".end_m", coordinate_max)
    if math.dist(start, end) <= 1e-9:
        raise ConfigError(f"{_where(source, key)}: capsule has zero length (start_m equals end_m)")
    return Obstacle(
        shape="capsule",
        start_m=start,  # type: ignore[arg-type]
        end_m=end,  # type: ignore[arg-type]
        radius_m=radius,
        field_radius_m=field_radius,
        stiffness_n_per_m2=stiffness,
    )


def _endpoint(table: Any, robot: RobotParameters, source: str, key: str) -> Endpoint:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{_where(source, key)} must be a table")
    _check_keys(table, {"tau", "lambda_guess"}, source, key + ".")
    if "tau" not in table:
        raise ConfigError(f"{_where(source, key + '.tau')} is missing")
    tau = _vector(table["tau"], 3, source, key + ".tau")
    problem = robot.tau_violation(np.array(tau))
    if problem:
        raise ConfigError(f"{_where(source, key + '.tau')}: {problem}")
    guess = None
    if "lambda_guess" in table:
        guess = _vector(table["lambda_guess"], 6, source, key + ".lambda_guess", LAMBDA_GUESS_MAX)
    return Endpoint(tau=tau, lambda_guess=guess)  # type: ignore[arg-type]


_TOP_KEYS = {"name", "description", "robot", "obstacle", "world", "start", "goal", "model", "planner", "schema_version"}


def _check_planner_table(planner: Mapping[str, Any], source: str) -> None:
    """Bound the planner's numbers here; their names and types are checked by ``config_from_mapping``."""
    for key, value in planner.items():
        where = f"planner.{key}"
        if key in PLANNER_INT_RANGES and isinstance(value, int) and not isinstance(value, bool):
            low, high = PLANNER_INT_RANGES[key]
            if not low <= value <= high:
                raise ConfigError(f"{_where(source, where)} must be an integer in [{low}, {high}], got {value!r}")
        values = value if isinstance(value, list) else [value]
        for i, v in enumerate(values):
            if isinstance(v, float) and not (math.isfinite(v) and abs(v) <= PLANNER_NUMBER_MAX):
                at = f"{where}[{i}]" if isinstance(value, list) else where
                raise ConfigError(f"{_where(source, at)} must be a finite number with |x| <= {PLANNER_NUMBER_MAX:g}, "
                                  f"got {v!r}")


def problem_from_dict(data: Mapping[str, Any], source: str = "<memory>") -> Problem:
    """Validate a parsed problem document."""
    _check_keys(data, _TOP_KEYS, source, "")
    if "schema_version" in data:
        version = data["schema_version"]
        if isinstance(version, bool) or version != PROBLEM_SCHEMA_VERSION or not isinstance(version, int):
            raise ConfigError(f"{_where(source, 'schema_version')} must be {PROBLEM_SCHEMA_VERSION} "
                              f"(the problem schema this crhil reads), got {version!r}")
    if "description" in data and not isinstance(data["description"], str):
        raise ConfigError(f"{_where(source, 'description')} must be a string, got {data['description']!r}")
    robot = robot_from_table(data.get("robot", {}), source)
    raw_obstacles = data.get("obstacle", [])
    if not isinstance(raw_obstacles, list):
        raise ConfigError(f"{_where(source, 'obstacle')} must be an array of tables ([[obstacle]])")
    if len(raw_obstacles) > MAX_OBSTACLES:
        raise ConfigError(f"{_where(source, 'obstacle')}: {len(raw_obstacles)} obstacles; at most {MAX_OBSTACLES} "
                          "are supported")
    obstacles = tuple(_obstacle(t, source, f"obstacle[{i}]") for i, t in enumerate(raw_obstacles))
    world_table = data.get("world", {})
    if not isinstance(world_table, Mapping):
        raise ConfigError(f"{_where(source, 'world')} must be a table")
    _check_keys(world_table, {"tip_wrench_world", "uncertainty"}, source, "world.")
    wrench = (0.0,) * 6
    if "tip_wrench_world" in world_table:
        wrench = _vector(world_table["tip_wrench_world"], 6, source, "world.tip_wrench_world", TIP_WRENCH_MAX)
    uncertainty = _uncertainty(world_table["uncertainty"], source) if "uncertainty" in world_table else None
    model_table = data.get("model", {})
    if not isinstance(model_table, Mapping):
        raise ConfigError(f"{_where(source, 'model')} must be a table")
    _check_keys(model_table, {"n_steps"}, source, "model.")
    n_steps = model_table.get("n_steps")
    if n_steps is not None and (isinstance(n_steps, bool) or not isinstance(n_steps, int) or not 4 <= n_steps <= 1000):
        raise ConfigError(f"{_where(source, 'model.n_steps')} must be an integer in [4, 1000], got {n_steps!r}")
    planner = data.get("planner", {})
    if not isinstance(planner, Mapping):
        raise ConfigError(f"{_where(source, 'planner')} must be a table")
    _check_planner_table(planner, source)
    name = data.get("name", Path(source).stem if source != "<memory>" else "problem")
    if not isinstance(name, str):
        raise ConfigError(f"{_where(source, 'name')} must be a string")
    return Problem(
        name=name,
        robot=robot,
        world=World(obstacles=obstacles, tip_wrench_world=wrench),  # type: ignore[arg-type]
        start=_endpoint(data["start"], robot, source, "start") if "start" in data else None,
        goal=_endpoint(data["goal"], robot, source, "goal") if "goal" in data else None,
        n_steps=n_steps,
        planner=dict(planner),
        source=source,
        uncertainty=uncertainty,
    )


def _uncertainty(table: Any, source: str) -> Any:
    """``[world.uncertainty]``: how well the file knows its world (the world filter's priors)."""
    from crhil.estimation.world import WorldUncertainty

    if not isinstance(table, Mapping):
        raise ConfigError(f"{_where(source, 'world.uncertainty')} must be a table")
    known = set(WorldUncertainty.__dataclass_fields__)
    _check_keys(table, known, source, "world.uncertainty.")
    values = {}
    for key, value in table.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{_where(source, 'world.uncertainty.' + key)} must be a number, got {value!r}")
        values[key] = float(value)
    try:
        return WorldUncertainty(**values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; any failure is a one-line ConfigError naming the file.

    A FIFO, device or socket is refused before it is opened (reading one
    would block or never end).
    """
    from crhil.io_paths import check_input_file

    p = check_input_file(path, "TOML file")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: malformed TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None


def load_problem(path: str | Path) -> Problem:
    """Read and validate a problem file.

    An empty file (nothing but whitespace and comments) is refused by every
    command that reads one: free space is a file that says so, e.g. an
    empty ``[world]`` table, not a file that says nothing (a truncated copy,
    the wrong path).
    """
    data = read_toml(path)
    if not data:
        raise ConfigError(f"{path}: the problem file is empty (no [robot], [[obstacle]], [world], [start] or "
                          "[goal]); for free space write an empty [world] table")
    return problem_from_dict(data, str(path))
