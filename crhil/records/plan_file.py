"""Plan files: one planner run as MCAP with versioned JSON schemas.

Layout (crhil's messages JSON with ``jsonschema`` schemas; the ``foxglove.*`` scenes are
Foxglove's own protobuf messages with the SDK's schema, see ``crhil.records.foxglove``):

| topic | schema | messages |
|---|---|---|
| ``/plan/config`` | ``crhil.plan.Config`` | 1: crhil and schema versions, resolved robot, problem, planner settings, metric M |
| ``/plan/result`` | ``crhil.plan.Result`` | 1: status, seed, cost, statistics, record counts |
| ``/plan/waypoints`` | ``crhil.plan.Waypoint`` | one per path configuration, in order |
| ``/plan/charts`` | ``crhil.plan.Chart`` | one per chart the path passes through |
| ``/plan/tree`` | ``crhil.plan.Tree`` | 1: every tree node with its parent |
| ``/plan/backbone`` | ``foxglove.SceneUpdate`` | one per waypoint: the backbone as a line strip |
| ``/plan/obstacles`` | ``foxglove.SceneUpdate`` | 1: solids and fields as spheres and cylinders |

A metadata record ``crhil.plan`` repeats the versions so a reader can
refuse a file before parsing messages. Waypoints and backbones carry a
nominal log time of 100 ms per waypoint so Foxglove can scrub the path;
everything else is at time 0.

Reading validates: MCAP structure (magic, footer and summary -- a
truncated MCAP otherwise reads as an empty file), schema names and
versions, record counts against the result message, array shapes, finite
numbers, and the path against the tree (waypoint nodes follow parent
links, start first). Any failure is one ``PlanFileError`` line.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from crhil.errors import ConfigError, PlanFileError
from crhil.io_paths import atomic_write
from crhil.planning.atlas import Chart
from crhil.planning.result import PlanResult, TreeNode, Waypoint
from crhil.records import foxglove
from crhil.records.foxglove import backbone_scene, obstacles_scene

PLAN_SCHEMA_VERSION = 1
PROFILE = "crhil.plan"
MCAP_MAGIC = b"\x89MCAP0\r\n"
WAYPOINT_PERIOD_NS = 100_000_000

TOPIC_CONFIG = "/plan/config"
TOPIC_RESULT = "/plan/result"
TOPIC_WAYPOINTS = "/plan/waypoints"
TOPIC_CHARTS = "/plan/charts"
TOPIC_TREE = "/plan/tree"
TOPIC_BACKBONE = "/plan/backbone"
TOPIC_OBSTACLES = "/plan/obstacles"

_NUM = {"type": "number"}
_INT = {"type": "integer"}


def _vec(n: int) -> dict[str, Any]:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


def _schema(name: str, properties: dict[str, Any], optional: tuple[str, ...] = ()) -> dict[str, Any]:
    return {
        "$id": f"{name}.v{PLAN_SCHEMA_VERSION}",
        "title": name,
        "type": "object",
        "properties": properties,
        "required": sorted(set(properties) - set(optional)),
    }


SCHEMAS: dict[str, dict[str, Any]] = {
    "crhil.plan.Config": _schema("crhil.plan.Config", {
        "crhil_version": {"type": "string"},
        "plan_schema_version": _INT,
        "problem_schema_version": _INT,
        "robot": {"type": "object"},
        "problem": {"type": "object"},
        "planner": {"type": "object"},
        "metric": _vec(9),
    }),
    "crhil.plan.Result": _schema("crhil.plan.Result", {
        "status": {"type": "string"},
        "planner": {"type": "string"},
        "seed": {"type": ["integer", "null"]},
        "cost_mm": {"type": ["number", "null"]},
        "message": {"type": "string"},
        "goal_index": _INT,
        "stats": {"type": "object"},
        "counts": {"type": "object"},
    }),
    "crhil.plan.Waypoint": _schema("crhil.plan.Waypoint", {
        "index": _INT,
        "node_id": _INT,
        "chart_id": _INT,
        "lambda": _vec(6),
        "tau": _vec(3),
        "tip_position_m": _vec(3),
    }),
    "crhil.plan.Chart": _schema("crhil.plan.Chart", {
        "chart_id": _INT,
        "origin": _vec(9),
        "basis": {"type": "array", "items": _vec(3), "minItems": 9, "maxItems": 9},
        "radius": _NUM,
        "epsilon": _NUM,
        "neighbours": {"type": "array", "items": {"type": "object", "properties": {
            "chart_id": _INT, "y": _vec(3)}, "required": ["chart_id", "y"]}},
    }),
    # A two-tree planner's goal-tree nodes carry tree_id 1 (absent: 0), and
    # ``links`` lists the (start-tree node, goal-tree node) joins its path crosses.
    "crhil.plan.Tree": _schema("crhil.plan.Tree", {
        "nodes": {"type": "array", "items": {"type": "object", "properties": {
            "node_id": _INT, "parent_id": _INT, "lambda": _vec(6), "tau": _vec(3),
            "tip_position_m": _vec(3), "cost_mm": _NUM, "chart_id": _INT, "tree_id": _INT}}},
        "links": {"type": "array", "items": {"type": "array", "items": _INT, "minItems": 2, "maxItems": 2}},
    }, optional=("links",)),
}

@dataclass(frozen=True, slots=True)
class PlanMetadata:
    """Versions a plan file was written with."""

    crhil_version: str
    plan_schema_version: int
    problem_schema_version: int


@dataclass(frozen=True, slots=True)
class Plan:
    """A plan as read back from a file.

    Attributes
    ----------
    metadata
        Versions.
    robot
        ``RobotParameters`` fields (``RobotParameters(**plan.robot)`` rebuilds it).
    problem
        ``Problem.as_dict()`` of the problem that was planned.
    planner
        ``PlannerConfig.as_dict()``; its ``stability`` is also ``Plan.stability``.
    metric
        (9,) diagonal of M.
    status
        ``PlanStatus`` value (``"exact"``, ...).
    planner_name, seed, cost_mm, message, goal_index, stats
        As in ``PlanResult``.
    waypoints
        The path, start first.
    charts
        The charts the path passes through (waypoint ``chart_id`` refers to these).
    tree
        Every tree node (a two-tree planner's goal tree after the start tree, ``tree_id`` 1).
    links
        (start-tree node, goal-tree node) joins the path may cross.
    """

    metadata: PlanMetadata
    robot: dict[str, float]
    problem: dict[str, Any]
    planner: dict[str, Any]
    metric: np.ndarray
    status: str
    planner_name: str
    seed: int | None
    cost_mm: float
    message: str
    goal_index: int
    stats: dict[str, Any]
    waypoints: tuple[Waypoint, ...]
    charts: tuple[Chart, ...]
    tree: tuple[TreeNode, ...]
    links: tuple[tuple[int, int], ...] = ()

    @property
    def success(self) -> bool:
        return self.status == "exact"

    @property
    def stability(self) -> str:
        """The stability the planner used: ``"energy"`` or ``"rank"``.

        Files written before the planner had energy stability lack the
        setting; they were planned with the paper's rank test.
        """
        return str(self.planner.get("stability", "rank"))

    def chart(self, chart_id: int) -> Chart:
        for c in self.charts:
            if c.chart_id == chart_id:
                return c
        raise KeyError(chart_id)


def _floats(a: np.ndarray | Sequence[float]) -> list[float]:
    return [float(v) for v in np.asarray(a, dtype=float).reshape(-1)]


def write_plan(
    path: str | Path,
    result: PlanResult,
    *,
    robot: dict[str, float],
    problem: dict[str, Any],
    backbones_m: Sequence[np.ndarray] = (),
    crhil_version: str | None = None,
) -> None:
    """Write ``result`` as a plan file (atomically: a crash leaves no half file).

    Parameters
    ----------
    robot
        ``RobotParameters.fingerprint()``.
    problem
        ``Problem.as_dict()``.
    backbones_m
        One (N+1, 3) [m] backbone per waypoint for the Foxglove scene (may be empty).
    """
    from mcap.writer import CompressionType, Writer

    from crhil import __version__
    from crhil.config import PROBLEM_SCHEMA_VERSION

    version = crhil_version or __version__
    path = Path(path)
    if backbones_m and len(backbones_m) != len(result.path):
        raise PlanFileError(f"{path}: {len(backbones_m)} backbones for {len(result.path)} waypoints")
    path_charts = [c for c in result.charts if c.chart_id in set(result.path_chart_ids())]
    counts = {"waypoints": len(result.path), "charts": len(path_charts), "tree_nodes": len(result.tree),
              "backbones": len(backbones_m)}
    metric = result.config.get("metric") or []
    try:
        with atomic_write(path) as fh:  # a temporary beside `path`, renamed over it once finished
            writer = Writer(fh, compression=CompressionType.ZSTD)
            writer.start(profile=PROFILE, library=f"crhil {version}")
            writer.add_metadata("crhil.plan", {
                "crhil_version": version,
                "plan_schema_version": str(PLAN_SCHEMA_VERSION),
                "problem_schema_version": str(PROBLEM_SCHEMA_VERSION),
            })
            channels: dict[str, int] = {}
            for topic, schema_name, schema in (
                (TOPIC_CONFIG, "crhil.plan.Config", SCHEMAS["crhil.plan.Config"]),
                (TOPIC_RESULT, "crhil.plan.Result", SCHEMAS["crhil.plan.Result"]),
                (TOPIC_WAYPOINTS, "crhil.plan.Waypoint", SCHEMAS["crhil.plan.Waypoint"]),
                (TOPIC_CHARTS, "crhil.plan.Chart", SCHEMAS["crhil.plan.Chart"]),
                (TOPIC_TREE, "crhil.plan.Tree", SCHEMAS["crhil.plan.Tree"]),
            ):
                sid = writer.register_schema(schema_name, "jsonschema", json.dumps(schema).encode())
                channels[topic] = writer.register_channel(
                    topic, "json", sid, {"schema_version": str(PLAN_SCHEMA_VERSION)})
            # The scenes are Foxglove's own messages, with the SDK's schema and encoding.
            name, encoding, data = foxglove.official_schema(foxglove.SCENE_UPDATE_SCHEMA_NAME)
            scene_sid = writer.register_schema(name, encoding, data)
            for topic in (TOPIC_BACKBONE, TOPIC_OBSTACLES):
                channels[topic] = writer.register_channel(
                    topic, foxglove.ENCODING, scene_sid, {"schema_version": str(PLAN_SCHEMA_VERSION)})

            def put(topic: str, obj: dict[str, Any] | bytes, t_ns: int = 0, seq: int = 0) -> None:
                data = obj if isinstance(obj, bytes) else json.dumps(obj, allow_nan=False).encode()
                writer.add_message(channels[topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)

            put(TOPIC_CONFIG, {
                "crhil_version": version,
                "plan_schema_version": PLAN_SCHEMA_VERSION,
                "problem_schema_version": PROBLEM_SCHEMA_VERSION,
                "robot": robot, "problem": problem, "planner": result.config, "metric": _floats(metric),
            })
            put(TOPIC_RESULT, {
                "status": result.status.value, "planner": result.planner, "seed": result.seed,
                "cost_mm": None if math.isnan(result.cost_mm) else float(result.cost_mm),
                "message": result.message, "goal_index": result.goal_index,
                "stats": result.stats.as_dict(wall_times=False), "counts": counts,
            })
            for c in path_charts:
                put(TOPIC_CHARTS, {
                    "chart_id": c.chart_id, "origin": _floats(c.origin),
                    "basis": [_floats(row) for row in c.basis], "radius": c.radius, "epsilon": c.epsilon,
                    "neighbours": [{"chart_id": int(j), "y": _floats(y)}
                                   for j, y in zip(c.neighbour_ids, c.neighbour_y, strict=True)],
                })
            # One-tree files keep the one-tree layout: tree_id and links only when there is a second tree.
            tree_msg: dict[str, Any] = {"nodes": [{
                "node_id": n.node_id, "parent_id": n.parent_id, "lambda": _floats(n.lam), "tau": _floats(n.tau),
                "tip_position_m": _floats(n.tip_position_m), "cost_mm": float(n.cost_mm), "chart_id": n.chart_id,
                **({"tree_id": n.tree_id} if n.tree_id else {}),
            } for n in result.tree]}
            if result.links:
                tree_msg["links"] = [[int(a), int(b)] for a, b in result.links]
            put(TOPIC_TREE, tree_msg)
            put(TOPIC_OBSTACLES, obstacles_scene(problem.get("obstacle", [])))
            for i, w in enumerate(result.path):
                t = i * WAYPOINT_PERIOD_NS
                put(TOPIC_WAYPOINTS, {
                    "index": i, "node_id": w.node_id, "chart_id": w.chart_id, "lambda": _floats(w.lam),
                    "tau": _floats(w.tau), "tip_position_m": _floats(w.tip_position_m),
                }, t, i)
                if backbones_m:
                    put(TOPIC_BACKBONE, backbone_scene(backbones_m[i], t, color=(0.85, 0.1, 0.1, 1.0)), t, i)
            writer.finish()
    except ConfigError as exc:  # the helper's one line for a failed create, write or rename
        raise PlanFileError(str(exc)) from None


# ---------------------------------------------------------------- reading


class _Reject(Exception):
    pass


def _array(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise _Reject(f"{what} is not numeric") from None
    if a.shape != shape:
        raise _Reject(f"{what} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise _Reject(f"{what} has non-finite numbers")
    return a


def _int(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _Reject(f"{what} must be an integer")
    return value


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _Reject(f"{what} must be a finite number")
    return float(value)


def _field(obj: Any, key: str, what: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise _Reject(f"{what} lacks '{key}'")
    return obj[key]


def read_plan(path: str | Path) -> Plan:
    """Read and validate a plan file; any problem is one ``PlanFileError`` line."""
    path = Path(path)
    try:
        return _read(path)
    except _Reject as exc:
        raise PlanFileError(f"{path}: {exc}") from None


def _read(path: Path) -> Plan:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise _Reject("no such file") from None
    except IsADirectoryError:
        raise _Reject("is a directory, not a plan file") from None
    except OSError as exc:
        raise _Reject(f"cannot read: {exc.strerror}") from None
    if not data.startswith(MCAP_MAGIC):
        raise _Reject("not an MCAP file (bad magic bytes)")
    # A truncated MCAP reads as empty through make_reader: insist on the
    # closing magic and a summary before trusting anything in it.
    if len(data) < 2 * len(MCAP_MAGIC) + 20 or not data.endswith(MCAP_MAGIC):
        raise _Reject("truncated MCAP (no footer): the writer did not finish")
    import io

    try:
        reader = make_reader(io.BytesIO(data), validate_crcs=True)
        header = reader.get_header()
        summary = reader.get_summary()
        if summary is None:
            raise _Reject("truncated or corrupted MCAP (no summary section)")
        if header.profile != PROFILE:
            raise _Reject(f"not a crhil plan (MCAP profile {header.profile!r})")
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        messages: dict[str, list[Any]] = {}
        schema_names: dict[str, str] = {}
        for schema, channel, message in reader.iter_messages():
            if schema is None:
                raise _Reject(f"channel {channel.topic} has no schema")
            schema_names[channel.topic] = schema.name
            if schema.name.startswith("foxglove.") and channel.message_encoding == foxglove.ENCODING:
                messages.setdefault(channel.topic, []).append(bytes(message.data))  # drawn, never read back
                continue
            if channel.message_encoding != "json":
                raise _Reject(f"channel {channel.topic} is {channel.message_encoding!r}, expected json")
            try:
                messages.setdefault(channel.topic, []).append(json.loads(message.data))
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise _Reject(f"a message on {channel.topic} is not valid JSON") from None
    except _Reject:
        raise
    except (McapError, EOFError, ValueError, KeyError, OSError, RuntimeError) as exc:
        raise _Reject(f"corrupted MCAP: {exc}") from None
    except Exception as exc:  # the mcap reader raises assorted errors on garbage  # noqa: BLE001
        raise _Reject(f"corrupted MCAP: {type(exc).__name__}: {exc}") from None

    info = meta.get("crhil.plan")
    if info is None:
        raise _Reject("not a crhil plan (no crhil.plan metadata)")
    version = info.get("plan_schema_version")
    if version != str(PLAN_SCHEMA_VERSION):
        raise _Reject(f"plan schema version {version}, this crhil reads {PLAN_SCHEMA_VERSION}")
    expected = {TOPIC_CONFIG: "crhil.plan.Config", TOPIC_RESULT: "crhil.plan.Result",
                TOPIC_TREE: "crhil.plan.Tree", TOPIC_OBSTACLES: "foxglove.SceneUpdate"}
    for topic in expected:
        if len(messages.get(topic, [])) != 1:
            raise _Reject(f"expected one message on {topic}, found {len(messages.get(topic, []))}")
    for topic, name in {**expected, TOPIC_WAYPOINTS: "crhil.plan.Waypoint", TOPIC_CHARTS: "crhil.plan.Chart",
                        TOPIC_BACKBONE: "foxglove.SceneUpdate"}.items():
        if topic in schema_names and schema_names[topic] != name:
            raise _Reject(f"{topic} uses schema {schema_names[topic]!r}, expected {name!r}")

    cfg = messages[TOPIC_CONFIG][0]
    if _field(cfg, "plan_schema_version", "config") != PLAN_SCHEMA_VERSION:
        raise _Reject("config message and metadata disagree on the schema version")
    metadata = PlanMetadata(
        crhil_version=str(_field(cfg, "crhil_version", "config")),
        plan_schema_version=PLAN_SCHEMA_VERSION,
        problem_schema_version=_int(_field(cfg, "problem_schema_version", "config"), "problem_schema_version"),
    )
    robot = _field(cfg, "robot", "config")
    problem = _field(cfg, "problem", "config")
    planner = _field(cfg, "planner", "config")
    if not isinstance(robot, dict) or not isinstance(problem, dict) or not isinstance(planner, dict):
        raise _Reject("config robot, problem and planner must be objects")
    if planner.get("stability", "rank") not in ("energy", "rank"):
        raise _Reject(f"config planner.stability must be 'energy' or 'rank', got {planner['stability']!r}")
    from crhil.model import RobotParameters

    known = {f.name for f in fields(RobotParameters)}
    if set(robot) != known:
        raise _Reject("config robot does not list exactly the RobotParameters fields")
    for k, v in robot.items():
        _number(v, f"robot.{k}")
    metric = _array(_field(cfg, "metric", "config"), (9,), "metric")
    if np.any(metric <= 0):
        raise _Reject("metric must be positive")

    res = messages[TOPIC_RESULT][0]
    status = _field(res, "status", "result")
    from crhil.planning.result import PlanStatus

    if status not in {s.value for s in PlanStatus}:
        raise _Reject(f"unknown status {status!r}")
    counts = _field(res, "counts", "result")
    seed = _field(res, "seed", "result")
    if seed is not None:
        seed = _int(seed, "seed")
    cost = _field(res, "cost_mm", "result")
    cost_mm = math.nan if cost is None else _number(cost, "cost_mm")
    stats = _field(res, "stats", "result")
    if not isinstance(stats, dict):
        raise _Reject("result stats must be an object")

    for topic, key in ((TOPIC_WAYPOINTS, "waypoints"), (TOPIC_CHARTS, "charts"), (TOPIC_BACKBONE, "backbones")):
        found = len(messages.get(topic, []))
        if _int(_field(counts, key, "result counts"), f"counts.{key}") != found:
            raise _Reject(f"{found} messages on {topic}, the result says {counts[key]} (file cut short?)")

    tree_msg = messages[TOPIC_TREE][0]
    tree_nodes = []
    for k, n in enumerate(_field(tree_msg, "nodes", "tree")):
        what = f"tree node {k}"
        node = TreeNode(
            node_id=_int(_field(n, "node_id", what), what),
            parent_id=_int(_field(n, "parent_id", what), what),
            lam=_array(_field(n, "lambda", what), (6,), f"{what} lambda"),
            tau=_array(_field(n, "tau", what), (3,), f"{what} tau"),
            tip_position_m=_array(_field(n, "tip_position_m", what), (3,), f"{what} tip"),
            cost_mm=_number(_field(n, "cost_mm", what), f"{what} cost"),
            chart_id=_int(_field(n, "chart_id", what), what),
            tree_id=_int(n.get("tree_id", 0), f"{what} tree_id") if isinstance(n, dict) else 0,
        )
        if node.tree_id not in (0, 1):
            raise _Reject(f"{what} has tree_id {node.tree_id}, not 0 (start tree) or 1 (goal tree)")
        if node.node_id != k or not (-1 <= node.parent_id < len(_field(messages[TOPIC_TREE][0], "nodes", "tree"))):
            raise _Reject(f"{what} has a bad id or parent")
        tree_nodes.append(node)
    if _int(_field(counts, "tree_nodes", "result counts"), "counts.tree_nodes") != len(tree_nodes):
        raise _Reject("tree node count disagrees with the result")
    for node in tree_nodes:
        if node.parent_id >= 0 and tree_nodes[node.parent_id].tree_id != node.tree_id:
            raise _Reject(f"tree node {node.node_id}'s parent {node.parent_id} is in the other tree")
    raw_links = tree_msg.get("links", []) if isinstance(tree_msg, dict) else []
    if not isinstance(raw_links, list):
        raise _Reject("tree links must be a list of [start-tree node, goal-tree node] pairs")
    links = []
    for k, pair in enumerate(raw_links):
        if not isinstance(pair, list) or len(pair) != 2:
            raise _Reject(f"tree link {k} must be a pair of node ids")
        a, b = (_int(v, f"tree link {k}") for v in pair)
        if not (0 <= a < len(tree_nodes) and 0 <= b < len(tree_nodes)) \
                or tree_nodes[a].tree_id != 0 or tree_nodes[b].tree_id != 1:
            raise _Reject(f"tree link {k} must join a start-tree node to a goal-tree node, got {[a, b]}")
        links.append((a, b))

    charts = []
    for k, c in enumerate(messages.get(TOPIC_CHARTS, [])):
        what = f"chart message {k}"
        neighbours = _field(c, "neighbours", what)
        if not isinstance(neighbours, list):
            raise _Reject(f"{what} neighbours must be a list")
        charts.append(Chart(
            chart_id=_int(_field(c, "chart_id", what), what),
            origin=_array(_field(c, "origin", what), (9,), f"{what} origin"),
            basis=_array(_field(c, "basis", what), (9, 3), f"{what} basis"),
            radius=_number(_field(c, "radius", what), f"{what} radius"),
            epsilon=_number(_field(c, "epsilon", what), f"{what} epsilon"),
            neighbour_ids=tuple(_int(_field(nb, "chart_id", what), what) for nb in neighbours),
            neighbour_y=_array([_field(nb, "y", what) for nb in neighbours], (len(neighbours), 3),
                               f"{what} neighbour y") if neighbours else np.zeros((0, 3)),
        ))
    chart_ids = {c.chart_id for c in charts}

    waypoints = []
    for k, w in enumerate(messages.get(TOPIC_WAYPOINTS, [])):
        what = f"waypoint {k}"
        if _int(_field(w, "index", what), what) != k:
            raise _Reject(f"{what} is out of order")
        wp = Waypoint(
            lam=_array(_field(w, "lambda", what), (6,), f"{what} lambda"),
            tau=_array(_field(w, "tau", what), (3,), f"{what} tau"),
            chart_id=_int(_field(w, "chart_id", what), what),
            tip_position_m=_array(_field(w, "tip_position_m", what), (3,), f"{what} tip"),
            node_id=_int(_field(w, "node_id", what), what),
        )
        if wp.chart_id not in chart_ids:
            raise _Reject(f"{what} refers to chart {wp.chart_id}, which the file does not hold")
        if not (-1 <= wp.node_id < len(tree_nodes)):
            raise _Reject(f"{what} refers to node {wp.node_id}, which the tree does not hold")
        waypoints.append(wp)
    _check_path(waypoints, tree_nodes, status, links)
    return Plan(
        metadata=metadata, robot={k: float(v) for k, v in robot.items()}, problem=problem, planner=planner,
        metric=metric, status=status, planner_name=str(_field(res, "planner", "result")), seed=seed,
        cost_mm=cost_mm, message=str(_field(res, "message", "result")),
        goal_index=_int(_field(res, "goal_index", "result"), "goal_index"), stats=stats,
        waypoints=tuple(waypoints), charts=tuple(charts), tree=tuple(tree_nodes), links=tuple(links),
    )


def _check_path(waypoints: list[Waypoint], tree: list[TreeNode], status: str,
                links: list[tuple[int, int]] | None = None) -> None:
    """The path's nodes must be consecutive edges of the trees, walked either way, or a link.

    A start-tree edge is walked parent to child, a goal-tree edge child to
    parent (towards the goal root); a link joins the two trees once.
    """
    if status == "exact" and not waypoints:
        raise _Reject("status is exact but the path is empty")
    if status != "exact" and waypoints:
        raise _Reject(f"status is {status} but the file holds a path")
    if not waypoints:
        return
    nodes = [w for w in waypoints if w.node_id >= 0]
    if waypoints[0].node_id != 0 or waypoints[-1].node_id < 0:
        raise _Reject("the path must start at the tree root and end at a tree node")
    joins = set(links or ())
    for a, b in zip(nodes, nodes[1:], strict=False):
        ta, tb = tree[a.node_id], tree[b.node_id]
        forward = tb.parent_id == a.node_id and ta.tree_id == 0
        backward = ta.parent_id == b.node_id and ta.tree_id == 1
        if not (forward or backward or (a.node_id, b.node_id) in joins):
            raise _Reject(f"path node {b.node_id} does not follow node {a.node_id} in the tree")
    last = tree[nodes[-1].node_id]
    if last.tree_id == 1 and last.parent_id != -1:
        raise _Reject(f"the path ends at goal-tree node {last.node_id}, which is not a goal (a root of that tree)")
    for w in nodes:
        n = tree[w.node_id]
        if not (np.allclose(n.lam, w.lam, rtol=0, atol=1e-9) and np.allclose(n.tau, w.tau, rtol=0, atol=1e-12)):
            raise _Reject(f"waypoint of node {w.node_id} disagrees with the tree")
