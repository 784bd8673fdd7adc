"""One module per ``crhil`` subcommand, each with ``register(subparsers)``.

``COMMANDS`` lists them in help order; a new subcommand is a new module here
plus one line in that tuple.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

COMMANDS = (
    "crhil.commands.statics",
    "crhil.commands.plan",
    "crhil.commands.plot",
    "crhil.commands.execute",
    "crhil.commands.demo",
    "crhil.commands.bench",
    "crhil.commands.sim",
    "crhil.commands.calibrate",
)


def print_json(obj: Any) -> None:
    """One JSON object on stdout."""
    print(json.dumps(obj))  # noqa: T201


def floats(values: Sequence[float]) -> list[float]:
    return [float(v) for v in values]
