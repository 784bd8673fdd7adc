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
of ms loses nothing. It sends from a second socket, bound to its own
loopback port, so the echo of its own frames is told by the datagram's
source address and dropped before it is unpacked or becomes a
``can.Message`` (python-can's bus has no way to skip them: it builds every
frame it receives). A receive that must not wait (``recv(timeout=0)``,
the control cycle's poll) and every send are single non-blocking system
calls made without releasing the interpreter lock (libc through
``ctypes.PyDLL``): a socket call from Python's ``socket`` module releases
it, and a worker thread that wants it (the supervisor's estimator, the run
log's writer) takes it and keeps it for up to a switch interval, once per
frame - the cycle's drain of 5-8 datagrams then waited for it 5-8 times.
Its receive buffer is the bus's own: one thread receives (the cycle, or
the emulator's tick), as with any python-can bus.
Its channel is ``GROUP`` or ``GROUP:PORT`` (IPv4), e.g. ``239.74.163.2:43113``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import errno
import functools
import json
import os
import select
import socket
import sys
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


class _HeldLockCalls:
    """libc's ``recvfrom`` and ``sendto``, called without releasing the interpreter lock.

    Only for non-blocking calls (``MSG_DONTWAIT``): a call that returns at
    once need not let other threads run, and one that could block must not
    hold the lock. None where libc or ``MSG_DONTWAIT`` is not to be had.
    """

    def __init__(self) -> None:
        libc = ctypes.PyDLL(None, use_errno=True)  # PyDLL: the lock stays held
        self.recvfrom = libc.recvfrom
        self.recvfrom.restype = ctypes.c_ssize_t
        self.recvfrom.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_void_p,
                                  ctypes.POINTER(ctypes.c_uint32)]
        self.sendto = libc.sendto
        self.sendto.restype = ctypes.c_ssize_t
        self.sendto.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_char_p,
                                ctypes.c_uint32]
        self.flags = socket.MSG_DONTWAIT


def _held_lock_calls() -> _HeldLockCalls | None:
    try:
        return _HeldLockCalls()
    except (AttributeError, OSError):
        return None


def _sockaddr_in(host: str, port: int) -> bytes:
    """A ``struct sockaddr_in`` (16 bytes: family in host order, port and address in network order)."""
    return int(socket.AF_INET).to_bytes(2, sys.byteorder) + port.to_bytes(2, "big") + socket.inet_aton(host) + bytes(8)


def _loopback_sender_socket() -> socket.socket:
    """A UDP socket that sends to multicast groups on the loopback interface with TTL 0, from its own port."""
    loopback = socket.inet_aton("127.0.0.1")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        sock.bind(("127.0.0.1", 0))
    except OSError:
        sock.close()
        raise
    return sock


def _open_loopback_multicast(channel: str) -> can.BusABC:
    import can
    import msgpack
    from can.interfaces.udp_multicast.utils import is_msgpack_installed, pack_message

    is_msgpack_installed()
    group, port = _multicast_address(channel)
    sock = _loopback_multicast_socket(group, port)
    try:
        sender = _loopback_sender_socket()
    except OSError:
        sock.close()
        raise
    unpackb = msgpack.unpackb
    calls = _held_lock_calls() if sys.platform.startswith("linux") else None

    class LoopbackMulticastBus(can.BusABC):  # type: ignore[misc]
        """python-can's udp_multicast frames (msgpack) on loopback, without the echo of its own frames."""

        def __init__(self) -> None:
            self._sock = sock
            self._sender = sender
            # Datagrams from this address are our own frames, looped back.
            self._own_address = sender.getsockname()
            self._destination = (group, port)
            # For the calls made without releasing the interpreter lock.
            self._calls = calls
            self._own_sockaddr = _sockaddr_in(*self._own_address)[:8]
            self._destination_sockaddr = _sockaddr_in(group, port)
            self._buffer = ctypes.create_string_buffer(65536)
            self._source = ctypes.create_string_buffer(16)
            self._source_length = ctypes.c_uint32(16)
            super().__init__(channel=f"{group}:{port}")
            self.channel_info = f"udp_multicast {group}:{port} on loopback"

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            data = pack_message(msg)
            calls = self._calls
            if calls is None:
                try:
                    self._sender.sendto(data, self._destination)
                except OSError as exc:
                    raise can.CanOperationError(f"udp_multicast send failed: {exc}") from None
                return
            if calls.sendto(self._sender.fileno(), data, len(data), calls.flags, self._destination_sockaddr, 16) < 0:
                err = ctypes.get_errno()
                raise can.CanOperationError(f"udp_multicast send failed: {os.strerror(err)}")

        def _recv_now(self) -> tuple[bytes, bytes] | None:
            """One pending datagram and its source (family, port, address: 8 bytes), without waiting; None if none."""
            calls = self._calls
            assert calls is not None
            self._source_length.value = 16
            n = calls.recvfrom(self._sock.fileno(), self._buffer, 65536, calls.flags, self._source,
                               ctypes.byref(self._source_length))
            if n < 0:
                err = ctypes.get_errno()
                if err in (errno.EAGAIN, errno.EWOULDBLOCK):
                    return None
                raise can.CanOperationError(f"udp_multicast receive failed: {os.strerror(err)}")
            return ctypes.string_at(self._buffer, n), self._source.raw[:8]

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            if timeout == 0.0 and self._calls is not None:
                while True:
                    got = self._recv_now()
                    if got is None:
                        return None, False
                    if got[1] != self._own_sockaddr:
                        return self._unpack(got[0]), False
            end = None if timeout is None else time.monotonic() + timeout
            recvfrom, own = self._sock.recvfrom, self._own_address
            while True:
                try:
                    data, source = recvfrom(65536)
                except BlockingIOError:
                    remaining = None if end is None else end - time.monotonic()
                    if remaining is not None and remaining <= 0.0:
                        return None, False
                    select.select([self._sock], [], [], remaining)
                    continue
                except OSError as exc:
                    raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from None
                if source == own:
                    continue  # the echo of our own frame: read on
                return self._unpack(data), False

        def _unpack(self, data: bytes) -> can.Message:
            try:
                # python-can's unpack_message, without its copy of the dict.
                fields = unpackb(data, raw=False)
                fields["timestamp"] = time.time()
                return can.Message(check=True, **fields)
            except Exception as exc:  # noqa: BLE001 — a stray datagram on the group is a bus error
                raise can.CanOperationError(f"could not unpack a udp_multicast frame: {exc}") from None

        def fileno(self) -> int:
            return self._sock.fileno()

        def shutdown(self) -> None:
            if not self._is_shutdown:
                self._sock.close()
                self._sender.close()
            super().shutdown()

    return LoopbackMulticastBus()


@functools.cache
def _lean_virtual_bus() -> type:
    """The ``LeanVirtualBus`` class (python-can is imported on first use; the class is made once)."""
    import queue as _queue

    import can
    from can.interfaces.virtual import VirtualBus

    Message = can.Message

    class LeanVirtualBus(VirtualBus):  # type: ignore[misc]
        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self._check_if_open()
            timestamp = msg.timestamp if self.preserve_timestamps else time.time()
            own, channel_id, all_sent = self.queue, self.channel_id, True
            for bus_queue in self.channel:
                if bus_queue is own and not self.receive_own_messages:
                    continue
                copy = Message(timestamp=timestamp, arbitration_id=msg.arbitration_id,
                               is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                               is_error_frame=msg.is_error_frame, channel=channel_id, dlc=msg.dlc,
                               data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=bus_queue is not own,
                               bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator)
                try:
                    bus_queue.put(copy, block=True, timeout=timeout)
                except _queue.Full:
                    all_sent = False
            if not all_sent:
                raise can.CanOperationError("Could not send message to one or more recipients")

        def recv(self, timeout: float | None = None) -> can.Message | None:
            if timeout == 0 and self._filters is None:
                self._check_if_open()
                try:
                    return self.queue.get_nowait()
                except _queue.Empty:
                    return None
            return super().recv(timeout)

    return LeanVirtualBus


def _open_virtual(channel: str, **kwargs: Any) -> can.BusABC:
    """python-can's ``virtual`` bus, sending without ``deepcopy`` and draining without its checks.

    The same channels as python-can's own (any ``can.Bus(interface="virtual")``
    on the channel hears it and is heard). Its ``send`` deep-copies every
    frame for every listener; here each listener gets a fresh ``can.Message``
    with its own payload, as a real receiver would (measured: a third of a
    simulated control cycle went to the copies). ``recv(timeout=0)`` without
    filters (the control cycle's drain, the emulator's tick) takes the queued
    frame directly.
    """
    return _lean_virtual_bus()(channel=channel, **kwargs)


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
        if interface == "virtual":
            return _open_virtual(channel, **kwargs)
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
