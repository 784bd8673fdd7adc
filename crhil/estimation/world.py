"""The world the robot is in, estimated: a filter on the model's uncertain parameters.

A lab's world is never its problem file: a phantom sits a few millimetres
from where the file says, its stiffness is a guess, and the backbone's
modulus is known to about 10 %. The rod's statics F(lambda, tau; theta) = 0
and its tendon excursions e(lambda, tau; theta) depend on those parameters
theta, and the excursions (encoders, ~1 um) see them: a reading the model
cannot explain is evidence about the world, not noise to drop.

Parameters theta (:class:`WorldParameters`)
    - per obstacle: the offset of its centre (a sphere) or axis (a capsule),
      3 numbers [m], and the log of its stiffness scale;
    - the log of the backbone's stiffness scale (E and G together: both
      come from the same material, and EI, GJ, GA, EA all scale with it).

    - per obstacle, the log of its field radius' scale (near one contact a
      wider field and an offset along the contact normal give the same
      forces; the priors split their sum, and the motion separates them
      where it moves the contact);
    - with a tip tracker whose registration is uncertain, the constant
      offset of its readings [m], 3 numbers.

    Log scales keep stiffnesses positive and make "a factor of two" a
    symmetric prior.

The tip tracker (optional, :class:`crhil.estimation.sensors.TipTracker`)
    Its reading is the tip tip(lambda*, tau; theta) plus the registration's
    offset, stacked under the excursions in the same correction. The
    excursions see the world through the bending along the rod; the tip
    sees where the rod ends, which is what the goal is judged by. Where
    the excursions leave a direction of theta unobservable (a contact line
    along which an object's offset, its field and the modulus trade off),
    the tip separates them.

The filter (:class:`WorldFilter`)
    The equilibrium is eliminated: at the estimated tau, lambda*(tau, theta)
    solves F = 0 on the branch the robot is on, and the measurement is
    e*(tau, theta) = e(lambda*, tau, theta). Its Jacobian is the total one,
    H = e_theta + e_lambda G with G = d lambda*/d theta = -F_lambda^-1 F_theta,
    and the estimate's own tau uncertainty enters the noise through
    e_tau + e_lambda (-F_lambda^-1 F_tau). theta is a slow random walk.

    Derivatives in theta are forward differences of the compiled ``fx`` (the
    residual and excursions without sensitivities: one cheap call per
    parameter, steps far below the parameters' sigmas and far above
    rounding); the ones in lambda and tau are exact.

The batch refit: the posterior over every reading, relinearised
    A sequential filter linearises each reading once, at the estimate of
    its moment; a contact's first readings are linearised far from the
    truth, and what they contributed stays wrong (measured: the bundled
    bar's parameters end 4-8 sigma off from exact-model readings). So the
    filter keeps a thinned buffer of its readings and refits theta to all
    of them (Levenberg-Marquardt on the prior plus every reading, each
    relinearised at the iterate, its equilibrium solved from the branch
    the robot was on then), warm-started from the sequential estimate. The
    refit's posterior (the Gauss-Newton information at the optimum)
    replaces the sequential one. Its work is cut into chunks of a few
    readings, one chunk per update, so no update costs more than a few
    dozen model calls, and the outcome depends on the reading count, never
    on time. On the same readings the refit ends within 2 sigma
    (``tests/unit/test_world_filter.py``). A refit whose cost at its optimum
    is beyond the chi-square gate of its readings' dimensions explains them
    with no world near the estimate (readings across a fold, or a branch
    the estimate missed): it is dropped, with the kept readings, rather than
    giving its information as a sigma.

Gating: only a single-frame outlier is dropped
    A reading whose NIS exceeds the gate once is held back. When the next
    one fails too, the disagreement is persistent: the world is further from
    the file than its stated uncertainty says, so the covariance is inflated
    (a scalar factor, the least that brings the innovation to the gate) and
    the reading is used. A single spike costs one reading; a wrong world
    moves the estimate.

Observability
    The motion excites some directions of theta and not others (an object
    the rod never touches has no effect on any reading). The filter keeps
    the information the readings gave (sum of H^T R^-1 H) and reports which
    parameters it has excited (information at least the prior's), with
    theta's posterior sigma; the others keep their prior.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.stats import chi2

from crhil.errors import ConfigError
from crhil.estimation.sensors import TipTracker
from crhil.model import StaticsModel
from crhil.model.parameters import OBSTACLE_WIDTH, RobotParameters, World
from crhil.model.rod import ROBOT_WIDTH

# Forward-difference steps: far below the parameters' sigmas, far above the
# compiled model's rounding (excursions ~1e-6 m are resolved to ~1e-15 m).
_POSITION_STEP_M = 1.0e-6
_LOG_STEP = 1.0e-6
# ... and the tip's in lambda [N m, N] and tau [N, N, m] (a moment of 1e-7 N m moves the
# tip of the paper's rod by ~0.1 um).
_TIP_LAMBDA_STEPS = (1.0e-7, 1.0e-7, 1.0e-7, 1.0e-6, 1.0e-6, 1.0e-6)
_TIP_TAU_STEPS = (1.0e-6, 1.0e-6, 1.0e-8)
# The fraction of a tracker reading's lag (tau then minus tau now) left unknown: its age is known
# from its frame's arrival, not the tracker's own latency before it (the emulated one samples a
# plant that runs at 250 Hz; an EM tracker's frame is a few ms old when sent).
_TIP_AGE_UNCERTAINTY = 0.5
# Gauss-Newton iterations of one correction (it stops earlier once theta moves by 1e-3 sigma).
_ITERATIONS = 3
# The widest a persistent disagreement may widen the covariance in one reading (variance
# factor), and the widest any parameter's sigma may become, in prior sigmas.
_MAX_INFLATION = 25.0
_MAX_STD_FACTOR = 5.0
# The refit: readings linearised per update, Levenberg-Marquardt iterations, readings
# kept (thinned to every other one when full), and new readings between refits.
_REFIT_CHUNK = 6
_REFIT_ITERATIONS = 8
_BUFFER_SIZE = 120
_REFIT_AFTER = 8
# A reading enters the buffer when tau moved this far [N, N, m] since the last one kept,
# or after this many readings: readings at one place add little but cost as much.
_BUFFER_SPACING = np.array([0.25, 0.25, 2.5e-4])
_BUFFER_EVERY = 10


# A field may shrink to no less than this multiple of its solid core's radius.
_MIN_FIELD_TO_CORE = 1.05


def _field_radius(field_radius_m: float, radius_m: float, log_scale: float) -> float:
    """The field radius ``log_scale`` describes, kept outside the solid core."""
    return max(field_radius_m * math.exp(log_scale), _MIN_FIELD_TO_CORE * radius_m)


@dataclass(frozen=True, slots=True)
class _Reading:
    tau: np.ndarray
    z: np.ndarray  # the excursions (4,), and the tracker's tip (3,) when the reading has one
    tau_cov: np.ndarray
    lam: np.ndarray
    tip_lag: np.ndarray | None = None  # tau at the tip's reading minus tau [N, N, m]


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldUncertainty:
    """How well the problem file knows the world (one sigma), and how fast it drifts.

    The defaults are physical: an object placed by hand and measured with
    a ruler is known to about 2 mm; a soft phantom's stiffness to about a
    factor of two (log sigma ln 2 / 2, a factor of 2 at two sigma); the
    reach of its field (the model's compliant layer, fitted rather than
    measured) to about 10 %; a backbone's modulus to about 10 % at two sigma (nitinol and spring steel
    vary by that from batch to batch). A problem file states its own in a
    ``[world.uncertainty]`` table.

    Attributes
    ----------
    obstacle_position_std_m
        Offset of each object's centre or axis, per axis [m].
    obstacle_stiffness_log_std
        Log of each object's stiffness scale.
    field_radius_log_std
        Log of each object's field-radius scale. Near one contact, widening
        the field and moving the object along the contact normal give the
        same forces: the readings fix their sum, and the two sigmas say how
        the prior splits it (the solid core moves with the offset only).
    backbone_stiffness_log_std
        Log of the backbone's stiffness scale (E and G).
    position_walk_m_per_sqrt_s, log_walk_per_sqrt_s
        Random-walk rates of the offsets and of the log scales: a phantom
        pushed along, a temperature drift. Small against the priors: the
        world is still, the estimate of it is what moves.
    gate_probability
        A reading whose excursions' NIS exceeds this chi-square quantile
        once is held back (a single-frame outlier).
    excursion_model_std_m
        What the rod model gets wrong in an excursion, beside the encoder's
        noise [m]: the parallel-routing simplification, friction, and the
        linearisation of a contact across one correction. It does not
        average out over readings, so without it the filter claims a sigma
        it has not earned (measured: with the encoder's 1 um alone, the
        parameters of the bundled bar, learnt from exact-model readings,
        end 4-8 sigma off).
    tip_model_std_m
        The same model error seen at the tip, beside the tracker's noise
        [m]. An excursion is the tendon's offset r times the bending
        integrated along the rod, so 5 um of it at r = 8 mm is a bend of
        6e-4 rad, which moves the tip of a 100 mm rod by about half of
        L times that: 30 um.
    """

    obstacle_position_std_m: float = 2.0e-3
    obstacle_stiffness_log_std: float = math.log(2.0) / 2.0
    field_radius_log_std: float = 0.10
    backbone_stiffness_log_std: float = math.log(1.10) / 2.0
    position_walk_m_per_sqrt_s: float = 1.0e-5
    log_walk_per_sqrt_s: float = 1.0e-4
    gate_probability: float = 0.9999
    excursion_model_std_m: float = 5.0e-6
    tip_model_std_m: float = 3.0e-5

    def __post_init__(self) -> None:
        for name in ("excursion_model_std_m", "tip_model_std_m", "obstacle_position_std_m", "obstacle_stiffness_log_std",
                     "field_radius_log_std", "backbone_stiffness_log_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"world.uncertainty.{name} must be a positive number, got {value!r}")
        for name in ("position_walk_m_per_sqrt_s", "log_walk_per_sqrt_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"world.uncertainty.{name} must be a non-negative number, got {value!r}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ConfigError(f"world.uncertainty.gate_probability must lie in (0, 1), got {self.gate_probability!r}")

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__dataclass_fields__}


class WorldParameters:
    """theta's layout for one robot and world: names, priors and the world they make.

    theta = [dx_1, dy_1, dz_1, log k_1 scale, log b_1 scale, ..., log backbone stiffness scale,
    (the tracker's offset x, y, z)]; the tracker's three only with a tracker whose registration
    is uncertain.
    """

    per_obstacle = 5

    def __init__(self, robot: RobotParameters, world: World, uncertainty: WorldUncertainty,
                 tracker: TipTracker | None = None) -> None:
        self.robot = robot
        self.world = world
        self.uncertainty = uncertainty
        names: list[str] = []
        std: list[float] = []
        walk: list[float] = []
        u = uncertainty
        for i, _ in enumerate(world.obstacles):
            names += [f"obstacle{i}.dx_m", f"obstacle{i}.dy_m", f"obstacle{i}.dz_m", f"obstacle{i}.log_stiffness",
                      f"obstacle{i}.log_field_radius"]
            std += [u.obstacle_position_std_m] * 3 + [u.obstacle_stiffness_log_std, u.field_radius_log_std]
            walk += [u.position_walk_m_per_sqrt_s] * 3 + [u.log_walk_per_sqrt_s] * 2
        self.backbone = len(names)
        names.append("backbone.log_stiffness")
        std.append(u.backbone_stiffness_log_std)
        walk.append(u.log_walk_per_sqrt_s)
        # The registration's offset: constant (re-registering is a new run), in theta only when
        # the tracker's file says it is not known exactly.
        self.tracker: slice | None = None
        if tracker is not None and tracker.registration_std_m > 0.0:
            self.tracker = slice(len(names), len(names) + 3)
            names += ["tracker.dx_m", "tracker.dy_m", "tracker.dz_m"]
            std += [tracker.registration_std_m] * 3
            walk += [0.0] * 3
        self.names = tuple(names)
        self.prior_std = np.array(std)
        self.walk = np.array(walk)
        self.steps = np.array([_POSITION_STEP_M if n.endswith("_m") else _LOG_STEP for n in names])

    @property
    def size(self) -> int:
        return len(self.names)

    def world_at(self, theta: np.ndarray) -> tuple[RobotParameters, World]:
        """The robot and world theta describes."""
        theta = np.asarray(theta, dtype=float)
        obstacles = []
        k = self.per_obstacle
        for i, ob in enumerate(self.world.obstacles):
            d = theta[k * i : k * i + 3]
            obstacles.append(replace(
                ob, start_m=tuple(float(v) for v in np.add(ob.start_m, d)),  # type: ignore[arg-type]
                end_m=tuple(float(v) for v in np.add(ob.end_m, d)),  # type: ignore[arg-type]
                stiffness_n_per_m2=ob.stiffness_n_per_m2 * math.exp(float(theta[k * i + 3])),
                field_radius_m=_field_radius(ob.field_radius_m, ob.radius_m, float(theta[k * i + 4]))))
        scale = math.exp(float(theta[self.backbone]))
        robot = replace(self.robot, youngs_modulus_pa=self.robot.youngs_modulus_pa * scale,
                        shear_modulus_pa=self.robot.shear_modulus_pa * scale)
        return robot, replace(self.world, obstacles=tuple(obstacles))

    def params_at(self, base: StaticsModel, theta: np.ndarray) -> np.ndarray:
        """The compiled model's parameter vector for theta (``base.params`` layout): what
        ``StaticsModel.pack`` of ``world_at(theta)`` gives, by index (it runs per derivative column)."""
        theta = np.asarray(theta, dtype=float)
        p = base.params.copy()
        p[0:6] *= math.exp(float(theta[self.backbone]))
        k = self.per_obstacle
        for i, ob in enumerate(self.world.obstacles):
            at = ROBOT_WIDTH + OBSTACLE_WIDTH * i
            d = theta[k * i : k * i + 3]
            p[at : at + 3] += d
            p[at + 3 : at + 6] += d
            p[at + 7] = _field_radius(ob.field_radius_m, ob.radius_m, float(theta[k * i + 4]))
            p[at + 8] *= math.exp(float(theta[k * i + 3]))
        return p

    def describe(self, theta: np.ndarray, std: np.ndarray) -> dict[str, list[float]]:
        """theta and its sigma in readable units: offsets in mm, scales as factors."""
        out: dict[str, list[float]] = {}
        for name, value, sigma in zip(self.names, theta, std, strict=True):
            if name.endswith("log_stiffness"):
                out[name.replace("log_stiffness", "stiffness_scale")] = [math.exp(value), sigma]
            elif name.endswith("log_field_radius"):
                out[name.replace("log_field_radius", "field_radius_scale")] = [math.exp(value), sigma]
            else:
                out[name.replace("_m", "_mm")] = [value * 1e3, sigma * 1e3]
        return out


@dataclass(frozen=True, slots=True)
class WorldUpdate:
    """One world update's outcome.

    Attributes
    ----------
    status
        ``accepted``, ``inflated`` (a persistent disagreement: the covariance
        was widened to take it), ``held`` (a single failed reading, held
        back), ``unexplained`` (a persistent disagreement no world within
        five sigma of the estimate explains: a branch jump or a fault, left
        to the configuration's estimator), ``unsolved`` (no equilibrium at the estimate's tau in the
        estimated world; nothing changed).
    nis
        The reading's NIS at the prediction (the excursions', and the tip's with a tracker reading).
    theta, std
        The estimate and its one-sigma after the update.
    excited
        Per parameter: the readings so far told more about it than its prior did.
    lam
        (6,) lambda*(tau, theta) after the update (on the robot's branch).
    g, phi_lam
        d lambda*/d theta (6, m) and d lambda*/d tau (6, 3) at the last
        linearisation (None when nothing was corrected).
    h
        d e/d theta (4, m), the excursions' along the manifold at fixed tau,
        at the last linearisation (None when nothing was corrected).
    """

    status: str
    nis: float
    theta: np.ndarray
    std: np.ndarray
    excited: np.ndarray
    lam: np.ndarray | None
    g: np.ndarray | None = None
    phi_lam: np.ndarray | None = None
    h: np.ndarray | None = None


class WorldFilter:
    """EKF of the world parameters theta, with the equilibrium eliminated.

    Parameters
    ----------
    model
        The model of the plan's world (the nominal theta = 0).
    uncertainty
        Priors and drift of theta.
    excursion_std_m
        One-sigma of an excursion reading [m] (the estimator's).
    tracker
        The rig's tip tracker, if it has one: its readings are stacked under
        the excursions (``update``'s ``tip_m``).
    """

    def __init__(self, model: StaticsModel, uncertainty: WorldUncertainty | None = None, *,
                 excursion_std_m: float = 1.0e-6, tracker: TipTracker | None = None) -> None:
        self.base = model
        self.uncertainty = uncertainty or WorldUncertainty()
        self.tracker = tracker
        self.layout = WorldParameters(model.robot, model.world, self.uncertainty, tracker)
        self.excursion_std_m = math.hypot(float(excursion_std_m), self.uncertainty.excursion_model_std_m)
        self.tip_std_m = (math.hypot(tracker.noise_std_m, self.uncertainty.tip_model_std_m)
                          if tracker is not None else math.nan)
        m = self.layout.size
        self.theta = np.zeros(m)
        self.p = np.diag(self.layout.prior_std**2)
        self._prior_info = 1.0 / self.layout.prior_std**2
        self._info = np.zeros((m, m))
        # The gate of a reading of the excursions (4), and of the excursions and the tip (7).
        self._gates = {n: float(chi2.ppf(self.uncertainty.gate_probability, n)) for n in (4, 7)}
        self._held = False
        self.model = model
        self.inflations = 0
        self.held = 0
        self.unexplained = 0
        self.reopened = 0
        self.rejected_refits = 0
        self.refits = 0
        self._buffer: list[_Reading] = []
        self._since_kept = 0
        self._refit: Any = None
        self._refit_at = _REFIT_AFTER

    def restart(self) -> None:
        """Back to the prior, every kept reading dropped (the counters stay): the readings so far
        were read on another branch than the robot's, so what they told of the world is void."""
        m = self.layout.size
        self.theta = np.zeros(m)
        self.p = np.diag(self.layout.prior_std**2)
        self._info = np.zeros((m, m))
        self._held = False
        self.model = self.base
        self._buffer = []
        self._since_kept = 0
        self._refit = None
        self._refit_at = _REFIT_AFTER

    def reopen(self) -> None:
        """theta's covariance back to its prior, around the present estimate (a running refit is
        dropped; the kept readings stay for the next one).

        For readings persistently beyond what the estimate allows, on the
        robot's own branch: the estimate was surer than the readings had
        earned. That happens where the motion so far left a direction
        unexcited and the model's error is not white (the excursions of a
        contact along one line fix a combination of an offset, a field and
        the modulus, and 5 um per reading, taken as independent, fixes it
        to a sigma no model that simple earns). Refused, the readings that
        would separate them never enter; reopened, they do, and the next
        refit fits them with the rest.
        """
        self.p = np.diag(self.layout.prior_std**2)
        self._held = False
        self._refit = None
        self._refit_at = len(self._buffer) + _REFIT_AFTER
        self.reopened += 1

    # -- the estimated world -------------------------------------------------
    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.p), 0.0, None))

    def excited(self) -> np.ndarray:
        """Parameters the readings told more about than the prior did (information >= prior's)."""
        return np.diag(self._info) >= self._prior_info

    def _model_at(self, theta: np.ndarray) -> StaticsModel:
        robot, world = self.layout.world_at(theta)
        return StaticsModel(robot, world, n_steps=self.base.layout.n_steps,
                            split_boundaries=self.base.layout.split_boundaries)

    # -- one update ------------------------------------------------------------
    def sensitivities(self, model: StaticsModel, theta: np.ndarray, lam: np.ndarray, tau: np.ndarray):  # type: ignore[no-untyped-def]
        """At an equilibrium (lam, tau) of ``model`` (the world of ``theta``): the excursions and
        their Jacobians.

        Returns (e (4,), H_theta (4, m), H_tau (4, 3), G (6, m), Phi_lambda
        (6, 3)): the excursions, their total derivatives along the manifold
        in theta and in tau, d lambda*/d theta and d lambda*/d tau.
        """
        e, h, h_tau, g, phi_lam, _ = self._jacobians(model, theta, lam, tau, with_tip=False)
        return e, h, h_tau, g, phi_lam

    def _jacobians(self, model: StaticsModel, theta: np.ndarray, lam: np.ndarray, tau: np.ndarray, *,
                   with_tip: bool):  # type: ignore[no-untyped-def]
        """``sensitivities``, and with ``with_tip`` the tip's (tip (3,), T_theta (3, m), T_tau (3, 3)),
        the tracker's offset included in T_theta (its reading is the tip plus the offset)."""
        meas = model.measure(lam, tau)
        f0, e0, t0 = model.fx_with(model.params, lam, tau)  # the same integration's rounding
        f_lam, f_tau = meas.jacobian[:, 0:6], meas.jacobian[:, 6:9]
        e_lam, e_tau = meas.excursion_jacobian[:, 0:6], meas.excursion_jacobian[:, 6:9]
        m = self.layout.size
        f_theta = np.zeros((6, m))
        e_theta = np.zeros((4, m))
        t_theta = np.zeros((3, m))
        offsets = self.layout.tracker
        for j in range(m):
            if offsets is not None and offsets.start <= j < offsets.stop:
                continue  # the registration's offset moves no part of the rod
            step = np.zeros(m)
            step[j] = self.layout.steps[j]
            f_j, e_j, t_j = model.fx_with(self.layout.params_at(self.base, theta + step), lam, tau)
            f_theta[:, j] = (f_j - f0) / step[j]
            e_theta[:, j] = (e_j - e0) / step[j]
            t_theta[:, j] = (t_j - t0) / step[j]
        g = -np.linalg.solve(f_lam, f_theta)
        phi_lam = -np.linalg.solve(f_lam, f_tau)
        h, h_tau = e_theta + e_lam @ g, e_tau + e_lam @ phi_lam
        if not with_tip:
            return meas.tendon_excursions_m, h, h_tau, g, phi_lam, None
        # The tip's partial derivatives in lambda and tau: forward differences of the same
        # integration (steps far below a contact's scale, far above its rounding).
        t_lam = np.empty((3, 6))
        t_tau = np.empty((3, 3))
        for j, step_j in enumerate(_TIP_LAMBDA_STEPS):
            at = np.array(lam, dtype=float)
            at[j] += step_j
            t_lam[:, j] = (model.fx_with(model.params, at, tau)[2] - t0) / step_j
        for j, step_j in enumerate(_TIP_TAU_STEPS):
            at = np.array(tau, dtype=float)
            at[j] += step_j
            t_tau[:, j] = (model.fx_with(model.params, lam, at)[2] - t0) / step_j
        t_total = t_theta + t_lam @ g
        if offsets is not None:
            t_total[:, offsets] += np.eye(3)
        tip = (meas.tip_position_m, t_total, t_tau + t_lam @ phi_lam)
        return meas.tendon_excursions_m, h, h_tau, g, phi_lam, tip

    def _predicted(self, model: StaticsModel, theta: np.ndarray, lam: np.ndarray, tau: np.ndarray,
                   tau_cov: np.ndarray, with_tip: bool,
                   tip_lag: np.ndarray | None = None):  # type: ignore[no-untyped-def]
        """The reading's prediction, its Jacobian in theta and its noise (the sensors' and tau's):
        (prediction, H, R, g, phi_lam, H of the excursions alone).

        ``tip_lag`` is tau at the tip's reading minus ``tau``: the tip moved on
        since (a moving rod's tip at 40 Hz is millimetres in a frame), so the
        prediction is taken back along d tip*/d tau, and what the reading's
        age leaves unknown (``_TIP_AGE_UNCERTAINTY``) is noise.
        """
        e, h_e, h_tau, g, phi_lam, tip = self._jacobians(model, theta, lam, tau, with_tip=with_tip)
        if tip is None:
            r = np.eye(4) * self.excursion_std_m**2 + h_tau @ tau_cov @ h_tau.T
            return e, h_e, r, g, phi_lam, h_e
        t, t_theta, t_tau = tip
        offsets = self.layout.tracker
        offset = theta[offsets] if offsets is not None else np.zeros(3)
        lag = np.zeros(3) if tip_lag is None else np.asarray(tip_lag, dtype=float)
        pred = np.concatenate([e, t + offset + t_tau @ lag])
        h = np.vstack([h_e, t_theta])
        h_tau_all = np.vstack([h_tau, t_tau])
        noise = np.concatenate([np.full(4, self.excursion_std_m**2), np.full(3, self.tip_std_m**2)])
        r = np.diag(noise) + h_tau_all @ tau_cov @ h_tau_all.T
        moved = t_tau @ (lag * _TIP_AGE_UNCERTAINTY)
        r[4:, 4:] += np.outer(moved, moved)
        return pred, h, r, g, phi_lam, h_e

    def update(self, lam_guess: np.ndarray, tau: np.ndarray, tau_cov: np.ndarray,
               excursion_m: np.ndarray, dt_s: float, tip_m: np.ndarray | None = None,
               tip_lag: np.ndarray | None = None) -> WorldUpdate:
        """Predict theta over ``dt_s``, then correct it with one reading of the excursions (and of
        the tracker's tip, ``tip_m`` [m], read when tau was ``tau + tip_lag``, when the rig has a
        tracker).

        The correction is iterated (Gauss-Newton on this reading and the
        prior, relinearised at each iterate): a contact makes the
        excursions strongly nonlinear in an object's offset, and one linear
        step from a wide prior overshoots and then claims a sigma it has
        not earned.
        """
        self._advance_refit()
        self.p = self.p + np.diag((self.layout.walk**2) * dt_s)
        with_tip = tip_m is not None and self.tracker is not None
        z = np.asarray(excursion_m, dtype=float)
        if with_tip:
            z = np.concatenate([z, np.asarray(tip_m, dtype=float)])
        gate = self._gates[len(z)]
        prior, theta_i = self.theta.copy(), self.theta.copy()
        model, lam = self.model, np.asarray(lam_guess, dtype=float)
        status, nis = "accepted", math.nan
        k = h = r = h_e = None
        for iteration in range(_ITERATIONS):
            eq = model.solve(tau, lam)
            if not eq.converged:
                if iteration == 0:
                    return WorldUpdate("unsolved", math.nan, self.theta.copy(), self.std, self.excited(), None)
                break
            lam = eq.lam
            e, h_i, r_i, g, phi_lam, h_e_i = self._predicted(model, theta_i, lam, tau, tau_cov, with_tip, tip_lag)
            y = z - e - h_i @ (prior - theta_i)
            hph = h_i @ self.p @ h_i.T
            if iteration == 0:
                nis = float(y @ np.linalg.solve(hph + r_i, y))
                if nis > gate:
                    if not self._held:
                        self._held = True
                        self.held += 1
                        return WorldUpdate("held", nis, self.theta.copy(), self.std, self.excited(), lam)
                    # Persistent: the world is further off than the covariance says. Widen
                    # it along what this reading sees only (P H^T (H P H^T)^-1 H P scaled):
                    # the directions it does not see keep their sigma.
                    a = _inflation(hph, r_i, y, gate)
                    if a > _MAX_INFLATION:
                        # Not a world a few sigma off its file: a branch jump or a fault,
                        # which the configuration's estimator answers (relocalisation).
                        self._held = False
                        self.unexplained += 1
                        return WorldUpdate("unexplained", nis, self.theta.copy(), self.std, self.excited(), lam)
                    ph = self.p @ h_i.T
                    # (H P H^T has rank < 4: opposite tendons' excursions move together.)
                    self.p = self.p + (a - 1.0) * ph @ np.linalg.pinv(hph, rcond=1e-12, hermitian=True) @ ph.T
                    self.p = 0.5 * (self.p + self.p.T)
                    self.inflations += 1
                    status = "inflated"
                    hph = h_i @ self.p @ h_i.T
            k = np.linalg.solve(hph + r_i, h_i @ self.p).T
            h, r, h_e = h_i, r_i, h_e_i
            step = k @ y
            # A trust region: one reading moves no parameter by more than its prior sigma
            # (the linearisation of a contact holds about that far).
            step *= min(1.0, float(np.min(self.layout.prior_std / np.maximum(np.abs(step), 1e-300))))
            new = prior + step
            done = np.all(np.abs(new - theta_i) <= 1e-3 * self.layout.prior_std)
            theta_i = new
            model = self._model_at(theta_i)
            if done:
                break
        self._held = False
        assert k is not None and h is not None and r is not None
        self.theta = theta_i
        ikh = np.eye(self.layout.size) - k @ h
        self.p = ikh @ self.p @ ikh.T + k @ r @ k.T
        self.p = 0.5 * (self.p + self.p.T)
        # No parameter is less known than _MAX_STD_FACTOR prior sigmas (inflations add up).
        cap = _MAX_STD_FACTOR * self.layout.prior_std
        shrink = np.minimum(1.0, cap / np.maximum(self.std, 1e-300))
        self.p = self.p * np.outer(shrink, shrink)
        self._info += h.T @ np.linalg.solve(r, h)
        self.model = model
        self._keep(tau, z, tau_cov, lam, tip_lag if with_tip else None)
        moved = model.solve(tau, lam)
        return WorldUpdate(status, nis, self.theta.copy(), self.std, self.excited(),
                           moved.lam if moved.converged else None, g, phi_lam, h_e)

    # -- the batch refit -------------------------------------------------------
    def _keep(self, tau: np.ndarray, z: np.ndarray, tau_cov: np.ndarray, lam: np.ndarray,
              tip_lag: np.ndarray | None = None) -> None:
        """Buffer a used reading for the refit (thinned: see ``_BUFFER_SPACING``)."""
        self._since_kept += 1
        if (self._buffer and self._since_kept < _BUFFER_EVERY
                and np.all(np.abs(tau - self._buffer[-1].tau) < _BUFFER_SPACING)):
            return
        self._since_kept = 0
        self._buffer.append(_Reading(np.array(tau, dtype=float), z.copy(), np.array(tau_cov), np.array(lam),
                                     None if tip_lag is None else np.array(tip_lag, dtype=float)))
        if len(self._buffer) > _BUFFER_SIZE:
            self._buffer = self._buffer[::2] + ([self._buffer[-1]] if len(self._buffer) % 2 == 0 else [])

    def _advance_refit(self) -> None:
        """One chunk of the running refit; a finished one replaces theta and its covariance."""
        if self._refit is None:
            if len(self._buffer) < self._refit_at:
                return
            self._refit = self._refit_steps(list(self._buffer))
            self._refit_at = len(self._buffer) + _REFIT_AFTER
        try:
            next(self._refit)
        except StopIteration as done:
            self._refit = None
            if done.value is None:
                return
            theta, info, cost, dof = done.value
            if cost > float(chi2.ppf(self.uncertainty.gate_probability, dof)):
                # No world near the estimate explains the kept readings together (they span a
                # branch change the estimate missed, or a fold): the fit's information would be
                # a sigma it has not earned. The sequential estimate goes on; the buffer starts
                # again from the newest reading.
                self.rejected_refits += 1
                self._buffer = self._buffer[-1:]
                self._refit_at = len(self._buffer) + _REFIT_AFTER
                return
            p = np.linalg.inv(info)
            self.theta = theta
            self.p = 0.5 * (p + p.T)
            self._info = info - np.diag(self._prior_info)
            self.model = self._model_at(theta)
            self.refits += 1

    def _refit_steps(self, buffer: list[_Reading]) -> Generator[None, None, tuple[np.ndarray, np.ndarray, float, int] | None]:
        """Levenberg-Marquardt on the prior and ``buffer`` from the current theta; yields between chunks."""
        theta = self.theta.copy()
        lams = [r.lam for r in buffer]
        lin = yield from self._linearize(theta, buffer, lams)
        if lin is None:
            return None
        a, b, cost, lams = lin
        mu = 1e-3
        for _ in range(_REFIT_ITERATIONS):
            step = np.linalg.solve(a + mu * np.diag(np.diag(a)), b)
            trial = yield from self._linearize(theta + step, buffer, lams)
            if trial is not None and trial[2] < cost:
                theta = theta + step
                a, b, cost, lams = trial
                mu = max(mu / 10.0, 1e-9)
                if np.all(np.abs(step) <= 1e-3 * self.layout.prior_std):
                    break
            else:
                mu *= 10.0
        # The prior counts as the parameters' own pseudo-readings.
        return theta, a, cost, sum(len(r.z) for r in buffer) + self.layout.size

    def _linearize(self, theta: np.ndarray, buffer: list[_Reading], lams: list[np.ndarray]):  # type: ignore[no-untyped-def]
        """Information, gradient and cost of the prior plus ``buffer`` at theta (None: a reading's
        equilibrium is lost there); yields every ``_REFIT_CHUNK`` readings."""
        prior_info = np.diag(self._prior_info)
        a = prior_info.copy()
        b = -prior_info @ theta
        cost = float(theta @ prior_info @ theta)
        model = self._model_at(theta)
        solved = []
        for i, reading in enumerate(buffer):
            eq = model.solve(reading.tau, lams[i])
            if not eq.converged:
                return None
            e, h, r, _, _, _ = self._predicted(model, theta, eq.lam, reading.tau, reading.tau_cov,
                                               len(reading.z) > 4, reading.tip_lag)
            r_inv = np.linalg.inv(r)
            res = reading.z - e
            a += h.T @ r_inv @ h
            b += h.T @ r_inv @ res
            cost += float(res @ r_inv @ res)
            solved.append(eq.lam)
            if (i + 1) % _REFIT_CHUNK == 0:
                yield
        return a, b, cost, solved

    def tip(self, lam: np.ndarray, tau: np.ndarray, tau_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The tip at the equilibrium near (lam, tau) in the estimated world, and its covariance (3, 3).

        The covariance carries theta's and tau's: the tip moves with both
        along the manifold (d tip = tip_lambda d lambda* + tip_theta d theta + ...).
        """
        model = self.model
        eq = model.solve(tau, lam)
        if not eq.converged:
            return None
        tip0 = eq.tip_position_m
        m = self.layout.size
        j_theta = np.zeros((3, m))
        offsets = self.layout.tracker
        for j in range(m):
            if offsets is not None and offsets.start <= j < offsets.stop:
                continue  # the tracker's registration moves the readings, not the robot's tip
            step = np.zeros(m)
            step[j] = self.layout.steps[j] * 10.0
            other = self._model_at(self.theta + step).solve(tau, eq.lam, tolerance_n=1e-12)
            j_theta[:, j] = (other.tip_position_m - tip0) / step[j]
        j_tau = np.empty((3, 3))
        for j, h in enumerate((1e-4, 1e-4, 1e-7)):
            t = np.array(tau, dtype=float)
            t[j] += h if t[j] + h <= model.robot.tau_upper[j] else -h
            other = model.solve(t, eq.lam, tolerance_n=1e-12)
            j_tau[:, j] = (other.tip_position_m - tip0) / (t[j] - tau[j])
        cov = j_theta @ self.p @ j_theta.T + j_tau @ tau_cov @ j_tau.T
        return tip0, cov


def _inflation(hph: np.ndarray, r: np.ndarray, y: np.ndarray, gate: float) -> float:
    """The least factor 1 <= a <= ``_MAX_INFLATION`` with y^T (a HPH^T + R)^-1 y <= gate (bisection
    on log a); inf when even the largest does not bring the innovation to the gate."""
    def nis(a: float) -> float:
        return float(y @ np.linalg.solve(a * hph + r, y))

    if nis(_MAX_INFLATION) > gate:
        return math.inf  # beyond what a world near the estimate explains: not searched further
    lo, hi = 1.0, _MAX_INFLATION
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        if nis(mid) > gate:
            lo = mid
        else:
            hi = mid
    return hi


# Passes of ``free_where_observed``: each shrinks the solids the robot's shape still touches.
_FREE_PASSES = 3


def free_where_observed(model: StaticsModel, eq: Any, margin_m: float) -> tuple[StaticsModel, float]:
    """The estimated world with no solid core where the robot is seen to be: (model, largest shrink [m]).

    The estimated world can put the robot's own measured shape inside a
    core, for two reasons. The object is softer or nearer than its file
    says, and the robot following the plan has already pressed into it
    (the real object's field yields; the core is the planner's keep-out, no
    force of its own). Or the core's place is off: the readings fix a
    field's force near a contact, and an object moved along the contact
    normal with its field narrowed by as much gives the same forces. Either
    way the robot is where it is, and a planner refusing every start inside
    a core would leave it there. Each core the shape ``eq`` comes within
    ``margin_m`` of is shrunk until the shape clears it by ``margin_m``: a
    plan from here may not go deeper into any core than the robot already
    is. The fields, and so the statics, are the estimate's; only the
    collision test changes. ``model`` itself is returned when the shape
    already clears every core by the margin.
    """
    world = model.world
    shrink = [0.0] * len(world.obstacles)
    current = model
    for _ in range(_FREE_PASSES):
        here = current.solve(np.asarray(eq.tau, dtype=float), np.asarray(eq.lam, dtype=float))
        if not here.converged or here.clearance_m >= margin_m:
            break
        nodes = current.backbone_m(here)
        moved = False
        for i, ob in enumerate(current.world.obstacles):
            a, b = np.asarray(ob.start_m, dtype=float), np.asarray(ob.end_m, dtype=float)
            ab = b - a
            t = np.clip((nodes - a) @ ab / max(float(ab @ ab), 1e-30), 0.0, 1.0)
            gap = float(np.min(np.linalg.norm(nodes - (a + t[:, None] * ab), axis=1))) - ob.radius_m
            # The nodes' gap, or the solver's (it also tests between nodes) where this core is the nearest.
            gap = min(gap, here.clearance_m) if gap <= here.clearance_m + margin_m else gap
            if gap < margin_m:
                shrink[i] = min(world.obstacles[i].radius_m, shrink[i] + (margin_m - gap))
                moved = True
        if not moved:
            break
        obstacles = tuple(replace(ob, radius_m=max(0.0, ob.radius_m - s)) for ob, s in zip(world.obstacles, shrink,
                                                                                       strict=True))
        current = StaticsModel(model.robot, replace(world, obstacles=obstacles), n_steps=model.layout.n_steps,
                               split_boundaries=model.layout.split_boundaries)
    return current, max(shrink, default=0.0)
