"""``crhil sim``: run the drive emulator as its own process, in real time.

For a lab's vcan setup: ``crhil sim --interface socketcan --channel vcan0``
in one terminal, the host commands on the same channel in another.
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
            "robot's statics, on a CAN bus in real time until SIGINT, SIGTERM or SIGHUP. Use a bus other processes "
            "can reach, e.g. --interface socketcan --channel vcan0. The default 'virtual' "
            "interface only connects buses inside one process, so with it the emulator is only "
            "useful in-process (tests use firmware_interface.Emulator directly)."
        ),
    )
    add_bus_arguments(p)
    p.add_argument("--world", metavar="PROBLEM.toml",
                   help="problem whose robot and obstacles the simulated rig has (default: free space)")
    p.add_argument("--rig", metavar="RIG.toml", help="rig parameters that differ from nominal ([rig] table)")
    p.add_argument("--duration", type=float_in(0.0, 1e6, low_open=True, unit="s"), default=None, metavar="S",
                   help="stop after S seconds, in (0, 1e6], instead of waiting for Ctrl-C")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from crhil.clock import WallClock
    from crhil.config import load_problem
    from firmware_interface import Emulator, bus_from_args, load_rig, rig_from_dict

    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be positive, got {args.duration}")
    robot = world = guess = None
    if args.world:
        problem = load_problem(args.world)
        robot, world = problem.robot, problem.world
        if problem.start is not None and problem.start.lambda_guess is not None:
            guess = np.array(problem.start.lambda_guess)
    if args.rig:
        rig = load_rig(args.rig, robot=robot, world=world)
    else:
        rig = rig_from_dict({}, "<nominal rig>", robot=robot, world=world)

    stop = threading.Event()
    # SIGINT, SIGTERM and SIGHUP (a closed terminal) all stop the emulator
    # cleanly; it drives no motors, so it exits 0 with its counters printed.
    stop_signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in stop_signals}
    bus = bus_from_args(args)
    try:
        with Emulator(bus, WallClock(), rig, lambda_guess=guess) as emulator:
            sys.stderr.write(
                f"crhil sim: emulating 5 drives on {args.interface}:{args.channel} "
                f"({len(rig.world.obstacles)} obstacles, watchdog {rig.watchdog_timeout_s * 1e3:.0f} ms, "
                f"feedback {rig.feedback_rate_hz:g} Hz); Ctrl-C stops\n")
            sys.stderr.flush()
            stop.wait(args.duration)
            c = emulator.counters
            events = emulator.plant_events
    finally:
        bus.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    sys.stderr.write(
        f"crhil sim: stopped; frames received {c.frames_received}, sent {c.frames_sent}, "
        f"unknown {c.unknown_frames}, malformed {c.malformed_frames}, snap-throughs "
        f"{sum(e.kind == 'snap' for e in events)}\n")
    return 0
