"""The following-error window: how far a measurement may stray from its command, and for how long.

IEC 61800-5-2 / CiA 402 call it the following error: a drive whose
measured value leaves a window around its command for longer than a set
time is a fault. Here the host watches every cycle: each tendon's
measured tension against the tension commanded, and the stage's position
against the length commanded. A robot file's ``[following_error]`` table
sets the window and the time (``following_from_table``).

Defaults, from the robot's limits (``RobotParameters``) and the loop:
- ``tension_window_n = 3.0``: a tension command moves at most 20 N/s
  (``max_tension_rate_n_per_s``); the drive's tension loop (5 ms time
  constant), a feedback period and a control period lag it by about 10 ms,
  0.2 N. Three newtons is 150 ms of lag at the rate limit, 3 times the
  start check's 1 N, and 4 % of the 70 N range: a tendon pulled by
  someone else, a stuck load cell or a slipping spool leaves it, load-cell
  noise (5 mN) and lag do not.
- ``length_window_m = 3e-3``: the stage moves at most 20 mm/s
  (``max_length_rate_m_per_s``); 3 mm is the same 150 ms of lag at that
  rate. Both windows allow a round trip of about 100 ms (a transport delay
  of 50 ms each way, which no CAN bus has and a loaded host can see) plus
  the drives' own lag; a jammed stage or a tendon held by someone else
  leaves them within a few tenths of a second.
- ``time_s = 0.1``: as long as the host waits for a silent node: longer
  than Python's tens-of-ms stalls and a few lost frames.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from crhil.errors import ConfigError


@dataclass(frozen=True, slots=True, kw_only=True)
class FollowingErrorLimits:
    """The following-error window (defaults justified in the module docstring).

    Attributes
    ----------
    tension_window_n
        Largest |measured − commanded| tendon tension [N].
    length_window_m
        Largest |measured − commanded| backbone length [m].
    time_s
        How long a measurement may stay outside its window [s].
    """

    tension_window_n: float = 3.0
    length_window_m: float = 3e-3
    time_s: float = 0.1


DEFAULT_FOLLOWING = FollowingErrorLimits()

_RANGES = {"tension_window_n": (0.01, 100.0), "length_window_m": (1e-6, 0.1), "time_s": (0.0, 10.0)}


def following_from_table(table: Any, source: str) -> FollowingErrorLimits:
    """``FollowingErrorLimits`` from a robot file's ``[following_error]`` table; one line naming file and key."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: following_error must be a table")
    values: dict[str, float] = {}
    for key, value in table.items():
        where = f"{source}: following_error.{key}"
        if key not in _RANGES:
            raise ConfigError(f"{where} is not a known key (known: {', '.join(_RANGES)})")
        lo, hi = _RANGES[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or not lo <= value <= hi:
            raise ConfigError(f"{where} must be a number in [{lo:g}, {hi:g}], got {value!r}")
        values[key] = float(value)
    return FollowingErrorLimits(**values)
