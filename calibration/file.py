"""The calibration file: what the routines found, and how the executor applies it.

A calibration is a versioned TOML file (``schema_version``) with the date,
the crhil version, the nominal robot it was made for
(``RobotParameters.fingerprint()``) and one table per routine holding the
routine's version, date, results and fit residuals/uncertainties. See
``calibration/README.md`` for every key.

``Calibration`` turns those results into three cheap corrections (pure
numpy, no allocation beyond a few (4,) arrays, meant for every control
cycle): ``setpoints_to_drive`` (what to command so the true tensions and
length are the wanted ones), ``correct_feedback`` (the drives' feedback in
true units) and ``corrected_robot`` (the identified stiffness).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calibration.toml_text import dumps
from crhil.config import read_toml
from crhil.errors import ConfigError
from crhil.model import RobotParameters

SCHEMA_VERSION = 1
ROUTINE_ORDER = ("tare", "gain", "slack", "spool", "homing", "stiffness")
"""Routine names in the order ``all`` runs them (each uses the ones before)."""
ROUTINE_VERSIONS = {"tare": 1, "gain": 1, "slack": 1, "spool": 1, "homing": 1, "stiffness": 1}
"""Version of each routine's procedure and fit; a routine bumps its own when either changes."""
DEFAULT_NOMINAL_SPOOL_RADIUS_M = 0.005
# A plan's robot matches an identified parameter when it lies within this
# many of the fit's standard deviations of it...
PLAN_MATCH_SIGMAS = 3.0
# ... or within this fraction of it: the fits' stated deviations cover the
# measurement noise only (0.01 % on EI), not what the model leaves out; a
# 1 % stiffness error moves the tip by about 0.1 mm, well inside the goal
# tolerance, while the 20 % a mis-specified rod can carry moves it millimetres.
PLAN_MATCH_RELATIVE = 0.01
# Tendons 0/2 and 1/3 pull against each other (0, 90, 180, 270 degrees).
_ANTAGONIST = np.array([2, 3, 0, 1])

# Value kinds of the routine tables.
_VEC4 = "4 numbers"
_FLOAT = "a number"
_INT = "an integer"
_FLOATS = "a list of numbers"
_PAIRS = "a list of [tau1, tau2] pairs"

# Per routine: key -> (kind, required). Everything a routine writes is listed,
# so a misspelt key in a hand-edited file is an error, not silently ignored.
_SCHEMA: dict[str, dict[str, tuple[str, bool]]] = {
    "tare": {
        "offset_n": (_VEC4, True),
        "offset_std_n": (_VEC4, True),
        "noise_std_n": (_VEC4, True),
        "samples": (_INT, True),
        "duration_s": (_FLOAT, True),
    },
    "gain": {
        "gain": (_VEC4, True),
        "gain_std": (_VEC4, True),
        "reference_mass_kg": (_FLOAT, True),
        "empty_reading_n": (_VEC4, True),
        "loaded_reading_n": (_VEC4, True),
        "samples": (_INT, True),
    },
    "slack": {
        "slack_encoder_m": (_VEC4, True),
        "slack_encoder_std_m": (_VEC4, True),
        "take_up_tension_n": (_VEC4, True),
        "residual_rms_m": (_VEC4, True),
        "levels_n": (_FLOATS, True),
    },
    "spool": {
        "encoder_scale": (_VEC4, True),
        "encoder_scale_std": (_VEC4, True),
        "spool_radius_m": (_VEC4, True),
        "spool_radius_std_m": (_VEC4, True),
        "residual_rms_m": (_VEC4, True),
        "lengths_m": (_FLOATS, True),
        "pretension_n": (_FLOAT, True),
    },
    "homing": {
        "offset_m": (_FLOAT, True),
        "offset_std_m": (_FLOAT, True),
        "residual_rms_m": (_FLOAT, True),
        "lengths_m": (_FLOATS, True),
        "bend_tension_n": (_FLOAT, True),
    },
    "stiffness": {
        "bending_stiffness_n_m2": (_FLOAT, True),
        "bending_stiffness_std_n_m2": (_FLOAT, True),
        "nominal_bending_stiffness_n_m2": (_FLOAT, True),
        "youngs_modulus_pa": (_FLOAT, True),
        "youngs_modulus_std_pa": (_FLOAT, True),
        "tendon_offset_m": (_FLOAT, False),
        "tendon_offset_std_m": (_FLOAT, False),
        "correlation": (_FLOAT, False),
        "residual_rms_m": (_FLOAT, True),
        "residual_max_m": (_FLOAT, True),
        "length_m": (_FLOAT, True),
        "pretension_n": (_FLOAT, True),
        "baseline_drift_m": (_FLOAT, True),
        "tau_n": (_PAIRS, True),
    },
}


@dataclass(frozen=True, slots=True)
class RoutineRecord:
    """One routine's entry in a calibration file.

    Attributes
    ----------
    name
        Routine name (``ROUTINE_ORDER``).
    version
        Version of the routine's procedure and fit that produced it.
    date_utc
        ISO 8601 time it finished.
    values
        Results, residuals and uncertainties (floats, ints, lists), keys as in README.md.
    """

    name: str
    version: int
    date_utc: str
    values: Mapping[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"version": self.version, "date": self.date_utc, **self.values}


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


@dataclass(frozen=True, slots=True, kw_only=True)
class Calibration:
    """A rig calibration for one nominal robot; routines not run leave their quantities nominal.

    Attributes
    ----------
    robot
        Fingerprint of the nominal robot it was made for.
    nominal_spool_radius_m
        Spool radius the drives' firmware converts encoder counts with [m].
    records
        Routine name -> its record.
    schema_version, created_utc, crhil_version
        File metadata.
    source
        File it was read from (for messages).
    """

    robot: Mapping[str, float]
    nominal_spool_radius_m: float = DEFAULT_NOMINAL_SPOOL_RADIUS_M
    records: Mapping[str, RoutineRecord] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION
    created_utc: str = ""
    crhil_version: str = ""
    source: str = "<memory>"
    # Derived once, so the per-cycle methods only do arithmetic.
    _offset: np.ndarray = field(init=False, repr=False, compare=False)
    _gain: np.ndarray = field(init=False, repr=False, compare=False)
    _floor: np.ndarray = field(init=False, repr=False, compare=False)
    _scale: np.ndarray = field(init=False, repr=False, compare=False)
    _slack: np.ndarray = field(init=False, repr=False, compare=False)
    _take_up: np.ndarray = field(init=False, repr=False, compare=False)
    _home_m: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        r = self.records
        offset = np.array(r["tare"].values["offset_n"], float) if "tare" in r else np.zeros(4)
        gain = np.array(r["gain"].values["gain"], float) if "gain" in r else np.ones(4)
        scale = np.array(r["spool"].values["encoder_scale"], float) if "spool" in r else np.ones(4)
        if "slack" in r:
            slack = np.array(r["slack"].values["slack_encoder_m"], float)
            take_up = np.array(r["slack"].values["take_up_tension_n"], float)
        else:
            slack, take_up = np.zeros(4), np.ones(4)
        home = float(r["homing"].values["offset_m"]) if "homing" in r else 0.0
        if not (np.all(gain > 0) and np.all(scale > 0) and np.all(take_up > 0)):
            raise ConfigError(f"{self.source}: gains, encoder scales and take-up tensions must be positive")
        for name, value in (("_offset", offset), ("_gain", gain), ("_scale", scale), ("_slack", slack),
                            ("_take_up", take_up)):
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        # A drive regulates its reading, gain * T + offset, to the setpoint,
        # which cannot be negative: with a negative offset the least true
        # tension it can hold is -offset / gain.
        floor = np.maximum(-offset / gain, 0.0)
        floor.flags.writeable = False
        object.__setattr__(self, "_floor", floor)
        object.__setattr__(self, "_home_m", home)

    # -- construction --------------------------------------------------------

    @classmethod
    def nominal(cls, robot: RobotParameters, *,
                nominal_spool_radius_m: float = DEFAULT_NOMINAL_SPOOL_RADIUS_M) -> Calibration:
        """The identity calibration of ``robot`` (nothing measured yet)."""
        from crhil import __version__

        if not (math.isfinite(nominal_spool_radius_m) and nominal_spool_radius_m > 0):
            raise ConfigError(f"nominal spool radius must be positive, got {nominal_spool_radius_m!r}")
        return cls(robot=robot.fingerprint(), nominal_spool_radius_m=float(nominal_spool_radius_m),
                   created_utc=utc_now(), crhil_version=__version__)

    def with_record(self, record: RoutineRecord) -> Calibration:
        """A copy with ``record`` added (replacing an earlier run of the same routine)."""
        return replace(self, records={**self.records, record.name: record}, created_utc=utc_now())

    # -- what was identified ---------------------------------------------------

    @property
    def routines(self) -> tuple[str, ...]:
        """Names of the routines this calibration holds, in ``ROUTINE_ORDER``."""
        return tuple(n for n in ROUTINE_ORDER if n in self.records)

    @property
    def load_cell_offset_n(self) -> np.ndarray:
        """(4,) [N] reading at zero tension."""
        return self._offset

    @property
    def load_cell_gain(self) -> np.ndarray:
        """(4,) reading per newton of true tension."""
        return self._gain

    @property
    def encoder_scale(self) -> np.ndarray:
        """(4,) reported payout per metre of true payout (nominal / true spool radius)."""
        return self._scale

    @property
    def spool_radius_m(self) -> np.ndarray:
        """(4,) [m] identified spool radii."""
        return self.nominal_spool_radius_m / self._scale

    @property
    def tendon_slack_encoder_m(self) -> np.ndarray:
        """(4,) [m] slack each spool winds in before its tendon carries load, as its encoder reports it."""
        return self._slack

    @property
    def tendon_slack_m(self) -> np.ndarray:
        """(4,) [m] the slack in true metres (with the identified encoder scale)."""
        return self._slack / self._scale

    @property
    def slack_take_up_tension_n(self) -> np.ndarray:
        """(4,) [N] true tension at which the slack is fully taken up."""
        return self._take_up

    @property
    def elongation_offset_m(self) -> float:
        """Reported stage position minus true backbone length [m]."""
        return self._home_m

    @property
    def bending_stiffness_n_m2(self) -> float | None:
        """Identified EI [N m^2], or None if the stiffness routine has not run."""
        rec = self.records.get("stiffness")
        return None if rec is None else float(rec.values["bending_stiffness_n_m2"])

    @property
    def tendon_offset_m(self) -> float | None:
        """Identified tendon offset [m], or None if not identified."""
        rec = self.records.get("stiffness")
        if rec is None or "tendon_offset_m" not in rec.values:
            return None
        return float(rec.values["tendon_offset_m"])

    @property
    def tension_floor_n(self) -> np.ndarray:
        """(4,) [N] least true tension an enabled drive can hold (a setpoint cannot be negative)."""
        return self._floor

    # -- applying it -------------------------------------------------------------

    def true_tensions(self, readings_n: np.ndarray) -> np.ndarray:
        """Load-cell readings (4,) [N] -> true tensions (4,) [N]."""
        return (np.asarray(readings_n, dtype=float) - self._offset) / self._gain

    def setpoints_to_drive(self, tensions_n: np.ndarray, elongation_m: float) -> tuple[np.ndarray, float]:
        """What to command so the rig really has ``tensions_n`` (4,) [N] and length ``elongation_m`` [m].

        The drives close their loops on their load cells, so a setpoint S
        gives the true tension (S - offset) / gain: the command is
        gain * T + offset. A tension below a drive's floor (a negative
        offset makes even S = 0 hold -offset / gain) cannot be had; then
        that tendon gets the floor and its antagonist is raised by the same
        amount, so the pair's net tension (what bends the rod, tau1 or tau2)
        is still the wanted one. Tensions the caller asks above the floors
        are kept exactly.

        Returns
        -------
        tensions_cmd
            (4,) [N] setpoints (>= 0; the caller checks them against the robot's limits).
        elongation_cmd
            [m] stage setpoint: the length plus the stage's home offset.
        """
        t = np.asarray(tensions_n, dtype=float)
        floor = self._floor
        if np.any(t < floor):
            # Per pair: keep t_a - t_b, lift both until each is at or above its floor.
            partner = t[_ANTAGONIST]
            t = t + np.maximum(np.maximum(floor - t, floor[_ANTAGONIST] - partner), 0.0)
        cmd = np.maximum(self._gain * t + self._offset, 0.0)
        return cmd, float(elongation_m) + self._home_m

    def correct_feedback(self, tensions_n: np.ndarray, excursions_m: np.ndarray, elongation_m: float, *,
                         payouts_m: np.ndarray,
                         zero_tensions_n: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
        """The drives' feedback in true units.

        Parameters
        ----------
        tensions_n
            (4,) [N] load-cell readings (``Feedback.tensions_n``).
        excursions_m
            (4,) [m] the driver's tendon excursions (``Feedback.tendon_excursions_m``).
        elongation_m
            [m] reported stage position.
        payouts_m
            (4,) [m] reported spool payouts (``Feedback.tendon_payouts_m``): with
            the excursions they give the stage travel since the encoder zero,
            which the encoder-scale correction needs.
        zero_tensions_n
            (4,) [N] true tensions when the encoders were zeroed; default zero
            (power-up or ``zero_encoders()`` with the drives disabled: slack
            tendons). The zero pose is assumed straight (excursions zero).

        Returns
        -------
        tensions
            (4,) [N] true tensions: (reading - offset) / gain.
        excursions
            (4,) [m] model tendon excursions: payout / scale with the slack
            taken up since the zero added back, minus the stage travel.
        elongation
            [m] true backbone length: reported position - home offset.
        """
        tensions = (np.asarray(tensions_n, dtype=float) - self._offset) / self._gain
        payouts = np.asarray(payouts_m, dtype=float)
        travel = payouts - np.asarray(excursions_m, dtype=float)
        taken_up = np.clip(tensions / self._take_up, 0.0, 1.0)
        if zero_tensions_n is not None:
            taken_up = taken_up - np.clip(np.asarray(zero_tensions_n, dtype=float) / self._take_up, 0.0, 1.0)
        excursions = (payouts + self._slack * taken_up) / self._scale - travel
        return tensions, excursions, float(elongation_m) - self._home_m

    def corrected_robot(self, robot: RobotParameters) -> RobotParameters:
        """``robot`` with the identified bending stiffness (via ``youngs_modulus_pa``) and tendon offset.

        Raises ConfigError if ``robot`` is not the robot the calibration was made for.
        """
        self.check_robot(robot)
        ei = self.bending_stiffness_n_m2
        if ei is None:
            return robot
        inertia = math.pi * robot.backbone_radius_m**4 / 4.0
        changes: dict[str, float] = {"youngs_modulus_pa": ei / inertia}
        offset = self.tendon_offset_m
        if offset is not None:
            changes["tendon_offset_m"] = offset
        return replace(robot, **changes)

    def plan_mismatch(self, plan_robot: RobotParameters, robot: RobotParameters) -> str | None:
        """None when ``plan_robot`` is the robot this calibration identified, else one line why not.

        ``robot`` is the configured (nominal) robot the calibration was made
        for. Identified parameters (Young's modulus from EI, the tendon
        offset) must lie within ``PLAN_MATCH_SIGMAS`` of their fit's standard
        deviation or ``PLAN_MATCH_RELATIVE`` of the identified value; every
        other parameter must match the calibrated robot's (``RobotParameters.differing``).
        """
        identified = self.corrected_robot(robot)
        stds: dict[str, float] = {}
        rec = self.records.get("stiffness")
        if rec is not None:
            stds["youngs_modulus_pa"] = float(rec.values.get("youngs_modulus_std_pa", 0.0))
            if "tendon_offset_m" in rec.values:
                stds["tendon_offset_m"] = float(rec.values.get("tendon_offset_std_m", 0.0))
        ours, theirs = identified.fingerprint(), plan_robot.fingerprint()
        differing = identified.differing(plan_robot)
        for key, value in ours.items():
            planned = theirs.get(key, float("nan"))
            if key in stds:
                allowed = max(PLAN_MATCH_SIGMAS * stds[key], PLAN_MATCH_RELATIVE * abs(value))
                if not abs(planned - value) <= allowed:
                    return (f"the plan was made for {key} = {planned:.6g}, the calibration identified "
                            f"{value:.6g} (+-{allowed:.3g})")
            elif key in differing:
                return f"the plan was made for {key} = {planned!r}, the calibrated robot has {value!r}"
        return None

    def check_robot(self, robot: RobotParameters) -> None:
        """ConfigError (one line, naming the file and key) unless ``robot`` is the calibrated one."""
        mismatch = _fingerprint_mismatch(self.robot, robot)
        if mismatch is not None:
            raise ConfigError(f"{self.source}: {mismatch}: the calibration was made for another robot configuration")

    # -- the file --------------------------------------------------------------

    def as_dict(self) -> dict[str, Any]:
        """The TOML document (plain values)."""
        d: dict[str, Any] = {
            "schema_version": self.schema_version,
            "created": self.created_utc,
            "crhil_version": self.crhil_version,
            "routines": list(self.routines),
            "robot": dict(self.robot),
            "rig": {"nominal_spool_radius_m": self.nominal_spool_radius_m},
        }
        for name in self.routines:
            d[name] = self.records[name].as_dict()
        return d

    def to_toml(self) -> str:
        header = ("crhil rig calibration (see calibration/README.md).",
                  "Made for the nominal robot in [robot]; crhil refuses it for any other.")
        return dumps(self.as_dict(), header=header)


def _fingerprint_mismatch(stored: Mapping[str, Any], robot: RobotParameters) -> str | None:
    """One line on the first key where the file's robot table is not ``robot``, or None."""
    differing = robot.differing(stored)
    if not differing:
        return None
    key, actual = differing[0], robot.fingerprint()
    if key not in actual:
        return f"robot.{key} is not a robot parameter"
    if key not in stored:
        return f"robot.{key} is missing"
    return f"robot.{key} = {stored[key]!r} does not match the robot's {actual[key]!r}"


def write_calibration(calibration: Calibration, path: str | Path, *, flag: str = "") -> Path:
    """Write atomically: the file appears complete or not at all (an old one stays until replaced).

    ``flag`` (e.g. ``"-o"``) names the option the path came from in the
    one-line ``ConfigError`` a failed write raises.
    """
    from crhil.io_paths import atomic_write_text

    return atomic_write_text(Path(path), calibration.to_toml(), flag)


def load_calibration(path: str | Path, robot: RobotParameters) -> Calibration:
    """Read and validate a calibration file made for ``robot``.

    Raises
    ------
    ConfigError
        One line naming the file and the offending key: unreadable TOML, an
        unknown schema version or key, a malformed value, or a robot
        fingerprint that does not match ``robot``.
    """
    source = str(path)
    data = read_toml(path)
    return calibration_from_dict(data, source, robot)


def calibration_from_dict(data: Mapping[str, Any], source: str, robot: RobotParameters) -> Calibration:
    """Validate a parsed calibration document (see ``load_calibration``)."""
    version = data.get("schema_version")
    if version is None:
        raise ConfigError(f"{source}: schema_version is missing (is this a crhil calibration file?)")
    if version != SCHEMA_VERSION:
        raise ConfigError(f"{source}: schema_version = {version!r} is not supported (this crhil reads "
                          f"{SCHEMA_VERSION})")
    allowed = {"schema_version", "created", "crhil_version", "routines", "robot", "rig", *ROUTINE_ORDER}
    for key in data:
        if key not in allowed:
            raise ConfigError(f"{source}: {key} is not a known key (known: {', '.join(sorted(allowed))})")
    stored_robot = data.get("robot")
    if not isinstance(stored_robot, Mapping):
        raise ConfigError(f"{source}: robot table is missing (the nominal robot fingerprint)")
    mismatch = _fingerprint_mismatch(stored_robot, robot)
    if mismatch is not None:
        raise ConfigError(f"{source}: {mismatch}: the calibration was made for another robot configuration")
    rig = data.get("rig", {})
    if not isinstance(rig, Mapping):
        raise ConfigError(f"{source}: rig must be a table")
    for key in rig:
        if key != "nominal_spool_radius_m":
            raise ConfigError(f"{source}: rig.{key} is not a known key (known: nominal_spool_radius_m)")
    spool_radius = _check(rig.get("nominal_spool_radius_m", DEFAULT_NOMINAL_SPOOL_RADIUS_M), _FLOAT, source,
                          "rig.nominal_spool_radius_m")
    if not spool_radius > 0:
        raise ConfigError(f"{source}: rig.nominal_spool_radius_m must be positive")
    for key in ("created", "crhil_version"):
        if key in data and not isinstance(data[key], str):
            raise ConfigError(f"{source}: {key} must be a string")
    listed = data.get("routines")
    if listed is not None and (not isinstance(listed, list) or any(n not in ROUTINE_ORDER for n in listed)):
        raise ConfigError(f"{source}: routines must list routine names ({', '.join(ROUTINE_ORDER)})")
    records = {}
    for name in ROUTINE_ORDER:
        if name in data:
            records[name] = _record(name, data[name], source)
    if listed is not None and set(listed) != set(records):
        raise ConfigError(f"{source}: routines = {listed} does not match the routine tables present "
                          f"({', '.join(records) or 'none'})")
    for record in records.values():
        _check_physical(record, source, robot)
    return Calibration(robot={k: float(v) for k, v in stored_robot.items()}, nominal_spool_radius_m=spool_radius,
                       records=records, schema_version=SCHEMA_VERSION, created_utc=str(data.get("created", "")),
                       crhil_version=str(data.get("crhil_version", "")), source=source)


def _record(name: str, table: Any, source: str) -> RoutineRecord:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: {name} must be a table")
    schema = _SCHEMA[name]
    for key in table:
        if key not in schema and key not in ("version", "date"):
            raise ConfigError(f"{source}: {name}.{key} is not a known key (known: version, date, "
                              f"{', '.join(schema)})")
    version = table.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ConfigError(f"{source}: {name}.version must be a positive integer")
    if version > ROUTINE_VERSIONS[name]:
        raise ConfigError(f"{source}: {name}.version = {version} is newer than this crhil's "
                          f"{name} routine (version {ROUTINE_VERSIONS[name]})")
    date = table.get("date", "")
    if not isinstance(date, str):
        raise ConfigError(f"{source}: {name}.date must be a string")
    values: dict[str, Any] = {}
    for key, (kind, required) in schema.items():
        if key not in table:
            if required:
                raise ConfigError(f"{source}: {name}.{key} is missing")
            continue
        values[key] = _check(table[key], kind, source, f"{name}.{key}")
    return RoutineRecord(name=name, version=version, date_utc=date, values=values)


# Values that must be positive, and the uncertainties that must not be negative, by routine.
_POSITIVE = {
    "gain": ("gain",),
    "slack": ("take_up_tension_n",),
    "spool": ("encoder_scale", "spool_radius_m"),
    "stiffness": ("bending_stiffness_n_m2", "nominal_bending_stiffness_n_m2", "youngs_modulus_pa",
                  "tendon_offset_m"),
}
MAX_LOAD_CELL_OFFSET_FRACTION = 0.1
"""The largest plausible load-cell offset, as a fraction of the robot's maximum tension.

The drives tare their own load cells; what calibration finds is the
residual, tenths of a newton (the bundled rehearsals use up to 0.4 N). An
offset of a tenth of the range (7 N of 70 N) is a cell mis-mounted,
overloaded or wired to the wrong drive: applied, it would make a drive
that reads zero pull (or slacken) its tendon by seven times the start
check's 1 N tolerance. Such a file is refused, not applied.
"""


def _check_physical(record: RoutineRecord, source: str, robot: RobotParameters) -> None:
    """One line naming the file and the key as written when a value is not physical."""
    name = record.name
    for key, value in record.values.items():
        values = value if isinstance(value, list) else [value]
        flat = [v for v in values if isinstance(v, float)]
        if key in _POSITIVE.get(name, ()) and not all(v > 0 for v in flat):
            raise ConfigError(f"{source}: {name}.{key} must be positive, got {value!r}")
        if "_std" in key and not all(v >= 0 for v in flat):
            raise ConfigError(f"{source}: {name}.{key} must not be negative (a standard deviation), got {value!r}")
    if name == "tare":
        top = MAX_LOAD_CELL_OFFSET_FRACTION * robot.max_tension_n
        offsets = record.values["offset_n"]
        worst = max(range(4), key=lambda i: abs(offsets[i]))
        if abs(offsets[worst]) > top:
            raise ConfigError(
                f"{source}: tare.offset_n[{worst}] = {offsets[worst]:g} N is not a plausible load-cell offset "
                f"(at most {top:g} N, {MAX_LOAD_CELL_OFFSET_FRACTION:.0%} of the robot's {robot.max_tension_n:g} N "
                "maximum tension): check the load cell and calibrate again")


def _is_number(v: Any) -> bool:
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 2**1023:
        return False  # a TOML integer too large for a float
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def _check(value: Any, kind: str, source: str, key: str) -> Any:
    ok = False
    if kind == _FLOAT:
        ok = _is_number(value)
        value = float(value) if ok else value
    elif kind == _INT:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind == _VEC4:
        ok = isinstance(value, list) and len(value) == 4 and all(_is_number(v) for v in value)
        value = [float(v) for v in value] if ok else value
    elif kind == _FLOATS:
        ok = isinstance(value, list) and all(_is_number(v) for v in value)
        value = [float(v) for v in value] if ok else value
    elif kind == _PAIRS:
        ok = isinstance(value, list) and all(
            isinstance(p, list) and len(p) == 2 and all(_is_number(v) for v in p) for p in value)
        value = [[float(a), float(b)] for a, b in value] if ok else value
    if not ok:
        raise ConfigError(f"{source}: {key} must be {kind}, got {value!r}")
    return value
