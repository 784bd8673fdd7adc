"""The exception tree: every fault crhil raises is a ``CrhilError``.

Expected outcomes (a solve that does not converge, a planner that finds no
path) are values, not exceptions; these are for faults and bad input.
"""

from __future__ import annotations


class CrhilError(Exception):
    """Root of every crhil fault; the CLI prints it as one line."""

    exit_code = 1


class ConfigError(CrhilError):
    """A configuration or problem file, or a command-line value, is invalid."""

    exit_code = 2


class PlanFileError(CrhilError):
    """A plan file is truncated, corrupted, foreign or inconsistent."""

    exit_code = 2


class LimitError(CrhilError):
    """A value lies outside the robot's limits."""

    exit_code = 2


class TrajectoryError(CrhilError):
    """A trajectory could not be computed within the robot's limits."""


class DriverError(CrhilError):
    """A motor driver misbehaved."""

    exit_code = 3


class DriverTimeoutError(DriverError):
    """A driver node went silent for longer than its timeout."""


class DriverFaultError(DriverError):
    """A driver reported a fault code."""

    def __init__(self, node: str, code: int, reason: str = "") -> None:
        self.node = node
        self.code = code
        self.reason = reason
        text = f"driver {node} reported fault {code}"
        super().__init__(f"{text}: {reason}" if reason else text)


class ForeignFrameError(DriverError):
    """A frame on the bus that no one but this host may send, or from a node the DBC does not have."""


class RecordFileError(CrhilError):
    """A run log or other record file cannot be written or read."""

    exit_code = 2
