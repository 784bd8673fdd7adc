"""``crhil sim``: run the drive emulator as its own process, in real time.

Between processes on this machine: ``crhil sim --interface udp_multicast
--channel 239.74.163.2 --plan PLAN.mcap`` in one terminal, ``crhil execute
PLAN.mcap --interface udp_multicast --channel 239.74.163.2`` in another.
On a lab PC with vcan: ``--interface socketcan --channel vcan0``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from crhil.commands import float_in
from crhil.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from firmware_interface.bus import add_bus_arguments

    p = sub.add_parser(
        "sim",
        help="run the motor-driver emulator (simulated rig) until Ctrl-C",
        description=(
            "Run the emulator of the four tendon drives and the elongation stage, with the true "
            "robot's statics, on a CAN bus in real time until SIGINT, SIGTERM or SIGHUP. Use a bus other "
            "processes can reach: --interface udp_multicast --channel GROUP[:PORT] on this machine, or "
            "--interface socketcan --channel vcan0 (the 'virtual' interface only connects buses inside one process"
            "). With --plan the robot starts where the plan starts (its "
            "tensions, length and branch) in the plan's world. Prints one line starting 'crhil sim: ready' "
            "on stderr once the drives run."
        ),
    )
    add_bus_arguments(p, description=(
        "Exactly the bus given, never python-can's configuration (an emulator on the lab's can0 would answer "
        "for the real drives). Default: udp_multicast on 239.74.163.2:43113, this machine only."))
    p.add_argument("--plan", metavar="PLAN.mcap",
                   help="set the robot up at this plan's start, in its world (default: straight, free space)")
    p.add_argument("--world", metavar="PROBLEM.toml",
                   help="problem whose world (and, without --plan, robot) the rig has (default: the plan's)")
    p.add_argument("--rig", metavar="RIG.toml",
                   help="rig parameters that differ from nominal ([rig] table; [faults] fire on this clock)")
    p.add_argument("--rate", type=float_in(10.0, 1000.0, unit="Hz"), default=None, metavar="HZ",
                   help="feedback rate [Hz] in [10, 1000] (default: with --plan crhil execute's control rate, else the rig's feedback_rate_hz)")
    p.add_argument("--duration", type=float_in(0.0, 1e6, low_open=True, unit="s"), default=None, metavar="S",
                   help="stop after S seconds, in (0, 1e6], instead of waiting for Ctrl-C")
    p.add_argument("--control-port", type=int, default=None, metavar="PORT",
                   help="serve the simulated rig's control channel (faults, ground truth) on 127.0.0.1:PORT "
                        "(0: any free port); the port and the token every request must carry are printed on "
                        "the ready line")
    # Used by `crhil execute --sim`, which spawns this command: the rig it resolved and the control
    # channel's token, through stdin, and "stop with me".
    p.add_argument("--setup-stdin", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--stop-on-stdin-close", action="store_true", help=argparse.SUPPRESS)
    # ... and, when that run is real time, the SCHED_FIFO priority below its cycle's.
    p.add_argument("--fifo-priority", type=int, default=None, help=argparse.SUPPRESS)
    p.set_defaults(handler=run)


def _resolve_rig(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    """(rig, lambda_guess) from --setup-stdin (which also sets ``args.control_token``), or --plan/--world/--rig/--rate."""
    import numpy as np

    from crhil.config import load_problem
    from firmware_interface.rig import load_rig, rig_from_dict
    from firmware_interface.simrig import read_setup, rig_at_start

    if args.setup_stdin:
        if args.plan or args.world or args.rig or args.rate is not None:
            raise ConfigError("--setup-stdin already holds the rig: drop --plan, --world, --rig and --rate")
        rig, guess, token = read_setup(sys.stdin.buffer)
        args.control_token = token
        return rig, guess
    problem = load_problem(args.world) if args.world else None
    if args.plan:
        from crhil.execution.executor import ExecutionSettings
        from crhil.execution.plan_view import ExecutionPlan

        plan = ExecutionPlan.from_plan_file(args.plan)
        world = problem.world if problem is not None else plan.world
        rig = load_rig(args.rig, robot=plan.robot, world=world) if args.rig else None
        rate = args.rate if args.rate is not None else ExecutionSettings().rate_hz
        rig = rig_at_start(rig, robot=plan.robot, world=world, start_tau=np.asarray(plan.taus[0]),
                           feedback_rate_hz=rate)
        return rig, np.asarray(plan.lams[0], dtype=float)
    robot, free_world, guess = None, None, None
    if problem is not None:
        robot, free_world = problem.robot, problem.world
        if problem.start is not None and problem.start.lambda_guess is not None:
            guess = np.array(problem.start.lambda_guess)
    rig = load_rig(args.rig, robot=robot, world=free_world) if args.rig else \
        rig_from_dict({}, "<nominal rig>", robot=robot, world=free_world)
    if args.rate is not None:
        from dataclasses import replace

        rig = replace(rig, feedback_rate_hz=float(args.rate))
    return rig, guess


def _sim_bus(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    """The emulator's bus: what the flags say, udp_multicast on python-can's group by default."""
    import can

    from firmware_interface.bus import DEFAULT_BITRATE, DEFAULT_MULTICAST_CHANNEL, BusChoice

    interface = args.interface or "udp_multicast"
    if interface not in can.VALID_INTERFACES:
        raise ConfigError(f"--interface {interface!r} is not a python-can interface "
                          f"(known: {', '.join(sorted(can.VALID_INTERFACES))})")
    channel = args.channel
    if channel is None:
        defaults = {"udp_multicast": DEFAULT_MULTICAST_CHANNEL, "virtual": "crhil"}
        if interface not in defaults:
            raise ConfigError(f"--interface {interface} needs --channel (e.g. vcan0)")
        channel = defaults[interface]
    flags = [f for f, v in (("--interface", args.interface), ("--channel", args.channel)) if v is not None]
    return BusChoice(interface, channel, args.bitrate if args.bitrate is not None else DEFAULT_BITRATE,
                     ", ".join(flags) if flags else "crhil sim's default")


def _stop_when_stdin_closes(stop: threading.Event) -> None:
    def watch() -> None:
        try:
            while sys.stdin.buffer.read(4096):
                pass
        except (OSError, ValueError):
            pass
        stop.set()

    threading.Thread(target=watch, name="crhil-sim-parent", daemon=True).start()


def run(args: argparse.Namespace) -> int:
    from crhil.io_paths import check_input_file
    from firmware_interface.bus import open_bus
    from firmware_interface.simrig import READY_PREFIX, serve_emulator

    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be positive, got {args.duration}")
    if args.control_port is not None and not 0 <= args.control_port <= 65535:
        raise ConfigError(f"--control-port must be in [0, 65535], got {args.control_port}")
    for flag in ("plan", "world", "rig"):
        if getattr(args, flag):
            check_input_file(getattr(args, flag), f"--{flag}")
    if args.fifo_priority is not None and not 1 <= args.fifo_priority <= 99:
        raise ConfigError(f"--fifo-priority must be in [1, 99], got {args.fifo_priority}")
    choice = _sim_bus(args)
    rig, guess = _resolve_rig(args)
    if args.fifo_priority is not None:
        from crhil.execution.realtime import set_process_fifo_priority

        # Before any thread starts: they all inherit it.
        sys.stderr.write(f"crhil sim: {set_process_fifo_priority(args.fifo_priority)}\n")

    stop = threading.Event()
    # SIGINT, SIGTERM and SIGHUP (a closed terminal) all stop the emulator
    # cleanly; it drives no motors, so it exits 0 with its counters printed.
    stop_signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in stop_signals}
    if args.stop_on_stdin_close:
        _stop_when_stdin_closes(stop)

    def ready(_emulator, server) -> None:  # type: ignore[no-untyped-def]
        control = ""
        if server is not None:
            # A spawning host already holds the token; an operator's terminal is shown it.
            token = "" if args.setup_stdin else f" token {server.token}"
            control = f"; control 127.0.0.1:{server.port}{token}"
        sys.stderr.write(
            f"{READY_PREFIX}: emulating 5 drives on {choice.describe()}, "
            f"{len(rig.world.obstacles)} obstacles, watchdog {rig.watchdog_timeout_s * 1e3:.0f} ms, "
            f"feedback {rig.feedback_rate_hz:g} Hz; Ctrl-C stops{control}\n")
        sys.stderr.flush()

    try:
        bus = open_bus(choice.interface, choice.channel, choice.bitrate)
        try:
            emulator = serve_emulator(bus, rig, lambda_guess=guess, stop=stop, control_port=args.control_port,
                                      control_token=getattr(args, "control_token", None),
                                      duration_s=args.duration, on_ready=ready)
        finally:
            bus.shutdown()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    c = emulator.counters
    events = emulator.plant_events
    sys.stderr.write(
        f"crhil sim: stopped; frames received {c.frames_received}, sent {c.frames_sent}, "
        f"unknown {c.unknown_frames}, malformed {c.malformed_frames}, snap-throughs "
        f"{sum(e.kind == 'snap' for e in events)}\n")
    return 0
