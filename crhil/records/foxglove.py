"""Foxglove ``SceneUpdate`` messages (JSON encoding): backbones and obstacles.

Foxglove recognises the message by its schema name, ``foxglove.SceneUpdate``;
the JSON schema below is the subset crhil writes. Plan files and run logs
both use these helpers.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

SCENE_UPDATE_SCHEMA_NAME = "foxglove.SceneUpdate"

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_VEC3 = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_COLOR = {"type": "object", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}}
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": SCENE_UPDATE_SCHEMA_NAME,
    "description": "An update to the entities displayed in a 3D scene (subset used by crhil)",
    "type": "object",
    "properties": {
        "deletions": {"type": "array"},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": {"type": "object"}, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": {"type": "object"}, "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array"}, "arrows": {"type": "array"}, "cubes": {"type": "array"},
            "spheres": {"type": "array"}, "cylinders": {"type": "array"},
            "lines": {"type": "array", "items": {"type": "object", "properties": {
                "type": _INT, "pose": {"type": "object"}, "thickness": _NUM,
                "scale_invariant": {"type": "boolean"},
                "points": {"type": "array", "items": _VEC3}, "color": _COLOR,
                "colors": {"type": "array"}, "indices": {"type": "array"}}}},
            "triangles": {"type": "array"}, "texts": {"type": "array"}, "models": {"type": "array"},
        }}},
    },
    "required": ["deletions", "entities"],
}

_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def schema_bytes() -> bytes:
    return json.dumps(SCENE_UPDATE_SCHEMA).encode()


def _color(r: float, g: float, b: float, a: float) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns) // 1_000_000_000, "nsec": int(t_ns) % 1_000_000_000}


def _entity(entity_id: str, t_ns: int, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    e: dict[str, Any] = {
        "timestamp": _stamp(t_ns), "frame_id": "base", "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
    }
    for key in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[key] = primitives.get(key, [])
    return e


def backbone_entity(
    positions_m: np.ndarray,
    *,
    t_ns: int,
    entity_id: str = "backbone",
    rgba: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 1.0),
    thickness_m: float = 0.002,
) -> dict[str, Any]:
    """One scene entity: the backbone centreline ``positions_m`` (N, 3) [m] as a line strip."""
    line = {
        "type": 0, "pose": _IDENTITY_POSE, "thickness": thickness_m, "scale_invariant": False,
        "points": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in np.asarray(positions_m)],
        "color": _color(*rgba), "colors": [], "indices": [],
    }
    return _entity(entity_id, t_ns, lines=[line])


def backbone_scene(points_m: np.ndarray, t_ns: int, *, color: tuple[float, float, float, float]) -> dict[str, Any]:
    """A SceneUpdate (dict) drawing one backbone (n, 3) [m] as a line strip."""
    return {"deletions": [], "entities": [backbone_entity(points_m, t_ns=t_ns, rgba=color)]}


def scene_update(entities: list[dict[str, Any]]) -> bytes:
    """A SceneUpdate message (JSON bytes) adding or replacing ``entities``."""
    return json.dumps({"deletions": [], "entities": entities}).encode()


def _quat_z_to(v: np.ndarray) -> dict[str, float]:
    """Quaternion rotating +z onto unit vector ``v``."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, v)
    s = np.linalg.norm(axis)
    c = float(z @ v)
    if s < 1e-12:
        return {"x": 1.0, "y": 0.0, "z": 0.0, "w": 0.0} if c < 0 else {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    axis = axis / s
    half = 0.5 * math.atan2(s, c)
    return {"x": float(axis[0] * math.sin(half)), "y": float(axis[1] * math.sin(half)),
            "z": float(axis[2] * math.sin(half)), "w": float(math.cos(half))}


def obstacles_scene(obstacles: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A SceneUpdate (dict) with each obstacle's solid (opaque) and field (transparent)."""
    entities = []
    for k, ob in enumerate(obstacles):
        if ob["shape"] == "sphere":
            a = b = np.asarray(ob["center_m"], dtype=float)
        else:
            a, b = np.asarray(ob["start_m"], dtype=float), np.asarray(ob["end_m"], dtype=float)
        spheres, cylinders = [], []
        for radius, color in ((ob["radius_m"], _color(0.45, 0.45, 0.45, 1.0)),
                              (ob["field_radius_m"], _color(1.0, 0.6, 0.2, 0.15))):
            d = 2.0 * radius
            for c in ((a,) if np.allclose(a, b) else (a, b)):
                spheres.append({"pose": {"position": {"x": float(c[0]), "y": float(c[1]), "z": float(c[2])},
                                         "orientation": _IDENTITY_POSE["orientation"]},
                                "size": {"x": d, "y": d, "z": d}, "color": color})
            if not np.allclose(a, b):
                mid, axis = 0.5 * (a + b), b - a
                length = float(np.linalg.norm(axis))
                cylinders.append({"pose": {"position": {"x": float(mid[0]), "y": float(mid[1]), "z": float(mid[2])},
                                           "orientation": _quat_z_to(axis / length)},
                                  "size": {"x": d, "y": d, "z": length}, "bottom_scale": 1.0, "top_scale": 1.0,
                                  "color": color})
        entities.append(_entity(f"obstacle{k}", 0, spheres=spheres, cylinders=cylinders))
    return {"deletions": [], "entities": entities}
