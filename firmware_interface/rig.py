"""The simulated rig's true parameters, read once from a RIG.toml.

Everything in which the emulated rig differs from the nominal robot the
host plans with: sensor errors, spool radii, slack, drive dynamics, and the
*true* robot and world its physics uses. Calibration (``crhil calibrate``) estimates
some of these back from the rig's frames.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from crhil.config import problem_from_dict, read_toml, robot_from_table
from crhil.errors import ConfigError
from crhil.input_limits import RIG_INT_RANGES, RIG_RATE_MAX_HZ
from crhil.model import RobotParameters, World
from crhil.model.statics import DEFAULT_STEPS

Four = tuple[float, float, float, float]
STANDARD_GRAVITY_M_PER_S2 = 9.80665
# The drives' names (firmware_interface.protocol.NODE_NAMES, restated so that
# reading a RIG.toml needs no CAN library).
_NODE_NAMES = ("tendon0", "tendon1", "tendon2", "tendon3", "elongation")
_TENDON_NAMES = _NODE_NAMES[:4]
# A longer transport delay only rehearses the drives' watchdog fault.
MAX_FAULT_DELAY_S = 1.0


SPOOL_RADIUS_RANGE_M = (1e-4, 1.0)
"""Spool radii a rig file may give [m]."""


@dataclass(frozen=True, slots=True)
class ScheduledFault:
    """One fault that happens to one drive ``at_s`` seconds after the emulated rig powers up."""

    node: str
    at_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class FaultSchedule:
    """Faults the emulator injects (a RIG.toml's ``[faults]`` table); defaults: none.

    Attributes
    ----------
    frame_loss
        Probability that any one frame, in either direction, is lost.
    delay_s
        Transport delay added to every frame, both directions [s].
    reset
        Drives that reboot (mute for the boot time, then DISABLED, boot count + 1).
    silence
        Drives that stop transmitting (they keep running).
    stuck_load_cell
        Tendon drives whose load-cell reading freezes.
    """

    frame_loss: float = 0.0
    delay_s: float = 0.0
    reset: tuple[ScheduledFault, ...] = ()
    silence: tuple[ScheduledFault, ...] = ()
    stuck_load_cell: tuple[ScheduledFault, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frame_loss) and 0.0 <= self.frame_loss <= 1.0):
            raise ConfigError(f"faults.frame_loss must be a probability in [0, 1], got {self.frame_loss!r}")
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= MAX_FAULT_DELAY_S):
            raise ConfigError(f"faults.delay_s must lie in [0, {MAX_FAULT_DELAY_S:g}] s, got {self.delay_s!r}")
        for kind in ("reset", "silence", "stuck_load_cell"):
            names = _TENDON_NAMES if kind == "stuck_load_cell" else _NODE_NAMES
            for fault in getattr(self, kind):
                if fault.node not in names:
                    raise ConfigError(f"faults.{kind}.node must be one of {', '.join(names)}, got {fault.node!r}")
                if not (math.isfinite(fault.at_s) and fault.at_s >= 0.0):
                    raise ConfigError(f"faults.{kind}.at_s must be a non-negative number of seconds, "
                                      f"got {fault.at_s!r}")

    @property
    def scheduled(self) -> list[tuple[float, str, str]]:
        """``(at_s, kind, node)`` of every timed fault, in time order."""
        return sorted((f.at_s, kind, f.node) for kind in ("reset", "silence", "stuck_load_cell")
                      for f in getattr(self, kind))

    def as_dict(self) -> dict[str, Any]:
        return {"frame_loss": self.frame_loss, "delay_s": self.delay_s,
                **{kind: [{"node": f.node, "at_s": f.at_s} for f in getattr(self, kind)]
                   for kind in ("reset", "silence", "stuck_load_cell")}}


@dataclass(frozen=True, slots=True, kw_only=True)
class TipTrackerRig:
    """An optional tip tracker on the rig's bus (a RIG.toml's ``[tip_tracker]`` table).

    It reports the true tip position, in the robot's base frame, plus the
    registration's error and white noise, as ``TipPosition`` frames.

    Attributes
    ----------
    rate_hz
        Readings per second (an NDI Aurora: about 40); at most the firmware tick rate.
    noise_std_m
        Standard deviation of the white Gaussian noise on each axis [m].
    registration_offset_m
        (3,) [m] the constant error of the tracker's registration to the
        robot's base, added to every reading.
    visible_radius_m
        Readings whose true tip lies farther than this from the base origin
        report ``NOT_VISIBLE`` [m]; None: always visible.
    """

    rate_hz: float
    noise_std_m: float
    registration_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    visible_radius_m: float | None = None

    def __post_init__(self) -> None:
        if not (_is_number(self.rate_hz) and 0.0 < self.rate_hz <= RIG_RATE_MAX_HZ):
            raise ConfigError(f"tip_tracker.rate_hz must be a positive number of Hz, at most {RIG_RATE_MAX_HZ:g}, "
                              f"got {self.rate_hz!r}")
        if not (_is_number(self.noise_std_m) and self.noise_std_m >= 0.0):
            raise ConfigError(f"tip_tracker.noise_std_m must be a non-negative number of metres, "
                              f"got {self.noise_std_m!r}")
        offset = self.registration_offset_m
        if not (isinstance(offset, tuple) and len(offset) == 3 and all(_is_number(v) for v in offset)):
            raise ConfigError(f"tip_tracker.registration_offset_m must be 3 finite numbers [m], got {offset!r}")
        radius = self.visible_radius_m
        if radius is not None and not (_is_number(radius) and radius > 0.0):
            raise ConfigError(f"tip_tracker.visible_radius_m must be a positive number of metres, got {radius!r}")

    def as_dict(self) -> dict[str, Any]:
        return {"rate_hz": self.rate_hz, "noise_std_m": self.noise_std_m,
                "registration_offset_m": list(self.registration_offset_m), "visible_radius_m": self.visible_radius_m}


@dataclass(frozen=True, slots=True, kw_only=True)
class RigParameters:
    """True properties of the (simulated) rig; defaults are a nominal, error-free rig.

    Attributes
    ----------
    robot, world
        The true robot and surroundings the plant solves (may differ from the plan's).
    n_steps
        RK4 steps of the plant's statics model.
    load_cell_offset_n, load_cell_gain
        (4,) per tendon: reported tension = gain * true + offset + noise [N].
    load_cell_noise_n
        Standard deviation of the load-cell noise [N].
    spool_radius_m
        (4,) true spool radii; the drives convert counts with ``nominal_spool_radius_m``.
    nominal_spool_radius_m
        The spool radius configured in the drives' firmware [m].
    encoder_counts_per_rev
        Spool encoder resolution (after quadrature) [counts/rev].
    tendon_slack_m
        (4,) tendon the spool must wind in before the tendon carries load [m].
    slack_taut_tension_n
        Tension at which the slack is fully taken up (linear in between) [N].
    tension_time_constant_s, tension_rate_limit_n_per_s
        The drives' tension loop: first-order lag behind a rate-limited setpoint.
    overload_tension_n
        True tension above which a drive faults OVERLOAD [N].
    stage_time_constant_s, stage_rate_limit_m_per_s
        The elongation stage's position loop.
    initial_length_m
        Stage position at power-up [m].
    initial_tensions_n
        (4,) [N] tendon tensions at power-up: the pose the robot was left in,
        held by the drives' brakes until they are first enabled.
    absolute_encoders
        True: multi-turn absolute spool encoders homed at the straight, slack
        pose at ``initial_length_m`` (they keep that zero through reboots).
        False: incremental encoders that read zero wherever they boot.
    watchdog_timeout_s
        A drive that hears no host frame for this long goes to its safe state.
    tick_rate_hz
        Firmware loop rate (drive dynamics).
    plant_rate_hz
        Rate at which the plant re-solves the statics (a contact solve costs about 1 ms).
    feedback_rate_hz
        Rate of the feedback frames (the control rate).
    seed
        Seed of the noise and fault-injection random streams.
    faults
        Injected faults (frame loss, delay, timed resets, silences, stuck load cells).
    tip_tracker
        The optional tip tracker on the bus (None: the rig has none).
    """

    robot: RobotParameters = field(default_factory=RobotParameters)
    world: World = field(default_factory=World)
    n_steps: int = DEFAULT_STEPS
    load_cell_offset_n: Four = (0.0, 0.0, 0.0, 0.0)
    load_cell_gain: Four = (1.0, 1.0, 1.0, 1.0)
    load_cell_noise_n: float = 0.005
    spool_radius_m: Four = (0.005, 0.005, 0.005, 0.005)
    nominal_spool_radius_m: float = 0.005
    encoder_counts_per_rev: int = 65536
    tendon_slack_m: Four = (0.0, 0.0, 0.0, 0.0)
    slack_taut_tension_n: float = 0.5
    tension_time_constant_s: float = 0.005
    tension_rate_limit_n_per_s: float = 2000.0
    overload_tension_n: float = 90.0
    stage_time_constant_s: float = 0.005
    stage_rate_limit_m_per_s: float = 0.05
    initial_length_m: float = 0.080
    initial_tensions_n: Four = (0.0, 0.0, 0.0, 0.0)
    absolute_encoders: bool = True
    watchdog_timeout_s: float = 0.25
    tick_rate_hz: float = 1000.0
    plant_rate_hz: float = 250.0
    feedback_rate_hz: float = 500.0
    seed: int = 0
    faults: FaultSchedule = field(default_factory=FaultSchedule)
    tip_tracker: TipTrackerRig | None = None

    def __post_init__(self) -> None:
        if not all(0.0 <= t <= self.robot.max_tension_n for t in self.initial_tensions_n) or len(
                self.initial_tensions_n) != 4:
            raise ConfigError(f"rig.initial_tensions_n must be 4 tensions in [0, {self.robot.max_tension_n:g}] N")
        for name in ("load_cell_offset_n", "load_cell_gain", "spool_radius_m", "tendon_slack_m"):
            value = getattr(self, name)
            if len(value) != 4 or not all(math.isfinite(v) for v in value):
                raise ConfigError(f"rig.{name} must be 4 finite numbers, got {value!r}")
        if not all(g > 0 for g in self.load_cell_gain):
            raise ConfigError("rig.load_cell_gain must be positive")
        # A spool from 0.1 mm to 1 m: outside that no drive is built, and a
        # radius near zero turns a payout into an encoder count past any integer.
        for name, radii in (("spool_radius_m", self.spool_radius_m),
                            ("nominal_spool_radius_m", (self.nominal_spool_radius_m,))):
            if not all(SPOOL_RADIUS_RANGE_M[0] <= r <= SPOOL_RADIUS_RANGE_M[1] for r in radii):
                raise ConfigError(f"rig.{name} must be in [{SPOOL_RADIUS_RANGE_M[0]:g}, "
                                  f"{SPOOL_RADIUS_RANGE_M[1]:g}] m, got {radii[0] if len(radii) == 1 else list(radii)!r}")
        if not all(s >= 0 for s in self.tendon_slack_m):
            raise ConfigError("rig.tendon_slack_m must not be negative")
        for name in ("nominal_spool_radius_m", "slack_taut_tension_n", "tension_time_constant_s",
                     "tension_rate_limit_n_per_s", "stage_time_constant_s", "stage_rate_limit_m_per_s",
                     "watchdog_timeout_s", "tick_rate_hz", "plant_rate_hz", "feedback_rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"rig.{name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.load_cell_noise_n) and self.load_cell_noise_n >= 0):
            raise ConfigError("rig.load_cell_noise_n must not be negative")
        if self.encoder_counts_per_rev < 4:
            raise ConfigError("rig.encoder_counts_per_rev must be at least 4")
        if not self.overload_tension_n > self.robot.max_tension_n:
            raise ConfigError(
                f"rig.overload_tension_n ({self.overload_tension_n}) must exceed the true robot's "
                f"max_tension_n ({self.robot.max_tension_n})"
            )
        if not self.robot.min_length_m <= self.initial_length_m <= self.robot.max_length_m:
            raise ConfigError(
                f"rig.initial_length_m ({self.initial_length_m}) is outside the true robot's "
                f"[{self.robot.min_length_m}, {self.robot.max_length_m}] m"
            )
        for name in ("feedback_rate_hz", "plant_rate_hz"):
            if getattr(self, name) > self.tick_rate_hz:
                raise ConfigError(f"rig.{name} must not exceed rig.tick_rate_hz")
        if self.tip_tracker is not None and self.tip_tracker.rate_hz > self.tick_rate_hz:
            # The emulator sends a reading from its firmware tick.
            raise ConfigError(f"tip_tracker.rate_hz ({self.tip_tracker.rate_hz:g}) must not exceed "
                              f"rig.tick_rate_hz ({self.tick_rate_hz:g})")

    @property
    def tick_ns(self) -> int:
        return round(1e9 / self.tick_rate_hz)

    def as_dict(self) -> dict[str, Any]:
        """The resolved rig (for run records)."""
        d: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "robot":
                d["robot"] = value.fingerprint()
            elif f.name in ("faults", "tip_tracker"):
                d[f.name] = None if value is None else value.as_dict()
            elif f.name == "world":
                d["obstacle"] = [o.as_dict() for o in value.obstacles]
                d["world"] = {"tip_wrench_world": list(value.tip_wrench_world)}
            else:
                d[f.name] = list(value) if isinstance(value, tuple) else value
        return d


_VECTOR_KEYS = {"load_cell_offset_n", "load_cell_gain", "spool_radius_m", "tendon_slack_m", "initial_tensions_n"}
_INT_KEYS = {"encoder_counts_per_rev", "seed", "n_steps"}
_NESTED = {"robot", "obstacle", "world"}


def rig_from_dict(data: Mapping[str, Any], source: str = "<memory>", *,
                  robot: RobotParameters | None = None, world: World | None = None) -> RigParameters:
    """Validate a parsed RIG document (its ``[rig]``, ``[faults]`` and ``[tip_tracker]`` tables).

    ``robot`` and ``world`` are the base (usually the problem's nominal
    values); ``[rig.robot]`` keys override single robot fields and
    ``[[rig.obstacle]]`` / ``[rig.world]`` replace the world.
    """
    unknown = [k for k in data if k not in ("rig", "faults", "tip_tracker")]
    if unknown:
        raise ConfigError(f"{source}: {unknown[0]} is not a known top-level key "
                          "(a rig file has a [rig], a [faults] and a [tip_tracker] table)")
    table = data.get("rig", {})
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: rig must be a table")
    faults = faults_from_table(data.get("faults", {}), source)
    tracker = tip_tracker_from_table(data["tip_tracker"], source) if "tip_tracker" in data else None
    allowed = {f.name for f in fields(RigParameters)} - {"robot", "world", "faults", "tip_tracker"} | _NESTED
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{source}: rig.{key} is not a known key (known: {', '.join(sorted(allowed))})")
    base_robot = robot or RobotParameters()
    true_robot = base_robot
    if "robot" in table:
        if not isinstance(table["robot"], Mapping):
            raise ConfigError(f"{source}: rig.robot must be a table")
        true_robot = robot_from_table({**base_robot.fingerprint(), **table["robot"]}, source, "rig.robot.")
    true_world = world or World()
    if "obstacle" in table or "world" in table:
        sub = {k: table[k] for k in ("obstacle", "world") if k in table}
        try:
            true_world = problem_from_dict(sub, source).world
        except ConfigError as exc:
            raise ConfigError(str(exc).replace(f"{source}: ", f"{source}: rig.", 1)) from None
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key in _NESTED:
            continue
        where = f"{source}: rig.{key}"
        if key in _VECTOR_KEYS:
            if not isinstance(value, list) or len(value) != 4 or not all(_is_number(v) for v in value):
                raise ConfigError(f"{where} must be a list of 4 numbers, got {value!r}")
            values[key] = tuple(float(v) for v in value)
        elif key == "absolute_encoders":
            if not isinstance(value, bool):
                raise ConfigError(f"{where} must be true or false, got {value!r}")
            values[key] = value
        elif key in _INT_KEYS:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where} must be an integer, got {value!r}")
            low, high = RIG_INT_RANGES[key]
            if not low <= value <= high:
                raise ConfigError(f"{where} must be an integer in [{low}, {high}], got {value!r}")
            values[key] = value
        else:
            if not _is_number(value):
                raise ConfigError(f"{where} must be a finite number, got {value!r}")
            if key.endswith("_rate_hz") and not value <= RIG_RATE_MAX_HZ:
                raise ConfigError(f"{where} must be at most {RIG_RATE_MAX_HZ:g} Hz, got {value!r}")
            values[key] = float(value)
    try:
        return RigParameters(robot=true_robot, world=true_world, faults=faults, tip_tracker=tracker, **values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


_FAULT_KEYS = ("frame_loss", "delay_s", "reset", "silence", "stuck_load_cell")


def faults_from_table(table: Any, source: str = "<memory>") -> FaultSchedule:
    """Validate a ``[faults]`` table; every message names the file and the key."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: faults must be a table")
    values: dict[str, Any] = {}
    for key, value in table.items():
        where = f"{source}: faults.{key}"
        if key not in _FAULT_KEYS:
            raise ConfigError(f"{where} is not a known key (known: {', '.join(_FAULT_KEYS)})")
        if key in ("frame_loss", "delay_s"):
            if not _is_number(value):
                raise ConfigError(f"{where} must be a finite number, got {value!r}")
            values[key] = float(value)
            continue
        entries = value if isinstance(value, list) else [value]
        scheduled = []
        for entry in entries:
            if not isinstance(entry, Mapping):
                raise ConfigError(f"{where} must be a table {{ node = \"...\", at_s = ... }} or a list of them, "
                                  f"got {entry!r}")
            extra = [k for k in entry if k not in ("node", "at_s")]
            if extra:
                raise ConfigError(f"{where}.{extra[0]} is not a known key (known: node, at_s)")
            for k in ("node", "at_s"):
                if k not in entry:
                    raise ConfigError(f"{where}.{k} is missing")
            if not isinstance(entry["node"], str):
                raise ConfigError(f"{where}.node must be a node name, got {entry['node']!r}")
            if not _is_number(entry["at_s"]):
                raise ConfigError(f"{where}.at_s must be a finite number, got {entry['at_s']!r}")
            scheduled.append(ScheduledFault(entry["node"], float(entry["at_s"])))
        values[key] = tuple(scheduled)
    try:
        return FaultSchedule(**values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


_TRACKER_KEYS = ("rate_hz", "noise_std_m", "registration_offset_m", "visible_radius_m")


def tip_tracker_from_table(table: Any, source: str = "<memory>") -> TipTrackerRig:
    """Validate a ``[tip_tracker]`` table; every message names the file and the key."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: tip_tracker must be a table")
    for key in table:
        if key not in _TRACKER_KEYS:
            raise ConfigError(f"{source}: tip_tracker.{key} is not a known key (known: {', '.join(_TRACKER_KEYS)})")
    for key in ("rate_hz", "noise_std_m"):
        if key not in table:
            raise ConfigError(f"{source}: tip_tracker.{key} is missing")
    values: dict[str, Any] = {}
    for key, value in table.items():
        where = f"{source}: tip_tracker.{key}"
        if key == "registration_offset_m":
            if not isinstance(value, list) or len(value) != 3 or not all(_is_number(v) for v in value):
                raise ConfigError(f"{where} must be a list of 3 numbers [m], got {value!r}")
            values[key] = tuple(float(v) for v in value)
        else:
            if not _is_number(value):
                raise ConfigError(f"{where} must be a finite number, got {value!r}")
            values[key] = float(value)
    try:
        return TipTrackerRig(**values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _is_number(value: Any) -> bool:
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 2**1023:
        return False  # too large for a float
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def load_rig(path: str | Path, *, robot: RobotParameters | None = None, world: World | None = None) -> RigParameters:
    """Read and validate a RIG.toml (see ``firmware_interface/README.md`` for its keys)."""
    return rig_from_dict(read_toml(path), str(path), robot=robot, world=world)
