"""Trajectory costs: computing one for a 30-waypoint path, producing one setpoint.

Not a CLI bench of its own: ``crhil bench loop`` reports these figures next
to the control loop's. ``run_trajectory_bench`` returns a report with
``as_json()`` and ``as_text()`` like every bench.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crhil.model import RobotParameters
from crhil.trajectory import TrajectoryOptions, plan_trajectory, ramp_down


def planner_like_path(robot: RobotParameters, n_waypoints: int = 30, *, seed: int = 0) -> np.ndarray:
    """A seeded τ path like a planner's: steps of about 2 N / 1 mm that mostly keep their heading.

    Returns
    -------
    (n_waypoints, 3) [N, N, m]
        Inside the robot's bounds.
    """
    rng = np.random.default_rng(seed)
    lo, hi = robot.tau_lower, robot.tau_upper
    step = np.array([2.0, 2.0, 1.0e-3])
    points = [np.array([3.0, 0.0, 0.5 * (lo[2] + hi[2])])]
    heading = rng.normal(size=3)
    for _ in range(n_waypoints - 1):
        heading = 0.8 * heading + 0.2 * rng.normal(size=3)
        nxt = points[-1] + step * heading / np.linalg.norm(heading)
        # Reflect off the bounds so the walk stays inside.
        over, under = nxt > hi, nxt < lo
        heading[over | under] *= -1.0
        points.append(np.clip(nxt, lo, hi))
    return np.array(points)


@dataclass
class TrajectoryBenchReport:
    values: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return self.values

    def as_text(self) -> str:
        v = self.values
        return "\n".join(
            [
                f"trajectory for a {v['waypoints']}-waypoint path: median {v['trajectory_plan_ms_median']:.2f} ms"
                f" (stop at every waypoint: {v['trajectory_plan_stop_all_ms_median']:.2f} ms)",
                f"  duration {v['trajectory_duration_s']:.2f} s (stopping at every waypoint: "
                f"{v['trajectory_duration_stop_all_s']:.2f} s), {v['trajectory_stops']} stops, max deviation "
                f"{v['trajectory_max_deviation']:.2f} path tolerances "
                f"({v['trajectory_max_deviation_tau'][0]:.3f} N, {v['trajectory_max_deviation_tau'][1]:.3f} N, "
                f"{v['trajectory_max_deviation_tau'][2] * 1e3:.3f} mm)",
                f"replan from a moving setpoint onto 10 waypoints: median {v['trajectory_replan_ms_median']:.2f} ms",
                f"ramp-down from a moving state: median {v['ramp_down_us_median']:.1f} us",
                f"one setpoint (random time): median {v['setpoint_us_median']:.2f} us,"
                f" p99 {v['setpoint_us_p99']:.2f} us",
            ]
        )


def run_trajectory_bench(
    *, robot: RobotParameters | None = None, samples: int = 20000, repeats: int = 20, seed: int = 0
) -> TrajectoryBenchReport:
    """Time ``plan_trajectory`` on a 30-waypoint path and ``Trajectory.at_time`` per sample.

    Parameters
    ----------
    robot
        Default: the paper's robot.
    samples
        Timed setpoint evaluations.
    repeats
        Timed trajectory computations.
    seed
        Seeds the path and the sample times.
    """
    robot = robot or RobotParameters()
    path = planner_like_path(robot, 30, seed=seed)
    stop_all = TrajectoryOptions(pass_velocity_fraction=0.0)

    def timed_ms(options: TrajectoryOptions | None) -> float:
        times = np.empty(repeats)
        for i in range(repeats):
            t0 = time.perf_counter()
            plan_trajectory(path, robot, options=options)
            times[i] = time.perf_counter() - t0
        return float(np.median(times) * 1e3)

    plan_ms = timed_ms(None)
    plan_stop_all_ms = timed_ms(stop_all)
    trajectory = plan_trajectory(path, robot)
    trajectory_stop_all = plan_trajectory(path, robot, options=stop_all)

    rng = np.random.default_rng(seed)
    query = rng.random(samples) * trajectory.duration_s
    per_sample = np.empty(samples)
    at_time = trajectory.at_time
    for i in range(samples):
        t0 = time.perf_counter()
        at_time(float(query[i]))
        per_sample[i] = time.perf_counter() - t0

    # A replan: from a moving setpoint onto the last 10 waypoints.
    replan_times = np.empty(repeats)
    for i in range(repeats):
        state = trajectory.state_at(float(rng.random() * 0.5 * trajectory.duration_s))
        t0 = time.perf_counter()
        plan_trajectory(path[-10:], robot, start=state)
        replan_times[i] = time.perf_counter() - t0

    moving = [trajectory.state_at(float(t)) for t in rng.random(50) * trajectory.duration_s]
    ramp_times = np.empty(len(moving))
    for i, state in enumerate(moving):
        t0 = time.perf_counter()
        ramp_down(state, robot)
        ramp_times[i] = time.perf_counter() - t0

    return TrajectoryBenchReport(
        {
            "waypoints": int(len(path)),
            "trajectory_plan_ms_median": plan_ms,
            "trajectory_plan_stop_all_ms_median": plan_stop_all_ms,
            "trajectory_duration_s": trajectory.duration_s,
            "trajectory_duration_stop_all_s": trajectory_stop_all.duration_s,
            "trajectory_stops": trajectory.stops,
            "trajectory_max_deviation": trajectory.max_deviation,
            "trajectory_max_deviation_tau": trajectory.max_deviation_tau.tolist(),
            "trajectory_replan_ms_median": float(np.median(replan_times) * 1e3),
            "ramp_down_us_median": float(np.median(ramp_times) * 1e6),
            "setpoint_us_median": float(np.median(per_sample) * 1e6),
            "setpoint_us_p99": float(np.percentile(per_sample, 99) * 1e6),
        }
    )
