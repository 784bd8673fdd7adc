"""``crhil execute PLAN.mcap``: run a plan on the rig (or the emulated rig with ``--sim``)."""

from __future__ import annotations

import argparse
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from crhil.commands import print_json
from crhil.errors import ConfigError

EXIT_CODES_HELP = (
    "exit codes: 0 completed (final tip within the goal tolerance, every drive confirmed disabled); 1 internal "
    "error; 2 bad input (plan, config, calibration); 3 driver fault, silent node, non-finite feedback, "
    "following error, a foreign frame on the bus, a failed ramp-down or a drive not confirmed disabled; "
    "4 limit breach; 5 measured "
    "state does not match the plan's start; 6 replanning failed; 7 plan executed but the goal missed; "
    "129 SIGHUP, 130 SIGINT, 143 SIGTERM. Every end after enabling ramps to zero tension, disables the "
    "drives and closes the log"
)


def add_execute_arguments(p: argparse.ArgumentParser) -> None:
    from firmware_interface.bus import add_bus_arguments

    p.add_argument("--sim", action="store_true",
                   help="run against the drive emulator: in its own process (crhil sim) on a private udp_multicast "
                        "group in real time; with --fast in this process on a simulated clock")
    p.add_argument("--world", metavar="PROBLEM.toml", help="--sim: the true world (default: the plan's)")
    p.add_argument("--rig", metavar="RIG.toml", help="--sim: true rig parameters (see firmware_interface/README.md)")
    p.add_argument("--fast", action="store_true", help="--sim: simulated clock, as fast as the machine allows")
    add_bus_arguments(p)
    p.add_argument("--robot", metavar="ROBOT.toml", help="the configured robot ([robot] table; default: the paper's)")
    p.add_argument("--calibration", metavar="FILE", help="apply a calibration file (crhil calibrate)")
    p.add_argument("--log", metavar="RUN.mcap", help="run log (default: next to the plan)")
    p.add_argument("--cpu", type=int, default=None, metavar="N",
                   help="pin the control cycle to CPU N (real clock only; real-time scheduling and locked "
                        "memory are used wherever permitted)")
    p.add_argument("--rate", type=float, default=None,
                   help="control rate [Hz] in [10, 1000] (default 500)")
    p.add_argument("--no-estimator", action="store_true", help="run without the EKF and chart monitor")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="stream the run to Foxglove over WebSocket on 127.0.0.1:PORT (default 8765; 0: any free "
                        "port); layout: crhil/records/crhil-layout.json")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("execute", help="execute a plan on the rig or the simulated rig",
                       description="Execute PLAN.mcap. " + EXIT_CODES_HELP)
    p.add_argument("plan", help="plan file written by crhil plan")
    add_execute_arguments(p)
    p.set_defaults(handler=run)


def _progress(phase: str, fraction: float, text: str) -> None:
    bar = "#" * int(fraction * 20)
    line = f"{phase:>9} [{bar:<20}] {fraction * 100:5.1f}%  {text}"
    if sys.stderr.isatty():
        sys.stderr.write("\r" + line + ("\n" if fraction >= 1.0 else ""))
    else:
        sys.stderr.write(line + "\n")
    sys.stderr.flush()


def options_from_args(args: argparse.Namespace, plan: Any) -> tuple[Any, Any]:
    """(robot, SessionOptions) from the parsed arguments."""
    from dataclasses import replace

    from crhil.config import load_problem, read_toml, robot_from_table
    from crhil.execution.executor import ExecutionSettings
    from crhil.execution.session import SessionOptions

    if (args.world or args.rig or args.fast) and not args.sim:
        raise ConfigError("--world, --rig and --fast need --sim")
    if args.cpu is not None:
        from crhil.execution.realtime import check_cpu

        if args.fast:
            raise ConfigError("--cpu needs the real clock: not with --fast")
        check_cpu(args.cpu)
    following = tip_tracker = None
    if args.robot:
        from crhil.execution.following import following_from_table

        data = read_toml(args.robot)
        unknown = [k for k in data if k not in ("robot", "following_error", "tip_tracker")]
        if unknown:
            raise ConfigError(f"{args.robot}: {unknown[0]} is not a known key (a robot file has a [robot] table "
                              "and optional [following_error] and [tip_tracker] tables)")
        robot = robot_from_table(data.get("robot", {}), args.robot)
        if "following_error" in data:
            following = following_from_table(data["following_error"], args.robot)
        if "tip_tracker" in data:
            from crhil.estimation.sensors import tip_tracker_from_table

            tip_tracker = tip_tracker_from_table(data["tip_tracker"], args.robot)
    else:
        from crhil.model import RobotParameters

        robot = RobotParameters()
    world = load_problem(args.world).world if args.world else None
    rig = None
    if args.rig:
        from firmware_interface.rig import load_rig

        rig = load_rig(args.rig, robot=plan.robot, world=plan.world)
    calibration = None
    if args.calibration:
        from calibration import load_calibration

        calibration = load_calibration(args.calibration, robot)
    settings = ExecutionSettings()
    if following is not None:
        settings = replace(settings, following_tension_window_n=following.tension_window_n,
                           following_length_window_m=following.length_window_m,
                           following_time_s=following.time_s)
    if args.rate is not None:
        if not 10.0 <= args.rate <= 1000.0:
            raise ConfigError(f"--rate must lie in [10, 1000] Hz, got {args.rate:g}")
        settings = replace(settings, rate_hz=args.rate)
    bus: dict[str, Any] = {}
    if not args.sim:
        from firmware_interface.bus import bus_choice_from_args

        choice = bus_choice_from_args(args)
        bus = dict(interface=choice.interface, channel=choice.channel, bitrate=choice.bitrate,
                   bus_source=choice.source)
        # One line: which bus the operator's command drives, and why that one.
        sys.stderr.write(f"crhil execute: CAN bus {choice.describe()}\n")
        sys.stderr.flush()
    options = SessionOptions(
        sim=args.sim, fast=args.fast, world=world, rig=rig, **bus, log_path=Path(args.log) if args.log else None,
        calibration=calibration, estimator=not args.no_estimator, chart_monitor=not args.no_estimator,
        settings=settings, cpu=args.cpu, tip_tracker=tip_tracker,
    )
    return robot, options


def check_execute_paths(plan_path: Path, args: argparse.Namespace) -> None:
    """Refuse bad paths and bus options before anything runs (the run log may not overwrite an input)."""
    from crhil.commands import refuse_bus_options_with_sim
    from crhil.io_paths import check_input_file, check_output

    refuse_bus_options_with_sim(args)
    check_input_file(plan_path, "plan file")
    if args.log:
        check_output(args.log, "--log", [plan_path, args.world, args.rig, args.robot, args.calibration],
                     make_parents=True)


def execute_plan_file(plan_path: Path, args: argparse.Namespace) -> int:
    from crhil.execution.plan_view import ExecutionPlan
    from crhil.execution.session import run_session

    check_execute_paths(plan_path, args)
    plan = ExecutionPlan.from_plan_file(plan_path)
    robot, options = options_from_args(args, plan)
    with ExitStack() as stack:
        sinks: tuple[Any, ...] = ()
        if args.live is not None:
            from crhil.records.live import LiveView

            live = stack.enter_context(LiveView(plan, port=args.live))
            sys.stderr.write(f"live view: {live.url} (Foxglove: open connection; layout {live.layout_path})\n")
            sys.stderr.flush()
            sinks = (live,)
        summary, _ = run_session(plan, robot, options, plan_path=plan_path,
                                 progress=None if args.json else _progress, sinks=sinks)
    if args.json:
        print_json(summary.as_json())
    else:
        s = summary
        tip = "unknown" if s.final_tip_error_mm is None else f"{s.final_tip_error_mm:.3f} mm ({s.final_tip_error_source})"
        verdict = "completed" if s.completed else "GOAL MISSED" if s.reason.value == "goal_missed" else "STOPPED"
        print(f"{verdict}: {s.message}")  # noqa: T201
        if s.final_tip_error_estimated_mm is None or s.final_tip_error_estimated_sigma_mm is None:
            estimated = "none (no estimator)" if args.no_estimator else "none"
        else:
            verdict_e = "within" if s.completed_by_estimate else "NOT within"
            estimated = (f"{s.final_tip_error_estimated_mm:.3f} mm +- {s.final_tip_error_estimated_sigma_mm:.3f} mm "
                         f"(1 sigma; {verdict_e} the tolerance at 3 sigma)")
        print(f"  final tip error {tip}; estimated {estimated}")  # noqa: T201
        print(f"  {s.duration_s:.2f} s, {s.cycles} cycles, "  # noqa: T201
              f"{s.overruns} overruns, cycle p99 {s.loop.get('cycle_us_p99', 0):.0f} us")
        print(f"  max tension {s.max_tension_n:.2f} N, limit violations {s.limit_violations}, "  # noqa: T201
              f"replans {s.replans}")
        print(f"  frames sent {s.frames_sent}, received {s.frames_received}, logged {s.frames_logged}; "  # noqa: T201
              f"log {s.log_path}")
    if not summary.completed:
        sys.stderr.write(f"crhil: {summary.reason.value}: {summary.message}\n")
    return summary.exit_code


def run(args: argparse.Namespace) -> int:
    return execute_plan_file(Path(args.plan), args)
