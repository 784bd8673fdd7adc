"""A simulated rig for calibration dry runs: emulator, host driver and simulated operator.

``fast=True`` puts both on one ``SimulatedClock`` (``SimulatedRig``): as fast
as the CPU allows and deterministic. ``fast=False`` runs the emulator in its
real-time thread on the wall clock, as a rig would.
"""

from __future__ import annotations

import itertools
import os

from crhil.clock import Clock, WallClock
from crhil.model import RobotParameters
from firmware_interface.bus import open_bus
from firmware_interface.driver import HostDriver
from firmware_interface.emulator import Emulator
from firmware_interface.operator import SimulatedOperator
from firmware_interface.rig import RigParameters
from firmware_interface.simrig import SimulatedRig

_channels = itertools.count()


class SimulatedCalibrationRig:
    """The emulated rig ``rig``, driven by a host that knows only the nominal ``robot``.

    Attributes
    ----------
    driver, clock, emulator
        The host driver, the shared clock and the emulator.
    operator
        ``SimulatedOperator`` hanging the emulator's reference masses.
    """

    def __init__(self, rig: RigParameters, robot: RobotParameters, *, fast: bool = True) -> None:
        self.rig = rig
        self._sim: SimulatedRig | None = None
        self._buses = []
        if fast:
            self._sim = SimulatedRig(rig, robot=robot)
            self.clock: Clock = self._sim.clock
            self.emulator = self._sim.emulator
            self.driver = self._sim.driver
        else:
            self.clock = WallClock()
            channel = f"crhil-calibrate-{os.getpid()}-{next(_channels)}"
            host_bus, rig_bus = open_bus("virtual", channel), open_bus("virtual", channel)
            self._buses = [host_bus, rig_bus]
            self.emulator = Emulator(rig_bus, self.clock, rig).start()
            self.driver = HostDriver(host_bus, robot, self.clock)
        self.operator = SimulatedOperator(self.emulator)

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            return
        self.driver.close()
        self.emulator.close()
        for bus in self._buses:
            bus.shutdown()

    def __enter__(self) -> SimulatedCalibrationRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
