"""Foxglove ``SceneUpdate`` messages (JSON encoding) for backbone shapes.

Foxglove recognises the schema by its name, ``foxglove.SceneUpdate``; the
JSON schema below covers the fields crhil writes (line primitives).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

SCENE_UPDATE_SCHEMA_NAME = "foxglove.SceneUpdate"

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in ("x", "y", "z")}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in ("r", "g", "b", "a")}}
_LINE = {
    "type": "object",
    "properties": {
        "type": {"type": "integer"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
        "thickness": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _VEC3},
        "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer"}},
    },
}
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": {"type": "object"}},
                    "lines": {"type": "array", "items": _LINE},
                },
            },
        },
    },
}


def schema_bytes() -> bytes:
    return json.dumps(SCENE_UPDATE_SCHEMA).encode()


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def backbone_entity(
    positions_m: np.ndarray,
    *,
    t_ns: int,
    entity_id: str,
    rgba: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 1.0),
    thickness_m: float = 0.002,
    frame_id: str = "base",
) -> dict[str, Any]:
    """One scene entity: the backbone centreline ``positions_m`` (N, 3) [m] as a line strip."""
    r, g, b, a = rgba
    points = [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in np.asarray(positions_m)]
    return {
        "timestamp": _time(t_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "lines": [
            {
                "type": 0,
                "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                "thickness": thickness_m,
                "scale_invariant": False,
                "points": points,
                "color": {"r": r, "g": g, "b": b, "a": a},
                "colors": [],
                "indices": [],
            }
        ],
    }


def scene_update(entities: list[dict[str, Any]]) -> bytes:
    """A SceneUpdate message (JSON bytes) adding or replacing ``entities``."""
    return json.dumps({"deletions": [], "entities": entities}).encode()
