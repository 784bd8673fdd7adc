"""Jerk-limited τ trajectories (ruckig) and the setpoints they map to.

Pure math: no CAN, files, clocks or threads. ``plan_trajectory`` times a
plan's τ path (optionally from a moving state, for replanning),
``ramp_down`` brings any state to a safe rest, and a ``Trajectory`` yields
``Setpoint`` values at the control rate or at any time.
"""

from crhil.trajectory.chain import TrajectoryOptions, plan_trajectory, validate_waypoints
from crhil.trajectory.linear import LinearRamp, linear_ramp
from crhil.trajectory.ramp import ramp_down
from crhil.trajectory.setpoints import Setpoint, SetpointArrays, tendon_setpoints
from crhil.trajectory.state import MotionLimits, MotionState, tau_bounds
from crhil.trajectory.trajectory import Segment, Trajectory, line_deviation

__all__ = [
    "LinearRamp",
    "MotionLimits",
    "MotionState",
    "Segment",
    "Setpoint",
    "SetpointArrays",
    "Trajectory",
    "TrajectoryOptions",
    "line_deviation",
    "linear_ramp",
    "plan_trajectory",
    "ramp_down",
    "tau_bounds",
    "tendon_setpoints",
    "validate_waypoints",
]
