"""Choosing and opening the CAN bus: configuration, never ``~/.canrc``.

python-can normally merges ``~/.canrc``, ``/etc/can.conf`` and ``CAN_*``
variables into every bus it opens; crhil passes everything explicitly and
opens with ``ignore_config=True`` so a bus is exactly what the command line
or the caller said.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from crhil.errors import ConfigError, DriverError

if TYPE_CHECKING:
    import can

DEFAULT_INTERFACE = "virtual"
DEFAULT_CHANNEL = "crhil"
DEFAULT_BITRATE = 1_000_000


def open_bus(interface: str = DEFAULT_INTERFACE, channel: str = DEFAULT_CHANNEL,
             bitrate: int = DEFAULT_BITRATE) -> can.BusABC:
    """Open a python-can bus, e.g. ``("socketcan", "can0")`` or ``("virtual", "crhil")``.

    ``virtual`` buses with the same channel name are connected inside one
    process only. The caller owns the bus and must ``shutdown()`` it.

    Raises
    ------
    ConfigError
        Unknown interface or a bitrate that is not positive.
    DriverError
        The interface exists but the bus cannot be opened (no such device, ...).
    """
    import can  # here, so registering the bus options costs no python-can import

    if interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise ConfigError(f"--interface {interface!r} is not a python-can interface (known: {known})")
    if bitrate <= 0:
        raise ConfigError(f"--bitrate must be positive, got {bitrate}")
    kwargs: dict[str, Any] = {"receive_own_messages": False}
    if interface != "socketcan":
        # SocketCAN takes its bitrate from `ip link`, not from the opener.
        kwargs["bitrate"] = bitrate
    try:
        return can.Bus(interface=interface, channel=channel, ignore_config=True, **kwargs)
    except (can.CanError, OSError, ImportError, ValueError) as exc:
        raise DriverError(f"cannot open CAN bus {interface}:{channel}: {exc}") from None


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--interface``, ``--channel`` and ``--bitrate`` (defaults: virtual, crhil, 1 Mbit/s)."""
    group = parser.add_argument_group("CAN bus")
    group.add_argument("--interface", default=DEFAULT_INTERFACE,
                       help=f"python-can interface: socketcan in a lab, virtual in tests (default {DEFAULT_INTERFACE})")
    group.add_argument("--channel", default=DEFAULT_CHANNEL,
                       help=f"bus channel, e.g. can0 or vcan0 (default {DEFAULT_CHANNEL})")
    group.add_argument("--bitrate", type=int, default=DEFAULT_BITRATE,
                       help=f"nominal bit rate [bit/s] (default {DEFAULT_BITRATE})")


def bus_from_args(args: argparse.Namespace) -> can.BusABC:
    """``open_bus`` with the values ``add_bus_arguments`` parsed."""
    return open_bus(args.interface, args.channel, args.bitrate)
