"""Running routines in order, with one safe stop for any failure.

``run_calibration`` is what ``crhil calibrate`` calls: it starts a
``RigSession``, runs the routines (each one using what the earlier ones
found), brings the rig to rest, and returns the new ``Calibration``. It
writes nothing: the caller writes the file only when every routine
succeeded, so a failure never leaves a partial calibration behind.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

from calibration.file import ROUTINE_ORDER, Calibration
from calibration.routines import ROUTINES, CalibrationSettings, planned_poses
from calibration.session import DEFAULT_RATE_HZ, RigSession
from crhil.clock import Clock
from crhil.errors import ConfigError, CrhilError
from crhil.model import World
from firmware_interface.driver import HostDriver
from firmware_interface.operator import Operator

log = logging.getLogger(__name__)


class CalibrationError(CrhilError):
    """A routine failed; the rig was brought to rest. Keeps the exit code of its cause."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass(frozen=True, slots=True)
class CalibrationRun:
    """The outcome of ``run_calibration``.

    Attributes
    ----------
    calibration
        The base calibration with the new routines' records.
    routines
        Routines run, in order.
    clock_s
        Time the run took on the rig's clock (simulated time on a simulated rig) [s].
    routine_clock_s
        Per routine, its share of ``clock_s``.
    """

    calibration: Calibration
    routines: tuple[str, ...]
    clock_s: float
    routine_clock_s: dict[str, float]


def resolve_routines(name: str) -> tuple[str, ...]:
    """``all`` or one routine name -> the routines to run."""
    if name == "all":
        return ROUTINE_ORDER
    if name not in ROUTINES:
        raise ConfigError(f"unknown calibration routine {name!r} (known: all, {', '.join(ROUTINE_ORDER)})")
    return (name,)


def run_calibration(driver: HostDriver, clock: Clock, routines: Sequence[str], *, operator: Operator,
                    base: Calibration, settings: CalibrationSettings | None = None,
                    world: World | None = None, rate_hz: float = DEFAULT_RATE_HZ) -> CalibrationRun:
    """Run ``routines`` on the rig behind ``driver`` and return the extended calibration.

    Parameters
    ----------
    driver, clock
        The rig. ``driver.robot`` must be the robot ``base`` was made for.
    routines
        Names from ``ROUTINE_ORDER``; run in the order given.
    operator
        Performs the physical steps (the reference load).
    base
        Calibration to start from (``Calibration.nominal(robot)`` for none).
    settings
        Sweep design (default ``CalibrationSettings()``).
    world
        Obstacles known to be around the robot: the sweeps are checked to
        stay out of their fields before anything moves (default free space).
    rate_hz
        Host control rate.

    Raises
    ------
    CalibrationError
        A routine failed (drive fault, silent drive, limit, fit); the
        message names the routine and the cause and says how the rig was
        stopped. Exit code: the cause's.
    """
    from calibration.workspace import check_workspace

    settings = settings or CalibrationSettings()
    base.check_robot(driver.robot)
    for name in routines:
        resolve_routines(name)
    session = RigSession(driver, clock, base, rate_hz=rate_hz)
    start_ns = clock.now_ns()
    times: dict[str, float] = {}
    current = "start"
    try:
        session.start()
        # Refuse a sweep beyond the limits or into a known obstacle before
        # anything moves (each routine checks again with what came before it).
        for name in routines:
            session.check_poses(planned_poses(name, settings, driver.robot, session.length_m))
        session.compute(check_workspace, driver.robot, world or World(), settings, routines, session.length_m)
        session.release()
        for name in routines:
            current = name
            t0 = clock.now_ns()
            record = ROUTINES[name](session, operator, settings)
            session.calibration = session.calibration.with_record(record)
            times[name] = (clock.now_ns() - t0) * 1e-9
            log.info("calibration %s done in %.2f s", name, times[name])
        current = "finish"
        session.disable()
    except BaseException as exc:
        # Whatever went wrong (a bug included), the rig comes to rest first.
        what = session.safe_stop(exc)
        if not isinstance(exc, CrhilError):
            raise
        where = "before anything moved" if current == "start" else (
            "while coming to rest" if current == "finish" else f"routine {current}")
        raise CalibrationError(f"calibration failed in {where}: {exc}; {what}; no calibration written",
                               getattr(exc, "exit_code", 1)) from exc
    return CalibrationRun(calibration=session.calibration, routines=tuple(routines),
                          clock_s=(clock.now_ns() - start_ns) * 1e-9, routine_clock_s=times)
