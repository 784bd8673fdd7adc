"""Foxglove messages built with the official foxglove-sdk definitions.

Scenes (``foxglove.SceneUpdate``: backbones, obstacles and their fields) and
log lines (``foxglove.Log``: the run's events) are built from the SDK's
``foxglove.messages`` classes and encoded with them (protobuf); the schema
written next to them is the SDK's own (``get_schema()``: a protobuf
``FileDescriptorSet``), so Foxglove and any protobuf reader decode them
without a copy of ours. Plan files, run logs and the live view all use
these helpers.

Foxglove defines no schema for plots: its Plot panel reads any numeric
field, so the numeric topics stay crhil's JSON messages.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from foxglove import messages as fm

SCENE_UPDATE_SCHEMA_NAME = "foxglove.SceneUpdate"
LOG_SCHEMA_NAME = "foxglove.Log"
ENCODING = "protobuf"
FRAME_ID = "base"

_MESSAGE_TYPES: dict[str, Any] = {SCENE_UPDATE_SCHEMA_NAME: fm.SceneUpdate, LOG_SCHEMA_NAME: fm.Log}

# Event kinds logged above Info on ``foxglove.Log`` (everything else is Info).
_ERROR_KINDS = frozenset({"stop", "disable_failed", "ramp_failed", "ramp_setpoint_refused", "replan_failed"})
_WARNING_KINDS = frozenset({"left_chart", "sensor_flagged", "snap", "plant_lost", "relocalized", "ramp_down"})


def official_schema(name: str) -> tuple[str, str, bytes]:
    """(name, encoding, data) of the SDK's schema for ``name`` (``foxglove.SceneUpdate``, ``foxglove.Log``)."""
    schema = _MESSAGE_TYPES[name].get_schema()
    return schema.name, schema.encoding, bytes(schema.data)


def _stamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(int(t_ns) // 1_000_000_000, int(t_ns) % 1_000_000_000)


def _color(rgba: Sequence[float]) -> fm.Color:
    r, g, b, a = (float(v) for v in rgba)
    return fm.Color(r=r, g=g, b=b, a=a)


def _pose(position: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
          orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> fm.Pose:
    x, y, z = (float(v) for v in position)
    qx, qy, qz, qw = (float(v) for v in orientation)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))


def backbone_entity(
    positions_m: np.ndarray,
    *,
    t_ns: int,
    entity_id: str = "backbone",
    rgba: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 1.0),
    thickness_m: float = 0.002,
) -> fm.SceneEntity:
    """One scene entity: the backbone centreline ``positions_m`` (N, 3) [m] as a line strip."""
    line = fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(), thickness=float(thickness_m),
        scale_invariant=False, color=_color(rgba),
        points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in np.asarray(positions_m)],
    )
    return fm.SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME_ID, id=entity_id, lines=[line])


def sphere_entity(center_m: np.ndarray, *, t_ns: int, entity_id: str, diameter_m: float,
                  rgba: tuple[float, float, float, float]) -> fm.SceneEntity:
    """One scene entity: a sphere of ``diameter_m`` [m] at ``center_m`` (3,) [m]."""
    d = float(diameter_m)
    sphere = fm.SpherePrimitive(pose=_pose(center_m), size=fm.Vector3(x=d, y=d, z=d), color=_color(rgba))
    return fm.SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME_ID, id=entity_id, spheres=[sphere])


def scene_update(entities: Sequence[fm.SceneEntity]) -> bytes:
    """A ``foxglove.SceneUpdate`` (encoded) adding or replacing ``entities``."""
    return bytes(fm.SceneUpdate(entities=list(entities)).encode())


def backbone_scene(points_m: np.ndarray, t_ns: int, *, color: tuple[float, float, float, float],
                   entity_id: str = "backbone") -> bytes:
    """A ``foxglove.SceneUpdate`` (encoded) drawing one backbone (n, 3) [m] as a line strip."""
    return scene_update([backbone_entity(points_m, t_ns=t_ns, entity_id=entity_id, rgba=color)])


def _quat_z_to(v: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) rotating +z onto unit vector ``v``."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, v)
    s = float(np.linalg.norm(axis))
    c = float(z @ v)
    if s < 1e-12:
        return (1.0, 0.0, 0.0, 0.0) if c < 0 else (0.0, 0.0, 0.0, 1.0)
    axis = axis / s
    half = 0.5 * math.atan2(s, c)
    return (float(axis[0] * math.sin(half)), float(axis[1] * math.sin(half)),
            float(axis[2] * math.sin(half)), float(math.cos(half)))


def obstacle_entities(obstacles: Sequence[dict[str, Any]], *, t_ns: int = 0) -> list[fm.SceneEntity]:
    """One entity per obstacle (problem-file tables): its solid (opaque) and field (transparent)."""
    entities = []
    for k, ob in enumerate(obstacles):
        if ob["shape"] == "sphere":
            a = b = np.asarray(ob["center_m"], dtype=float)
        else:
            a, b = np.asarray(ob["start_m"], dtype=float), np.asarray(ob["end_m"], dtype=float)
        spheres, cylinders = [], []
        for radius, rgba in ((ob["radius_m"], (0.45, 0.45, 0.45, 1.0)),
                             (ob["field_radius_m"], (1.0, 0.6, 0.2, 0.15))):
            d = 2.0 * float(radius)
            for c in ((a,) if np.allclose(a, b) else (a, b)):
                spheres.append(fm.SpherePrimitive(pose=_pose(c), size=fm.Vector3(x=d, y=d, z=d), color=_color(rgba)))
            if not np.allclose(a, b):
                axis = b - a
                length = float(np.linalg.norm(axis))
                cylinders.append(fm.CylinderPrimitive(
                    pose=_pose(0.5 * (a + b), _quat_z_to(axis / length)), size=fm.Vector3(x=d, y=d, z=length),
                    bottom_scale=1.0, top_scale=1.0, color=_color(rgba)))
        entities.append(fm.SceneEntity(timestamp=_stamp(t_ns), frame_id=FRAME_ID, id=f"obstacle{k}",
                                       spheres=spheres, cylinders=cylinders))
    return entities


def obstacles_scene(obstacles: Sequence[dict[str, Any]]) -> bytes:
    """A ``foxglove.SceneUpdate`` (encoded) with each obstacle's solid and field."""
    return scene_update(obstacle_entities(obstacles))


def log_level(kind: str) -> fm.LogLevel:
    """The ``foxglove.Log`` level of an event kind."""
    if kind in _ERROR_KINDS:
        return fm.LogLevel.Error
    if kind in _WARNING_KINDS:
        return fm.LogLevel.Warning
    return fm.LogLevel.Info


def log_entry(t_ns: int, kind: str, message: str) -> fm.Log:
    """A ``foxglove.Log``: one event, named by its kind."""
    return fm.Log(timestamp=_stamp(t_ns), level=log_level(kind), message=message, name=kind)


def log_message(t_ns: int, kind: str, message: str) -> bytes:
    """A ``foxglove.Log`` (encoded): one event, named by its kind."""
    return bytes(log_entry(t_ns, kind, message).encode())


def decode(schema_name: str, schema_data: bytes, data: bytes) -> dict[str, Any]:
    """Decode one message with its protobuf schema (a ``FileDescriptorSet``) into a dict.

    Needs the ``protobuf`` package (the ``test`` extra); crhil itself never
    decodes its scenes.
    """
    from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema_data).file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
    msg = cls.FromString(data)
    return json_format.MessageToDict(msg, preserving_proto_field_name=True)
