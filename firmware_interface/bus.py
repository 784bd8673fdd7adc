"""Choosing and opening the CAN bus.

Two ways to say which bus:

- explicitly (``--interface/--channel/--bitrate``, or a caller's arguments):
  ``open_bus`` opens exactly that, with ``ignore_config=True``;
- not at all (the operator's bare ``crhil execute plan.mcap``): ``choose_bus``
  follows python-can's own convention (``can.util.load_config()``: the
  ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG``
  variables, then ``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc``,
  and ``can.ini`` where python-can reads one), and with none of those
  ``socketcan`` on ``can0``. It says where the choice came from, so the
  command can print it on one line.

Explicit flags win key by key. The simulated rig never consults any of this:
it passes its private bus explicitly.

``udp_multicast`` joins processes on one machine (the emulator in its own
process). python-can's own bus there joins the group on the default
interface and sends with a TTL of 1 (onto the local network), and hands
every process its own frames back. ``open_bus`` speaks the same frames
(python-can's msgpack encoding) on a socket that joins and sends on the
loopback interface only with a TTL of 0 (nothing leaves the host), drops
the echo of frames this end sent (on CAN one identifier has one
transmitter), and enlarges the receive buffer so a reader stalled for tens
of ms loses nothing. Its channel is ``GROUP`` or ``GROUP:PORT`` (IPv4),
e.g. ``239.74.163.2:43113``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import socket
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from crhil.errors import ConfigError, DriverError

if TYPE_CHECKING:
    import can

DEFAULT_INTERFACE = "socketcan"
"""The lab's bus when nothing configures one."""
DEFAULT_CHANNEL = "can0"
DEFAULT_BITRATE = 1_000_000
DEFAULT_MULTICAST_PORT = 43113
"""python-can's udp_multicast port."""
DEFAULT_MULTICAST_CHANNEL = f"239.74.163.2:{DEFAULT_MULTICAST_PORT}"
"""python-can's IPv4 udp_multicast group and port (``crhil sim``'s default bus)."""
MULTICAST_RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
"""Asked for (the kernel caps it at ``net.core.rmem_max``): ~16k frames, seconds of traffic."""


@dataclass(frozen=True, slots=True)
class BusChoice:
    """The bus to open and where each part of the choice came from.

    Attributes
    ----------
    interface, channel, bitrate
        python-can's interface name, channel and nominal bit rate [bit/s].
    source
        Human-readable origin, e.g. ``"--interface, --channel"``,
        ``"CAN_INTERFACE, CAN_CHANNEL"``, ``"/home/op/.canrc"`` or
        ``"default: nothing configured"``.
    """

    interface: str
    channel: str
    bitrate: int
    source: str

    def describe(self) -> str:
        """One line: ``"socketcan:can0 at 1000000 bit/s (from ~/.canrc)"``."""
        rate = "" if self.interface == "socketcan" else f" at {self.bitrate} bit/s"
        return f"{self.interface}:{self.channel}{rate} (from {self.source})"


def _config_file_sources() -> list[str]:
    """python-can's config files that exist, in its reading order (later ones override)."""
    import can.util

    return [p for p in (os.path.expanduser(f) for f in can.util.CONFIG_FILES) if os.path.isfile(p)]


def _file_key_source(key: str, files: list[str]) -> str | None:
    from configparser import ConfigParser

    found = None
    for path in files:
        parser = ConfigParser()
        try:
            parser.read(path)
        except Exception:  # noqa: BLE001 — python-can's own read reports it below
            continue
        if parser.has_section("default") and (key in parser["default"]
                                              or (key == "interface" and "bustype" in parser["default"])):
            found = path
    return found


def _python_can_key_source(key: str, files: list[str]) -> str | None:
    env = {"interface": "CAN_INTERFACE", "channel": "CAN_CHANNEL", "bitrate": "CAN_BITRATE"}[key]
    if os.environ.get(env):
        return env
    try:
        if key in json.loads(os.environ.get("CAN_CONFIG", "{}")):
            return "CAN_CONFIG"
    except (ValueError, TypeError):
        pass
    return _file_key_source(key, files)


def choose_bus(interface: str | None = None, channel: str | None = None,
               bitrate: int | None = None) -> BusChoice:
    """The bus for a real rig: explicit values, else python-can's configuration, else socketcan:can0.

    Parameters
    ----------
    interface, channel, bitrate
        What the command line said (None: not given). Each given value wins
        over any configuration.

    Raises
    ------
    ConfigError
        python-can's configuration cannot be read (``CAN_CONFIG`` not JSON,
        an unknown interface, a bitrate that is not an integer).
    """
    import can
    import can.util

    given = {"interface": interface, "channel": channel, "bitrate": bitrate}
    flags = {"interface": "--interface", "channel": "--channel", "bitrate": "--bitrate"}
    if all(v is not None for v in given.values()):
        return BusChoice(str(interface), str(channel), int(bitrate or 0),
                         ", ".join(flags.values()))
    files = _config_file_sources()
    # python-can refuses a configuration without an interface; ours is then the lab default.
    seed = {k: v for k, v in given.items() if v is not None}
    if "interface" not in seed and _python_can_key_source("interface", files) is None:
        seed["interface"] = DEFAULT_INTERFACE
    try:
        config = dict(can.util.load_config(config=seed))
    except json.JSONDecodeError as exc:
        raise ConfigError(f"CAN_CONFIG: python-can's configuration variable is not JSON ({exc.msg})") from None
    except can.CanInterfaceNotImplementedError as exc:
        raise ConfigError(f"python-can configuration: {exc} (check CAN_INTERFACE and ~/.canrc)") from None
    except (ValueError, KeyError) as exc:
        raise ConfigError(f"python-can configuration cannot be read: {exc}") from None
    defaults = {"interface": DEFAULT_INTERFACE, "channel": DEFAULT_CHANNEL, "bitrate": DEFAULT_BITRATE}
    values: dict[str, Any] = {}
    origins: list[str] = []
    for key in ("interface", "channel", "bitrate"):
        found = _python_can_key_source(key, files)
        if given[key] is not None:
            values[key], origin = given[key], flags[key]
        elif config.get(key) is not None and found is not None:
            values[key], origin = config[key], found
        elif config.get(key) is not None and not (key == "interface" and config[key] == DEFAULT_INTERFACE):
            values[key], origin = config[key], "can.rc"
        else:
            values[key], origin = defaults[key], None
        if origin is not None and origin not in origins:
            origins.append(origin)
    if values["interface"] != DEFAULT_INTERFACE and values["channel"] == DEFAULT_CHANNEL \
            and given["channel"] is None and config.get("channel") is None:
        raise ConfigError(f"the CAN bus is configured as interface {values['interface']!r} "
                          f"(from {', '.join(origins)}) but no channel: give --channel or CAN_CHANNEL")
    try:
        rate = int(values["bitrate"])
    except (TypeError, ValueError):
        raise ConfigError(f"bitrate {values['bitrate']!r} (from {', '.join(origins)}) is not an integer") from None
    source = ", ".join(origins) if origins else "default: nothing configured"
    return BusChoice(str(values["interface"]), str(values["channel"]), rate, source)


def _multicast_address(channel: str) -> tuple[str, int]:
    """``GROUP`` or ``GROUP:PORT`` (IPv4) -> (group, port)."""
    group, port = channel, DEFAULT_MULTICAST_PORT
    if channel.count(":") == 1:
        group, _, text = channel.partition(":")
        try:
            port = int(text)
        except ValueError:
            raise ConfigError(f"--channel {channel!r}: udp_multicast port {text!r} is not an integer") from None
        if not 1 <= port <= 65535:
            raise ConfigError(f"--channel {channel!r}: udp_multicast port must be in [1, 65535]")
    return group, port


def _loopback_multicast_socket(group: str, port: int) -> socket.socket:
    """A UDP socket in ``group`` on the loopback interface only, sending with TTL 0."""
    try:
        group_bytes = socket.inet_aton(group)
    except OSError:
        raise ConfigError(f"--channel {group!r}: udp_multicast needs an IPv4 multicast group, e.g. 239.74.163.2") \
            from None
    if not 224 <= group_bytes[0] <= 239:
        raise ConfigError(f"--channel {group!r} is not an IPv4 multicast group (224.0.0.0 to 239.255.255.255)")
    loopback = socket.inet_aton("127.0.0.1")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        # TTL 0 and the loopback interface for sending and membership: nothing, not even an
        # IGMP report, reaches a network; IP_MULTICAST_LOOP delivers to this host's members.
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        with contextlib.suppress(OSError):  # the default buffer works; it only tolerates shorter stalls
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, MULTICAST_RECEIVE_BUFFER_BYTES)
        sock.bind((group, port))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group_bytes + loopback)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


def _open_loopback_multicast(channel: str) -> can.BusABC:
    import can
    from can.interfaces.udp_multicast.utils import is_msgpack_installed, pack_message, unpack_message

    is_msgpack_installed()
    group, port = _multicast_address(channel)
    sock = _loopback_multicast_socket(group, port)

    class LoopbackMulticastBus(can.BusABC):  # type: ignore[misc]
        """python-can's udp_multicast frames (msgpack) on loopback, without the echo of its own frames."""

        def __init__(self) -> None:
            self._sock = sock
            self._destination = (group, port)
            self._sent_ids: set[tuple[int, bool]] = set()
            super().__init__(channel=f"{group}:{port}")
            self.channel_info = f"udp_multicast {group}:{port} on loopback"

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self._sent_ids.add((msg.arbitration_id, msg.is_extended_id))
            try:
                self._sock.sendto(pack_message(msg), self._destination)
            except OSError as exc:
                raise can.CanOperationError(f"udp_multicast send failed: {exc}") from None

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            end = None if timeout is None else time.monotonic() + timeout
            while True:
                try:
                    data = self._sock.recv(65536)
                except BlockingIOError:
                    remaining = None if end is None else end - time.monotonic()
                    if remaining is not None and remaining <= 0.0:
                        return None, False
                    select.select([self._sock], [], [], remaining)
                    continue
                except OSError as exc:
                    raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from None
                try:
                    msg = unpack_message(data, replace={"timestamp": time.time()}, check=True)
                except Exception as exc:  # noqa: BLE001 — a stray datagram on the group is a bus error
                    raise can.CanOperationError(f"could not unpack a udp_multicast frame: {exc}") from None
                if (msg.arbitration_id, msg.is_extended_id) not in self._sent_ids:
                    return msg, False
                # An echo of our own frame: read on.

        def fileno(self) -> int:
            return self._sock.fileno()

        def shutdown(self) -> None:
            if not self._is_shutdown:
                self._sock.close()
            super().shutdown()

    return LoopbackMulticastBus()


def open_bus(interface: str, channel: str, bitrate: int = DEFAULT_BITRATE) -> can.BusABC:
    """Open exactly this python-can bus, e.g. ``("socketcan", "can0")`` or ``("virtual", "crhil")``.

    ``virtual`` buses with the same channel name are connected inside one
    process only; ``udp_multicast`` (channel ``GROUP[:PORT]``) connects
    processes on this host. The caller owns the bus and must ``shutdown()`` it.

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
    try:
        if interface == "udp_multicast":
            return _open_loopback_multicast(channel)
        kwargs: dict[str, Any] = {"receive_own_messages": False}
        if interface != "socketcan":
            # SocketCAN takes its bitrate from `ip link`, not from the opener.
            kwargs["bitrate"] = bitrate
        return can.Bus(interface=interface, channel=channel, ignore_config=True, **kwargs)
    except (can.CanError, OSError, ImportError, ValueError) as exc:
        cause = exc.__cause__ if isinstance(exc, can.CanError) and exc.__cause__ is not None else None
        detail = f"{exc}: {cause}" if cause is not None else str(exc)
        hint = ""
        if interface == "socketcan" and isinstance(exc, OSError | can.CanError) and "No such device" in detail:
            hint = f" (is {channel} up? `ip link set {channel} up type can bitrate {bitrate}`)"
        raise DriverError(f"cannot open CAN bus {interface}:{channel}: {detail}{hint}") from None


def add_bus_arguments(parser: argparse.ArgumentParser, description: str | None = None) -> None:
    """Add ``--interface``, ``--channel`` and ``--bitrate`` (not given: None, see ``choose_bus``)."""
    group = parser.add_argument_group(
        "CAN bus", description or (
            "Not given: python-can's configuration (CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE, ~/.canrc, "
            f"/etc/can.conf), else {DEFAULT_INTERFACE} on {DEFAULT_CHANNEL}. Given flags win."))
    group.add_argument("--interface", default=None,
                       help="python-can interface: socketcan in a lab, udp_multicast between processes here")
    group.add_argument("--channel", default=None,
                       help="bus channel, e.g. can0, vcan0, or GROUP[:PORT] for udp_multicast")
    group.add_argument("--bitrate", type=int, default=None,
                       help=f"nominal bit rate [bit/s] (default {DEFAULT_BITRATE})")


def bus_choice_from_args(args: argparse.Namespace) -> BusChoice:
    """``choose_bus`` with the values ``add_bus_arguments`` parsed."""
    return choose_bus(getattr(args, "interface", None), getattr(args, "channel", None),
                      getattr(args, "bitrate", None))


def bus_from_args(args: argparse.Namespace) -> can.BusABC:
    """Open the bus ``bus_choice_from_args`` picks."""
    choice = bus_choice_from_args(args)
    return open_bus(choice.interface, choice.channel, choice.bitrate)
