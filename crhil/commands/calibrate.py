"""``crhil calibrate``: run calibration routines on the rig (or a simulated one) and write the file.

``crhil calibrate all --sim --rig RIG.toml --fast`` calibrates an emulated
rig whose true parameters RIG.toml gives; without ``--sim`` the routines
drive the rig on ``--interface/--channel`` and ask the operator, on this
terminal, for the reference loads. The calibration file is written only
when every routine succeeded.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from crhil.commands import float_in, refuse_bus_options_with_sim
from crhil.errors import ConfigError, CrhilError

ROUTINE_NAMES = ("tare", "gain", "slack", "spool", "homing", "stiffness")  # calibration.file.ROUTINE_ORDER


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from firmware_interface.bus import add_bus_arguments

    p = sub.add_parser(
        "calibrate",
        help="calibrate the rig's load cells, encoders, stage and backbone stiffness",
        description=(
            "Run calibration routines through the drives' CAN interface and write a calibration file "
            "for crhil execute --calibration. Routines: tare (load-cell offsets), gain (load-cell gains "
            "against a reference mass), slack (tendon slack take-up), spool (encoder scale / spool "
            "radius), homing (elongation home offset), stiffness (backbone EI); 'all' runs them in that "
            "order. The robot must be in free space. See calibration/README.md."
        ),
    )
    p.add_argument("routine", metavar="ROUTINE", help=f"all or one of: {', '.join(ROUTINE_NAMES)}")
    p.add_argument("--sim", action="store_true", help="calibrate an emulated rig in-process instead of the bus")
    p.add_argument("--rig", metavar="RIG.toml", help="with --sim: the emulated rig's true parameters ([rig] table)")
    p.add_argument("--fast", action="store_true",
                   help="with --sim: run on a simulated clock as fast as possible (default: real time)")
    p.add_argument("--world", metavar="PROBLEM.toml",
                   help="problem whose robot is the nominal robot to calibrate (default: the paper's) and whose "
                        "obstacles the sweeps must avoid (with --sim the emulated rig has them too)")
    p.add_argument("--calibration", metavar="FILE",
                   help="start from this calibration (the routines run replace their entries)")
    p.add_argument("-o", "--output", default="calibration.toml", metavar="FILE",
                   help="calibration file to write (default calibration.toml)")
    p.add_argument("--spool-radius", type=float_in(0.0, 0.1, low_open=True, unit="m"), default=None, metavar="M",
                   help="spool radius the drives' firmware is configured with [m], in (0, 0.1] (default 0.005; "
                        "with --sim the rig's nominal_spool_radius_m)")
    p.add_argument("--reference-mass", type=float_in(0.0, 100.0, low_open=True, unit="kg"), default=None,
                   metavar="KG", help="reference mass for the gain routine [kg], in (0, 100] (default 2)")
    p.add_argument("--fit-tendon-offset", action="store_true",
                   help="stiffness: also fit the tendon offset (poorly conditioned in free space)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    add_bus_arguments(p)
    p.set_defaults(handler=run)


def _ask_on_terminal(prompt: str) -> str:
    sys.stderr.write(f"crhil calibrate: {prompt} ")
    sys.stderr.flush()
    line = sys.stdin.readline()
    if not line:
        raise CrhilError(f"no operator: stdin closed while waiting for: {prompt}")
    return line


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from calibration.file import Calibration, load_calibration, write_calibration
    from calibration.routines import CalibrationSettings
    from calibration.runner import resolve_routines, run_calibration
    from crhil.commands import print_json
    from crhil.config import load_problem
    from crhil.io_paths import check_output
    from crhil.model import RobotParameters, World
    from firmware_interface import rig_from_dict
    from firmware_interface.rig import load_rig

    routines = resolve_routines(args.routine)
    if not args.sim and (args.rig or args.fast):
        raise ConfigError("--rig and --fast need --sim")
    refuse_bus_options_with_sim(args)
    check_output(args.output, "-o", [args.calibration, args.rig, args.world])
    for name, high, unit in (("spool_radius", 0.1, "m"), ("reference_mass", 100.0, "kg")):
        value = getattr(args, name)
        if value is not None and not (np.isfinite(value) and 0 < value <= high):
            raise ConfigError(f"--{name.replace('_', '-')} must be positive and at most {high:g} {unit}, got {value}")
    robot, world = RobotParameters(), World()
    if args.world:
        problem = load_problem(args.world)
        robot, world = problem.robot, problem.world
    rig = None
    if args.sim:
        rig = load_rig(args.rig, robot=robot, world=world) if args.rig else rig_from_dict(
            {}, "<nominal rig>", robot=robot, world=world)
    if args.calibration:
        base = load_calibration(args.calibration, robot)
    else:
        radius = args.spool_radius or (rig.nominal_spool_radius_m if rig is not None else None)
        base = Calibration.nominal(robot, **({} if radius is None else {"nominal_spool_radius_m": radius}))
    settings = CalibrationSettings(
        fit_tendon_offset=args.fit_tendon_offset,
        **({} if args.reference_mass is None else {"reference_mass_kg": args.reference_mass}))

    from crhil.execution.session import SignalStop, raise_on_signals

    wall_start = time.perf_counter()
    try:
        # SIGTERM and SIGHUP stop the rig as Ctrl-C does (the runner's safe stop).
        with raise_on_signals():
            if rig is not None:
                from calibration.simulated import SimulatedCalibrationRig

                with SimulatedCalibrationRig(rig, robot, fast=args.fast) as sim:
                    outcome = run_calibration(sim.driver, sim.clock, routines, operator=sim.operator, base=base,
                                              settings=settings, world=world)
            else:
                from crhil.clock import WallClock
                from firmware_interface import HostDriver, PromptOperator, bus_from_args

                bus = bus_from_args(args)
                try:
                    wall = WallClock()
                    with HostDriver(bus, robot, wall) as driver:
                        outcome = run_calibration(driver, wall, routines, operator=PromptOperator(_ask_on_terminal),
                                                  base=base, settings=settings, world=world)
                finally:
                    bus.shutdown()
    except SignalStop as exc:
        sys.stderr.write(f"crhil: calibration stopped by {exc.name} after the rig's safe stop; "
                         "no calibration written\n")
        return exc.exit_code
    wall_s = time.perf_counter() - wall_start
    path = write_calibration(outcome.calibration, args.output, flag="-o")

    cal = outcome.calibration
    if args.json:
        out: dict[str, Any] = {
            "output": str(path),
            "routines": list(outcome.routines),
            "simulated": bool(args.sim),
            "clock": "simulated" if args.sim and args.fast else "wall",
            "clock_s": outcome.clock_s,
            "routine_clock_s": outcome.routine_clock_s,
            "wall_s": wall_s,
            "results": {name: dict(cal.records[name].values) for name in outcome.routines},
        }
        print_json(out)
        return 0
    for name in outcome.routines:
        print(f"{name:9s} {_summary(name, cal)}")  # noqa: T201
    clock_name = "simulated" if args.sim and args.fast else "rig clock"
    print(f"took {outcome.clock_s:.1f} s ({clock_name}), {wall_s:.1f} s wall; wrote {path}")  # noqa: T201
    return 0


def _fmt(values: Any, scale: float = 1.0, digits: int = 3) -> str:
    return "[" + ", ".join(f"{v * scale:.{digits}f}" for v in values) + "]"


def _summary(name: str, cal: Any) -> str:
    v = cal.records[name].values
    if name == "tare":
        return f"load-cell offsets {_fmt(v['offset_n'])} N (+- {max(v['offset_std_n']):.3f} N)"
    if name == "gain":
        return f"load-cell gains {_fmt(v['gain'], digits=4)} (+- {max(v['gain_std']):.4f})"
    if name == "slack":
        return (f"slack {_fmt(cal.tendon_slack_m, 1e3)} mm, taken up at {_fmt(v['take_up_tension_n'], digits=2)} N "
                f"(rms {max(v['residual_rms_m']) * 1e6:.1f} um)")
    if name == "spool":
        return (f"spool radii {_fmt(v['spool_radius_m'], 1e3, 4)} mm (+- {max(v['spool_radius_std_m']) * 1e6:.2f} um, "
                f"rms {max(v['residual_rms_m']) * 1e6:.1f} um)")
    if name == "homing":
        return (f"stage home offset {v['offset_m'] * 1e6:.1f} um (+- {v['offset_std_m'] * 1e6:.1f} um, "
                f"rms {v['residual_rms_m'] * 1e6:.1f} um)")
    text = (f"EI {v['bending_stiffness_n_m2']:.5f} N m^2 = {v['bending_stiffness_n_m2'] / v['nominal_bending_stiffness_n_m2']:.4f} x "
            f"nominal (+- {v['bending_stiffness_std_n_m2'] / v['bending_stiffness_n_m2'] * 100:.3f} %, "
            f"rms {v['residual_rms_m'] * 1e6:.1f} um)")
    if "tendon_offset_m" in v:
        text += (f"; tendon offset {v['tendon_offset_m'] * 1e3:.3f} mm (+- {v['tendon_offset_std_m'] * 1e3:.3f} mm, "
                 f"correlation with EI {v['correlation']:.4f})")
    return text
