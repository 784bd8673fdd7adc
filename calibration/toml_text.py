"""A small TOML emitter for calibration files (the standard library only reads TOML).

It writes what a calibration holds and nothing more: top-level scalars, then
one level of tables whose values are numbers, booleans, strings or (nested)
lists of them. Floats are written with ``repr`` so they read back bit for bit.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any


def dumps(document: Mapping[str, Any], *, header: Sequence[str] = ()) -> str:
    """TOML text of ``document``; a Mapping value becomes a ``[table]``.

    ``header`` lines are written first, as comments.
    """
    lines = [f"# {line}" if line else "#" for line in header]
    tables = []
    for key, value in document.items():
        if isinstance(value, Mapping):
            tables.append((key, value))
        else:
            lines.append(f"{_key(key)} = {_value(value)}")
    for name, table in tables:
        lines.append("")
        lines.append(f"[{_key(name)}]")
        for key, value in table.items():
            if isinstance(value, Mapping):
                raise TypeError(f"nested table {name}.{key} is not supported")
            lines.append(f"{_key(key)} = {_value(value)}")
    return "\n".join(lines) + "\n"


def _key(key: str) -> str:
    if key and all(c.isalnum() or c in "_-" for c in key):
        return key
    return json.dumps(key)


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string literal is a valid TOML basic string
    if isinstance(value, Sequence):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return _value(value.tolist())
    raise TypeError(f"cannot write {type(value).__name__} to TOML")
