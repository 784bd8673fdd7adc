"""A drive's state machine and watchdog: what every node of the rig does alike.

A node boots mute for ``BOOT_TIME_S``, comes up DISABLED, is enabled and
disabled by ``HostCommand``, faults when the host falls silent for longer
than the watchdog timeout, and latches a fault code until it is cleared.
What enabling or zeroing means for the drive's loop and encoder is the
drive's business: ``Node.command`` says which command it accepted.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from firmware_interface.protocol import Command, DriveState, FaultCode

log = logging.getLogger(__name__)

# A rebooting drive is mute for this long, like a real bootloader.
BOOT_TIME_S = 0.05


@dataclass(slots=True)
class Node:
    """Firmware state common to every drive."""

    name: str
    state: DriveState = DriveState.BOOT
    fault: FaultCode = FaultCode.NONE
    boot_count: int = 0
    boot_ns: int = 0
    booted_ns: int = 0
    last_host_ns: int = 0
    counter: int = 0
    silent: bool = False
    status_due: bool = True

    @classmethod
    def powered_up(cls, name: str, now_ns: int) -> Node:
        """A node that has just been switched on at ``now_ns``."""
        return cls(name=name, boot_ns=now_ns, booted_ns=now_ns + round(BOOT_TIME_S * 1e9))

    def set_state(self, state: DriveState, fault: FaultCode | None = None) -> None:
        """Enter ``state`` (and latch ``fault``); a change is reported at the next tick."""
        if fault is not None and fault != self.fault:
            self.fault = fault
            self.status_due = True
            if fault != FaultCode.NONE:
                log.info("drive %s fault %s", self.name, fault.name)
        if state != self.state:
            self.state = state
            self.status_due = True

    def reboot(self, now_ns: int) -> None:
        """Go mute, forget the state and fault, and count one more boot."""
        self.state, self.fault = DriveState.BOOT, FaultCode.NONE
        self.boot_count = (self.boot_count + 1) % 256
        self.boot_ns = now_ns
        self.booted_ns = now_ns + round(BOOT_TIME_S * 1e9)

    def command(self, code: int, now_ns: int) -> Command | None:
        """Apply a ``HostCommand``; the command the drive must act on, if any.

        Returns ``ENABLE`` when the node has just been enabled (its loop
        starts from the present value) and ``ZERO_ENCODER`` when asked to
        zero; None otherwise. An unknown code faults the node.
        """
        if self.state == DriveState.BOOT:
            return None
        if code == Command.ESTOP:
            self.set_state(DriveState.ESTOP, FaultCode.ESTOP)
        elif code == Command.ENABLE:
            if self.state == DriveState.DISABLED:
                self.last_host_ns = now_ns
                self.set_state(DriveState.ENABLED)
                return Command.ENABLE
        elif code == Command.DISABLE:
            if self.state == DriveState.ENABLED:
                self.set_state(DriveState.DISABLED)
        elif code == Command.CLEAR_FAULT:
            if self.state in (DriveState.FAULT, DriveState.ESTOP):
                self.set_state(DriveState.DISABLED, FaultCode.NONE)
        elif code == Command.ZERO_ENCODER:
            return Command.ZERO_ENCODER
        elif code != Command.NOP:
            self.set_state(DriveState.FAULT, FaultCode.BAD_FRAME)
        return None

    def finish_boot(self, t_ns: int) -> bool:
        """Come up DISABLED once the boot time has passed; True at that tick."""
        if t_ns < self.booted_ns:
            return False
        self.last_host_ns = t_ns
        self.set_state(DriveState.DISABLED)
        return True

    def watch(self, t_ns: int, watchdog_ns: int) -> None:
        """Fault an enabled node whose host has been silent for longer than ``watchdog_ns``."""
        if self.state == DriveState.ENABLED and t_ns - self.last_host_ns > watchdog_ns:
            self.set_state(DriveState.FAULT, FaultCode.WATCHDOG)
