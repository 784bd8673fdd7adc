"""What the control cycle follows: the active trajectory, and splices that start at a stated time.

The cycle itself (poll, correct the reading, sample the active trajectory,
check the limits, send, heartbeat, queue the records) is
``Executor._follow``; what it may not do on time - the estimator, the chart
monitor, replanning, the scene - is the supervisor's
(``crhil.execution.supervisor``). This module holds the one piece of state
the two share: which trajectory is active, since when.
"""

from __future__ import annotations

from typing import Any

from crhil.trajectory import Trajectory


class ActiveTrajectory:
    """The trajectory the cycle samples, started at ``start_ns`` (loop time).

    Parameters
    ----------
    trajectory
        The first trajectory.
    start_ns
        Loop time of its t = 0 [ns].
    """

    __slots__ = ("trajectory", "start_ns")

    def __init__(self, trajectory: Trajectory, start_ns: int) -> None:
        self.trajectory = trajectory
        self.start_ns = int(start_ns)

    def elapsed_s(self, now_ns: int) -> float:
        """Time into the active trajectory [s] (negative before it starts)."""
        return (now_ns - self.start_ns) / 1e9

    def setpoint(self, now_ns: int) -> Any:
        """The setpoint at ``now_ns``: the trajectory's end once it is over."""
        traj = self.trajectory
        return traj.at_time(min(max(self.elapsed_s(now_ns), 0.0), traj.duration_s))

    def splice(self, trajectory: Trajectory, effect_ns: int) -> None:
        """Follow ``trajectory`` from ``effect_ns`` on (its t = 0 is then)."""
        self.trajectory = trajectory
        self.start_ns = int(effect_ns)
