"""The calibration routines: bounded procedures on a ``RigSession``, each ending in a record.

Each routine checks its whole sequence of poses against the robot's limits
(and the known obstacles) before it moves, runs a fixed, finite sequence of
moves and averaging holds, fits, and returns a ``RoutineRecord``. It relies
on ``session.calibration`` for what earlier routines found. None writes
anything; ``calibration.runner`` stops the rig safely if one fails.

See ``calibration/README.md`` for the physics and the choices behind each.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from calibration.file import ROUTINE_VERSIONS, RoutineRecord, utc_now
from calibration.fitting import (
    EXCURSION_RESOLUTION_M,
    FitError,
    LineFit,
    fit_hinge,
    fit_home_offset,
    fit_line,
    fit_stiffness,
)
from calibration.session import RigSession, Sample
from crhil.errors import ConfigError, CrhilError
from crhil.model import RobotParameters, StaticsModel, World
from firmware_interface.operator import Operator, ReferenceLoad
from firmware_interface.rig import STANDARD_GRAVITY_M_PER_S2

# Plausible range of a load-cell gain: outside it the reference mass is
# probably not hanging (or hangs on another cell).
GAIN_PLAUSIBLE = (0.5, 2.0)
# Slack below this many standard uncertainties, or below a few encoder
# counts [m], is reported as none.
SLACK_SIGNIFICANCE = 3.0
SLACK_RESOLUTION_M = 3 * EXCURSION_RESOLUTION_M
# Largest baseline drift of the stiffness sweep tolerated [m].
MAX_BASELINE_DRIFT_M = 20e-6


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationSettings:
    """Sweep design of the routines (defaults suit the paper's robot in free space).

    Attributes
    ----------
    settle_s
        Wait after each move before averaging (the drives' loops settle in ~5 tau).
    average_s
        Averaging window at each sweep point.
    tare_s
        Averaging window of the tare.
    gain_average_s
        Averaging window of each gain reading (empty and loaded).
    slack_average_s
        Averaging window at each slack level (the ramp is steep, ~4 mm/N: tension noise matters).
    reference_mass_kg
        Mass hung on each load cell for the gain.
    slack_levels_n
        True tensions (all four tendons at once, so the rod stays straight) of the slack sweep.
    pretension_n
        Tension every tendon keeps in the spool, homing and stiffness sweeps, so none is slack.
    spool_lengths_m
        Stage positions of the spool sweep (robot straight).
    homing_lengths_m, homing_bend_n
        Stage positions of the homing sweep and the extra tension on tendons 0 and 1 that bends the rod.
    stiffness_length_m
        Backbone length of the stiffness sweep.
    stiffness_tau_n
        (tau1, tau2) sweep points of the stiffness fit [N].
    fit_tendon_offset
        Also fit the tendon offset (poorly conditioned in free space; see README).
    """

    settle_s: float = 0.05
    average_s: float = 0.1
    tare_s: float = 0.5
    gain_average_s: float = 0.3
    slack_average_s: float = 0.15
    reference_mass_kg: float = 2.0
    slack_levels_n: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0, 1.3, 1.7, 2.2, 3.0)
    pretension_n: float = 2.0
    spool_lengths_m: tuple[float, ...] = (0.035, 0.047, 0.059, 0.071, 0.083, 0.095)
    homing_lengths_m: tuple[float, ...] = (0.035, 0.055, 0.075, 0.095)
    homing_bend_n: float = 10.0
    stiffness_length_m: float = 0.06
    # Diagonal points bend in both planes and move two tendons at once (half
    # the ramp time of single-axis points); two single-axis points at
    # another amplitude check the model's linearity.
    stiffness_tau_n: tuple[tuple[float, float], ...] = (
        (15.0, 0.0), (20.0, 20.0), (-20.0, 20.0), (-20.0, -20.0), (20.0, -20.0), (0.0, -15.0))
    fit_tendon_offset: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                continue
            flat = np.asarray(value, dtype=float).reshape(-1)
            if flat.size == 0 or not np.all(np.isfinite(flat)):
                raise ConfigError(f"calibration setting {f.name} must be finite numbers, got {value!r}")
        positive = ("settle_s", "average_s", "tare_s", "gain_average_s", "slack_average_s", "reference_mass_kg", "pretension_n", "homing_bend_n",
                    "stiffness_length_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"calibration setting {name} must be positive")
        if min(self.slack_levels_n) <= 0 or len(self.slack_levels_n) < 4:
            raise ConfigError("calibration setting slack_levels_n needs at least four positive tensions")
        for name in ("spool_lengths_m", "homing_lengths_m"):
            if len(set(getattr(self, name))) < 3:
                raise ConfigError(f"calibration setting {name} needs at least three distinct lengths")
        if len(self.stiffness_tau_n) < 2:
            raise ConfigError("calibration setting stiffness_tau_n needs at least two points")


Routine = Callable[[RigSession, Operator, CalibrationSettings], RoutineRecord]


def _record(name: str, values: dict[str, object]) -> RoutineRecord:
    return RoutineRecord(name=name, version=ROUTINE_VERSIONS[name], date_utc=utc_now(), values=values)


def _measure(session: RigSession, settings: CalibrationSettings, duration_s: float | None = None) -> Sample:
    session.hold(settings.settle_s)
    return session.sample(settings.average_s if duration_s is None else duration_s)


def _floats(a: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(a).reshape(-1)]


def _straight(tension_n: float) -> np.ndarray:
    return np.full(4, float(tension_n))


def _bent(pretension_n: float, tau1: float, tau2: float, robot: RobotParameters) -> np.ndarray:
    return pretension_n + robot.tendon_tensions(np.array([tau1, tau2, 0.0]))


# -- load cells ------------------------------------------------------------------


def tare(session: RigSession, operator: Operator, settings: CalibrationSettings) -> RoutineRecord:
    """Load-cell offsets: the readings with every drive disabled (tendons slack, zero tension)."""
    session.disable()
    sample = _measure(session, settings, settings.tare_s)
    return _record("tare", {
        "offset_n": _floats(sample.readings_n),
        "offset_std_n": _floats(sample.readings_sem_n),
        "noise_std_n": _floats(sample.readings_std_n),
        "samples": sample.count,
        "duration_s": settings.tare_s,
    })


def gain(session: RigSession, operator: Operator, settings: CalibrationSettings) -> RoutineRecord:
    """Load-cell gains: the reading change when the operator hangs the reference mass on each cell.

    The gain is (loaded - empty) / (m g) with both readings taken here, so it
    does not depend on the tare. Drives stay disabled throughout.
    """
    session.disable()
    mass = settings.reference_mass_kg
    force = mass * STANDARD_GRAVITY_M_PER_S2
    gains, stds, empty, loaded = np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4)
    count = 0
    for i in range(4):
        before = _measure(session, settings, settings.gain_average_s)
        session.detached.add(i)
        operator.reference_load(ReferenceLoad(tendon=i, mass_kg=mass))
        session.drain()
        after = _measure(session, settings, settings.gain_average_s)
        operator.reference_load(ReferenceLoad(tendon=i, mass_kg=None))
        session.drain()
        session.detached.discard(i)
        empty[i], loaded[i] = before.readings_n[i], after.readings_n[i]
        gains[i] = (loaded[i] - empty[i]) / force
        stds[i] = math.hypot(before.readings_sem_n[i], after.readings_sem_n[i]) / force
        count = min(before.count, after.count) if count == 0 else min(count, before.count, after.count)
        if not GAIN_PLAUSIBLE[0] <= gains[i] <= GAIN_PLAUSIBLE[1]:
            raise CrhilError(
                f"load cell {i} changed by {loaded[i] - empty[i]:.3f} N under the {mass:g} kg reference "
                f"({force:.3f} N expected): is the mass hanging on tendon {i}'s load cell?")
    # The reference mass is gone again: the reading must be back to empty.
    final = _measure(session, settings)
    for i in range(4):
        if abs(final.readings_n[i] - empty[i]) > 0.05 * force:
            raise CrhilError(f"load cell {i} still reads {final.readings_n[i]:.3f} N after the reference mass "
                             f"was removed ({empty[i]:.3f} N empty)")
    return _record("gain", {
        "gain": _floats(gains),
        "gain_std": _floats(stds),
        "reference_mass_kg": mass,
        "empty_reading_n": _floats(empty),
        "loaded_reading_n": _floats(loaded),
        "samples": count,
    })


# -- encoders ----------------------------------------------------------------------


def slack(session: RigSession, operator: Operator, settings: CalibrationSettings) -> RoutineRecord:
    """Tendon slack: the spool travel between a limp tendon and one that carries load.

    All four tendons step through the same small true tensions (the rod
    stays straight, so the model's excursions stay zero and only the slack
    moves the spools), starting from the disabled, slack state. A hinge fit
    per tendon gives the slack (in encoder metres) and the take-up tension.
    Run after tare and gain: the levels must be true tensions.
    """
    length = session.length_m
    levels = sorted(settings.slack_levels_n)
    session.check_poses(planned_poses("slack", settings, session.robot, length))
    session.disable()
    cal = session.calibration
    zero = _measure(session, settings, settings.slack_average_s)
    # Disabled, the tendons carry exactly nothing; their readings would only
    # add the tare's error where the ramp is steepest.
    tensions = [np.zeros(4)]
    payouts = [zero.payouts_m]
    session.enable()
    for level in levels:
        session.move_to(_straight(level), length)
        s = _measure(session, settings, settings.slack_average_s)
        tensions.append(cal.true_tensions(s.readings_n))
        payouts.append(s.payouts_m)
    session.move_to(np.zeros(4), length)
    t, p = np.array(tensions), np.array(payouts)
    fits = session.compute(lambda: [fit_hinge(t[:, i], p[:, i]) for i in range(4)])
    slack_m, take_up = [], []
    for f in fits:
        if abs(f.slack_m) < max(SLACK_SIGNIFICANCE * f.slack_std_m, SLACK_RESOLUTION_M):
            # No measurable slack: the knee of a flat line means nothing.
            slack_m.append(0.0)
            take_up.append(float(levels[0]))
        else:
            slack_m.append(f.slack_m)
            take_up.append(f.take_up_tension_n)
    return _record("slack", {
        "slack_encoder_m": slack_m,
        "slack_encoder_std_m": [f.slack_std_m for f in fits],
        "take_up_tension_n": take_up,
        "residual_rms_m": [f.residual_rms_m for f in fits],
        "levels_n": [float(v) for v in levels],
    })


def _nearest_first(lengths: list[float], current_m: float) -> list[float]:
    """The sweep's lengths, ordered to start at the end nearest the stage (saves a traverse)."""
    ordered = sorted(lengths)
    return ordered if abs(ordered[0] - current_m) <= abs(ordered[-1] - current_m) else ordered[::-1]


def _check_taut(session: RigSession, pretension_n: float) -> None:
    take_up = session.calibration.slack_take_up_tension_n
    if "slack" in session.calibration.records and np.any(take_up > pretension_n):
        i = int(np.argmax(take_up))
        raise ConfigError(f"pretension {pretension_n:g} N is below tendon {i}'s slack take-up tension "
                          f"{take_up[i]:.2f} N: raise the pretension")


def spool(session: RigSession, operator: Operator, settings: CalibrationSettings) -> RoutineRecord:
    """Encoder scale (spool radius) from the stage: straight rod, taut tendons, several lengths.

    With the rod straight the model's tendon path is the length plus its
    (free-space) excursion, so the true payout between two stage positions
    is the model-predicted path change, known without EI; the reported
    payout is scale times that. A bending sweep would not do: its
    excursions scale with r_t^2 / EI, so an encoder-scale error could not
    be told from a stiffness error.
    """
    p = settings.pretension_n
    _check_taut(session, p)
    lengths = _nearest_first(list(settings.spool_lengths_m), session.length_m)
    session.check_poses(planned_poses("spool", settings, session.robot, session.length_m))
    session.enable()
    cal = session.calibration
    samples = []
    for length in lengths:
        session.move_to(_straight(p), length)
        samples.append(_measure(session, settings))

    def fit() -> list[LineFit]:
        model = StaticsModel(session.robot, World())
        path = []
        for s in samples:
            true_t = cal.true_tensions(s.readings_n)
            true_length = s.elongation_m - cal.elongation_offset_m
            tau = session.robot.net_actuation(true_t, true_length)
            eq = model.solve(tau)
            path.append(true_length + model.measure(eq.lam, tau).tendon_excursions_m)
        path_arr, pay = np.array(path), np.array([s.payouts_m for s in samples])
        return [fit_line(path_arr[:, i], pay[:, i], resolution=EXCURSION_RESOLUTION_M) for i in range(4)]

    fits = session.compute(fit)
    scale = np.array([f.slope for f in fits])
    scale_std = np.array([f.slope_std for f in fits])
    if not np.all((scale > 0.5) & (scale < 2.0)):
        raise FitError(f"implausible encoder scales {np.round(scale, 4).tolist()}: are the tendons taut and attached?")
    radius = cal.nominal_spool_radius_m / scale
    return _record("spool", {
        "encoder_scale": _floats(scale),
        "encoder_scale_std": _floats(scale_std),
        "spool_radius_m": _floats(radius),
        "spool_radius_std_m": _floats(radius * scale_std / scale),
        "residual_rms_m": [f.residual_rms for f in fits],
        "lengths_m": sorted(float(v) for v in lengths),
        "pretension_n": p,
    })


def homing(session: RigSession, operator: Operator, settings: CalibrationSettings) -> RoutineRecord:
    """Elongation home offset: where the bending excursions extrapolate to zero length.

    At constant tension the free-space rod has constant curvature, so a
    tendon's excursion is exactly proportional to the true length. The
    excursion change between the bent and the straight rod, at several stage
    positions, is a line in the reported position that crosses zero where
    the true length is zero: that position is the home offset. It does not
    depend on EI, the tendon offset, the tension's exact value or the
    encoder scale (each only tilts the line).
    """
    p = settings.pretension_n
    _check_taut(session, p)
    lengths = _nearest_first(list(settings.homing_lengths_m), session.length_m)
    bend = _bent(p, settings.homing_bend_n, settings.homing_bend_n, session.robot)
    session.check_poses(planned_poses("homing", settings, session.robot, session.length_m))
    session.enable()
    cal = session.calibration
    straight, straight_l = {}, {}
    for length in lengths:
        session.move_to(_straight(p), length)
        s = _measure(session, settings)
        straight[length], straight_l[length] = s.payouts_m, s.elongation_m
    rows, reported = [], []
    for length in reversed(lengths):
        session.move_to(bend, length)
        s = _measure(session, settings)
        # The stage may stop a micrometre off the straight run's position:
        # remove that travel (with the encoder scale known so far).
        travel = (s.elongation_m - straight_l[length]) * cal.encoder_scale
        rows.append(s.payouts_m - straight[length] - travel)
        reported.append(0.5 * (s.elongation_m + straight_l[length]))
    session.move_to(_straight(p), lengths[0])
    fit = session.compute(fit_home_offset, np.array(reported), np.array(rows) / cal.encoder_scale)
    return _record("homing", {
        "offset_m": fit.offset_m,
        "offset_std_m": fit.offset_std_m,
        "residual_rms_m": fit.residual_rms_m,
        "lengths_m": sorted(float(v) for v in lengths),
        "bend_tension_n": settings.homing_bend_n,
    })


def stiffness(session: RigSession, operator: Operator, settings: CalibrationSettings) -> RoutineRecord:
    """Backbone EI (optionally the tendon offset) by least squares over a free-space tension sweep.

    The rod is bent to each (tau1, tau2) at one length, every tendon kept at
    least at the pretension so none goes slack; the encoder excursions
    relative to the straight rod (before and after, to catch drift), scaled
    to true metres, are fitted with the statics model at the measured true
    tensions and length (``fitting.fit_stiffness``).
    """
    p = settings.pretension_n
    _check_taut(session, p)
    robot = session.robot
    length = settings.stiffness_length_m
    poses = [(_bent(p, t1, t2, robot), length) for t1, t2 in settings.stiffness_tau_n]
    session.check_poses(planned_poses("stiffness", settings, robot, length))
    session.enable()
    cal = session.calibration
    session.move_to(_straight(p), length)
    base_before = _measure(session, settings)
    samples = []
    for tensions, _ in poses:
        session.move_to(tensions, length)
        samples.append(_measure(session, settings))
    session.move_to(_straight(p), length)
    base_after = _measure(session, settings)
    drift = float(np.max(np.abs(base_after.payouts_m - base_before.payouts_m) / cal.encoder_scale))
    if drift > MAX_BASELINE_DRIFT_M:
        raise FitError(f"the straight rod's encoders moved {drift * 1e6:.1f} um over the stiffness sweep "
                       f"(limit {MAX_BASELINE_DRIFT_M * 1e6:g} um): a tendon slipped or the rod touched something")
    base = 0.5 * (base_before.payouts_m + base_after.payouts_m)
    base_l = 0.5 * (base_before.elongation_m + base_after.elongation_m)
    taus, lengths, excursions = [], [], []
    for s in samples:
        true_t = cal.true_tensions(s.readings_n)
        length = s.elongation_m - cal.elongation_offset_m
        taus.append(robot.net_actuation(true_t, length)[:2])
        lengths.append(length)
        excursions.append((s.payouts_m - base) / cal.encoder_scale - (s.elongation_m - base_l))
    fit = session.compute(lambda: fit_stiffness(robot, np.array(taus), np.array(lengths), np.array(excursions),
                                                fit_tendon_offset=settings.fit_tendon_offset))
    inertia = math.pi * robot.backbone_radius_m**4 / 4.0
    values: dict[str, object] = {
        "bending_stiffness_n_m2": fit.bending_stiffness_n_m2,
        "bending_stiffness_std_n_m2": fit.bending_stiffness_std_n_m2,
        "nominal_bending_stiffness_n_m2": float(robot.stiffness_diag[0]),
        "youngs_modulus_pa": fit.bending_stiffness_n_m2 / inertia,
        "youngs_modulus_std_pa": fit.bending_stiffness_std_n_m2 / inertia,
        "residual_rms_m": fit.residual_rms_m,
        "residual_max_m": fit.residual_max_m,
        "length_m": length,
        "pretension_n": p,
        "baseline_drift_m": drift,
        "tau_n": [[float(a), float(b)] for a, b in taus],
    }
    if fit.tendon_offset_m is not None:
        values["tendon_offset_m"] = fit.tendon_offset_m
        values["tendon_offset_std_m"] = fit.tendon_offset_std_m
        values["correlation"] = fit.correlation
    return _record("stiffness", values)


def planned_poses(name: str, settings: CalibrationSettings, robot: RobotParameters,
                  current_length_m: float) -> list[tuple[np.ndarray, float]]:
    """Every (true tensions (4,) [N], length [m]) pose routine ``name`` will command."""
    p = settings.pretension_n
    if name in ("tare", "gain"):
        return []
    if name == "slack":
        return [(_straight(t), current_length_m) for t in settings.slack_levels_n]
    if name == "spool":
        return [(_straight(p), length) for length in settings.spool_lengths_m]
    if name == "homing":
        bend = _bent(p, settings.homing_bend_n, settings.homing_bend_n, robot)
        return [(_straight(p), length) for length in settings.homing_lengths_m] + [
            (bend, length) for length in settings.homing_lengths_m]
    if name == "stiffness":
        length = settings.stiffness_length_m
        return [(_straight(p), length)] + [(_bent(p, t1, t2, robot), length) for t1, t2 in settings.stiffness_tau_n]
    raise ConfigError(f"unknown calibration routine {name!r}")


ROUTINES: dict[str, Routine] = {
    "tare": tare,
    "gain": gain,
    "slack": slack,
    "spool": spool,
    "homing": homing,
    "stiffness": stiffness,
}
