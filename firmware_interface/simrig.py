"""A whole simulated rig in one process: host driver + emulator on a private virtual bus.

For tests, and for commands that run against the emulator in-process
(calibration dry runs; ``crhil execute --sim`` wires its own): one ``SimulatedClock``
drives both ends, so runs are deterministic and faster than real time.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable

import numpy as np

from crhil.clock import SimulatedClock
from crhil.model import RobotParameters
from firmware_interface.bus import open_bus
from firmware_interface.driver import DEFAULT_NODE_TIMEOUT_S, FrameHook, HostDriver
from firmware_interface.emulator import Emulator
from firmware_interface.protocol import DEFAULT_CONTROL_RATE_HZ
from firmware_interface.rig import RigParameters

_channels = itertools.count()
Setpoints = Callable[[int], tuple[np.ndarray, float]]
"""``setpoints(t_ns) -> (tensions_n (4,), length_m)``."""


class SimulatedRig:
    """Emulator and ``HostDriver`` wired together on a fresh virtual channel.

    Parameters
    ----------
    rig
        The true rig (default: nominal).
    robot
        The host's robot (its limits); default the rig's true robot.
    node_timeout_s, frame_hook
        Passed to ``HostDriver``.
    lambda_guess
        (6,) branch hint for the emulator's initial equilibrium.
    """

    def __init__(self, rig: RigParameters | None = None, *, robot: RobotParameters | None = None,
                 node_timeout_s: float = DEFAULT_NODE_TIMEOUT_S, frame_hook: FrameHook | None = None,
                 lambda_guess: np.ndarray | None = None) -> None:
        self.rig = rig if rig is not None else RigParameters()
        self.clock = SimulatedClock()
        self.channel = f"crhil-sim-{os.getpid()}-{next(_channels)}"
        self.host_bus = open_bus("virtual", self.channel)
        self.rig_bus = open_bus("virtual", self.channel)
        self.emulator = Emulator(self.rig_bus, self.clock, self.rig, lambda_guess=lambda_guess).start()
        self.driver = HostDriver(self.host_bus, robot or self.rig.robot, self.clock,
                                 node_timeout_s=node_timeout_s, frame_hook=frame_hook)

    def run(self, duration_s: float, setpoints: Setpoints | None = None, *,
            rate_hz: float = DEFAULT_CONTROL_RATE_HZ, heartbeat: bool = True, check: bool = True) -> int:
        """A minimal fixed-rate host loop for ``duration_s``; returns cycles run.

        Each cycle: poll (raises on faults), check liveness (if ``check``),
        send ``setpoints(t_ns)`` if given, heartbeat (if ``heartbeat``), sleep.
        """
        period_ns = round(1e9 / rate_hz)
        end = self.clock.now_ns() + round(duration_s * 1e9)
        cycles = 0
        next_ns = self.clock.now_ns()
        while next_ns < end:
            self.driver.poll()
            if check:
                self.driver.check_liveness()
            if setpoints is not None:
                tensions, length = setpoints(next_ns)
                self.driver.send_setpoints(tensions, length)
            if heartbeat:
                self.driver.heartbeat()
            next_ns += period_ns
            self.clock.sleep_until(next_ns)
            cycles += 1
        return cycles

    def idle(self, duration_s: float) -> None:
        """Let simulated time pass with the host doing nothing at all."""
        self.clock.advance(round(duration_s * 1e9))

    def close(self) -> None:
        self.driver.close()
        self.emulator.close()
        self.host_bus.shutdown()
        self.rig_bus.shutdown()

    def __enter__(self) -> SimulatedRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
