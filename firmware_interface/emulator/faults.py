"""Fault injection: what a test or a RIG.toml's ``[faults]`` table may do to the drives, checked here.

The link's loss and delay are set on the ``Link``; a stuck load cell, a
silent node and a driver reset on the drives. ``TimedFaults`` fires the
schedule's faults on the emulator's clock and keeps the record of what fired.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from crhil.errors import ConfigError
from firmware_interface.protocol import NODE_NAMES, TENDON_COUNT
from firmware_interface.rig import FaultSchedule

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class Injections:
    """What is injected into the drives now (``SimControl.injections``).

    Attributes
    ----------
    drop_rate
        Probability that the link loses a frame, either direction.
    delay_s
        The link's transport delay, each direction [s].
    silent_nodes
        Names of the nodes that have stopped transmitting.
    stuck_sensors
        Tendons whose load-cell reading is frozen.
    reference_masses_kg
        (4,) the mass hanging on each tendon's load cell [kg], None where none hangs.
    """

    drop_rate: float
    delay_s: float
    silent_nodes: tuple[str, ...]
    stuck_sensors: tuple[int, ...]
    reference_masses_kg: tuple[float | None, ...]


class Injectable(Protocol):
    def reset(self, node: int | str) -> None: ...
    def silence(self, node: int | str, silent: bool = True) -> None: ...
    def stick_sensor(self, tendon: int, stuck: bool = True) -> None: ...


def node_index(node: int | str) -> int:
    """The index of a node given by name or index (``ConfigError`` for neither)."""
    if isinstance(node, str):
        if node not in NODE_NAMES:
            raise ConfigError(f"unknown node {node!r} (nodes: {', '.join(NODE_NAMES)})")
        return NODE_NAMES.index(node)
    if not 0 <= node < len(NODE_NAMES):
        raise ConfigError(f"node index must be in [0, {len(NODE_NAMES) - 1}], got {node}")
    return node


def tendon_index(tendon: int) -> int:
    if not 0 <= tendon < TENDON_COUNT:
        raise ConfigError(f"tendon index must be in [0, {TENDON_COUNT - 1}], got {tendon}")
    return tendon


def check_reference_mass(mass_kg: float | None) -> None:
    if mass_kg is not None and not (math.isfinite(mass_kg) and mass_kg >= 0):
        raise ConfigError(f"reference mass must be a non-negative number of kg, got {mass_kg}")


def check_lambda_guess(lambda_guess: np.ndarray) -> np.ndarray:
    """``lambda_guess`` as (6,) finite floats (``ConfigError`` otherwise)."""
    guess = np.asarray(lambda_guess, dtype=float)
    if guess.shape != (6,) or not np.all(np.isfinite(guess)):
        raise ConfigError(f"place: lambda_guess must be 6 finite numbers, got {lambda_guess!r}")
    return guess


class TimedFaults:
    """The schedule's timed faults, fired on the emulator's clock."""

    def __init__(self, schedule: FaultSchedule, start_ns: int) -> None:
        self._scheduled = [(start_ns + round(at_s * 1e9), kind, node) for at_s, kind, node in schedule.scheduled]
        self.injected: list[tuple[int, str, str]] = []
        """``(t_ns, kind, node)`` of every scheduled fault fired so far."""

    def fire_due(self, t_ns: int, drives: Injectable) -> None:
        """Inject every fault due by ``t_ns``, in schedule order."""
        while self._scheduled and self._scheduled[0][0] <= t_ns:
            _, kind, node = self._scheduled.pop(0)
            log.info("injecting %s on %s", kind, node)
            self.injected.append((t_ns, kind, node))
            if kind == "reset":
                drives.reset(node)
            elif kind == "silence":
                drives.silence(node)
            else:
                drives.stick_sensor(NODE_NAMES.index(node))
