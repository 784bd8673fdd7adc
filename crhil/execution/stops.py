"""How a run ends: its stop reasons, their exit codes, and the request to stop.

A phase that cannot go on raises ``RunStop`` (the control cycle's own stops
are ``CycleStop``); the executor turns either into the safe end.
"""

from __future__ import annotations

import enum
import signal
import threading

from crhil.execution.control import CycleStop


class StopReason(enum.Enum):
    """How a run ended; the log's ``end`` event and the exit code say the same."""

    COMPLETED = "completed"
    GOAL_MISSED = "goal_missed"
    INTERRUPTED = "interrupted"
    TERMINATED = "terminated"
    HANGUP = "hangup"
    DRIVER_FAULT = "driver_fault"
    NODE_SILENT = "node_silent"
    BAD_FEEDBACK = "bad_feedback"
    LIMIT = "limit_breach"
    FOLLOWING_ERROR = "following_error"
    FOREIGN_FRAME = "foreign_frame"
    RAMP_FAILED = "ramp_failed"
    DISABLE_FAILED = "disable_failed"
    START_MISMATCH = "start_mismatch"
    UNSTABLE_PLAN = "unstable_plan"
    REPLAN_FAILED = "replan_failed"
    SUPERVISOR_FAILED = "supervisor_failed"
    BAD_INPUT = "bad_input"
    ERROR = "error"


EXIT_CODES = {
    StopReason.COMPLETED: 0,
    StopReason.ERROR: 1,
    # The estimator or monitor failed, or fell behind: an internal fault.
    StopReason.SUPERVISOR_FAILED: 1,
    StopReason.BAD_INPUT: 2,
    StopReason.DRIVER_FAULT: 3,
    StopReason.NODE_SILENT: 3,
    StopReason.BAD_FEEDBACK: 3,
    # Measured tension or length left its window around the command.
    StopReason.FOLLOWING_ERROR: 3,
    # A frame with an id only the host sends, or from a node the DBC does not have.
    StopReason.FOREIGN_FRAME: 3,
    # The end itself went wrong: the ramp-down failed (a fallback ramp ran), or
    # a drive never reported it was disabled.
    StopReason.RAMP_FAILED: 3,
    StopReason.DISABLE_FAILED: 3,
    StopReason.LIMIT: 4,
    StopReason.START_MISMATCH: 5,
    StopReason.UNSTABLE_PLAN: 5,
    StopReason.REPLAN_FAILED: 6,
    StopReason.GOAL_MISSED: 7,
    # The shell's 128 + signal number.
    StopReason.HANGUP: 128 + int(signal.SIGHUP),
    StopReason.INTERRUPTED: 128 + int(signal.SIGINT),
    StopReason.TERMINATED: 128 + int(signal.SIGTERM),
}

_SIGNAL_STOPS = {
    int(signal.SIGINT): (StopReason.INTERRUPTED, "interrupted (SIGINT)"),
    int(signal.SIGTERM): (StopReason.TERMINATED, "terminated (SIGTERM)"),
    int(signal.SIGHUP): (StopReason.HANGUP, "hung up (SIGHUP)"),
}


class StopRequest(threading.Event):
    """A request to end the run safely, remembering the first signal that asked.

    ``request(signum)`` is safe to call from a signal handler; a plain
    ``set()`` (or a ``threading.Event`` given instead) counts as SIGINT.
    """

    def __init__(self) -> None:
        super().__init__()
        self.signum: int | None = None

    def request(self, signum: int | None = None) -> None:
        if not self.is_set():
            self.signum = signum
        self.set()


def requested_stop(event: threading.Event) -> tuple[StopReason, str]:
    """The reason and message of a stop request (a plain event counts as SIGINT)."""
    signum = getattr(event, "signum", None)
    if signum is None:
        return StopReason.INTERRUPTED, "interrupted (stop requested)"
    return _SIGNAL_STOPS.get(int(signum), (StopReason.INTERRUPTED, f"stopped by signal {signum}"))


class RunStop(CycleStop):
    """Leave the current phase for the ramp-down, with the run's stop reason and a one-line message."""

    def __init__(self, reason: StopReason, message: str) -> None:
        super().__init__(reason, message)
