"""The documented ranges of every number a user can give crhil.

Problem and robot TOML keys (checked in ``crhil.config``) and command-line
flags (checked by the argument types in ``crhil.commands``) must lie in
these ranges; a value outside is a one-line error with exit code 2, never an
overflow, a hang or a huge allocation deep inside a solver. The ranges are
physically sane for a bench-top continuum robot, not tight: they exist to
keep the numerics meaningful, the robot's own limits still apply on top.

Constants only, so the command line can import them without the model.
"""

from __future__ import annotations

from collections.abc import Mapping

SEED_MAX = 2**32 - 1
"""Largest random seed (``--seed``, ``[rig] seed``): seeds lie in [0, 2**32 - 1]."""

ROBOT_RANGES: Mapping[str, tuple[float, float]] = {
    # A continuum robot a bench can hold: a backbone up to 5 cm thick and
    # 1 m long, materials from soft rubber to diamond, drives up to 1 kN.
    "backbone_radius_m": (1e-5, 0.05),
    "youngs_modulus_pa": (1e5, 2e12),
    "shear_modulus_pa": (1e5, 1e12),
    "tendon_offset_m": (1e-4, 0.1),
    "max_tension_n": (0.01, 1000.0),
    "min_length_m": (1e-3, 1.0),
    "max_length_m": (1e-3, 1.0),
    "max_tension_rate_n_per_s": (1e-3, 1e5),
    "max_tension_accel_n_per_s2": (1e-3, 1e6),
    "max_tension_jerk_n_per_s3": (1e-3, 1e7),
    "max_length_rate_m_per_s": (1e-6, 1.0),
    "max_length_accel_m_per_s2": (1e-6, 10.0),
    "max_length_jerk_m_per_s3": (1e-6, 1000.0),
}
"""Closed range [low, high] of every ``[robot]`` key, in the key's unit."""

MAX_OBSTACLES = 16
"""Most ``[[obstacle]]`` tables a problem may hold: the rod model's contact
terms grow with the count, and compiling hundreds of them takes minutes."""

OBSTACLE_RANGES: Mapping[str, tuple[float, float]] = {
    "coordinate_m": (-1.0, 1.0),  # every component of center_m, start_m, end_m
    "radius_m": (0.0, 0.5),  # low end open
    "field_radius_m": (0.0, 1.0),  # low end open; must exceed radius_m
    "stiffness_n_per_m2": (0.0, 1e9),
}
"""Ranges of the ``[[obstacle]]`` numbers [m, m, m, N/m^2]."""

TIP_WRENCH_MAX = 1000.0
"""Bound on each component of ``world.tip_wrench_world`` [N, N m]."""

LAMBDA_GUESS_MAX = 1e6
"""Bound on each component of a ``lambda_guess`` [N m, N]."""

PLANNER_MAX_NODES = 100_000
"""Largest tree (``planner.max_nodes``, ``--max-nodes``): the tree's arrays
are allocated for it up front (about 70 bytes a node, so 1e9 nodes asked
for 67 GiB; the largest tree takes a few MB)."""

PLANNER_INT_RANGES: Mapping[str, tuple[int, int]] = {
    "max_nodes": (2, PLANNER_MAX_NODES),
    "max_samples": (0, 20 * PLANNER_MAX_NODES),
    "max_rewire_checks": (0, 1000),
    "max_halvings": (0, 50),
    "connect_halvings": (0, 50),
    "sweep_halvings": (0, 8),  # a step cut 2^8 times is far below any clearance the model resolves
    "max_iterations": (1, 1000),
    "connect_iterations": (1, 1000),
}
"""Ranges of the integer ``[planner]`` keys."""

PLANNER_NUMBER_MAX = 1e9
"""Every other ``[planner]`` number must be finite with magnitude at most this."""

RIG_INT_RANGES: Mapping[str, tuple[int, int]] = {
    "seed": (0, SEED_MAX),
    "n_steps": (4, 1000),
    "encoder_counts_per_rev": (4, 2**32),
}
"""Ranges of the integer ``[rig]`` keys (RIG.toml)."""

RIG_RATE_MAX_HZ = 20_000.0
"""Most a simulated rig's ``tick_rate_hz``, ``plant_rate_hz`` or ``feedback_rate_hz`` may be: the emulator
steps every tick, so 1e9 Hz ran for minutes on one simulated second."""
