"""The configuration and the world, estimated together.

:class:`JointEstimator` runs the manifold EKF of (lambda, tau)
(:class:`crhil.estimation.ManifoldEstimator`) at the estimator's rate and
the world filter (:class:`crhil.estimation.world.WorldFilter`) every
``world_every``-th update, on the same readings:

- the EKF tracks tau and the branch, flags stuck channels and relocalises
  as before, in the estimated world;
- the world filter takes the excursions the EKF's gate may have refused
  (in a world off its file, they are the evidence) and moves theta;
- after each world correction the EKF continues in the new world from the
  equilibrium there, with the covariance the world and tau's sigma give
  lambda: Cov(lambda) = G P_theta G^T + Phi P_tau Phi^T (G = d lambda*/d theta,
  Phi = d lambda*/d tau), so lambda's sigma carries what is not known of
  the world instead of the file's certainty.

With a tip tracker, a world correction waits (at most one more world
period) for the update that brings a tracker reading, so the tip and the
tau it is paired with are of one instant, and the reading is stacked
under the excursions.

The world update costs (m + 1) compiled ``measure`` calls per Gauss-Newton
iteration (m parameters, about 1-4 ms on this machine): at 10 Hz it is a
few per cent of one core, off the control cycle in the supervisor. The
EKF's update stays what it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from crhil.errors import CrhilError
from crhil.estimation.ekf import ManifoldEstimator
from crhil.estimation.result import EstimatorUpdate
from crhil.estimation.sensors import SensorReading, TipTracker
from crhil.estimation.world import WorldFilter, WorldUncertainty, WorldUpdate
from crhil.model import StaticsModel
from crhil.model.branches import equilibria_at
from crhil.model.stability import Check

# World corrections per second: the world is still, its estimate needs motion
# between readings more than it needs many readings at one place.
WORLD_RATE_HZ = 10.0
# World readings refused in a row (held or beyond any nearby world) after which, with no other
# branch fitting them better, the world's covariance is reopened (``WorldFilter.reopen``): two
# refusals of each kind, 0.4 s at the world's rate.
_REOPEN_AFTER = 4
# Opposite encoders flagged within this long of each other are the model's error [s]: the stuck
# test of the second may end a few updates after the first's.
_PAIR_WINDOW_S = 0.5
# Encoders of opposite tendons (0 and 180 degrees, 90 and 270 degrees).
_OPPOSITE_ENCODERS = (("encoder_0", "encoder_2"), ("encoder_1", "encoder_3"))


@dataclass(frozen=True, slots=True)
class WorldEstimate:
    """The world filter's state after an update, as the run log and the monitor see it.

    Attributes
    ----------
    status, nis
        The last correction's outcome (``WorldUpdate.status``) and its NIS.
    theta, std
        theta and its one-sigma (:class:`crhil.estimation.world.WorldParameters` order).
    names
        The parameters' names.
    excited
        The names of the parameters the readings told more about than the prior did.
    readable
        theta and sigma in mm and as stiffness factors.
    inflations, held, reopened
        Persistent disagreements taken (covariance widened), single-frame outliers dropped, and
        the times the covariance was reopened to its prior (readings beyond any world the
        estimate allowed, on the robot's branch).
    rejected_refits
        Batch refits dropped because no world near the estimate explained their readings.
    model
        The statics model of the estimated world (not logged).
    updates
        World corrections so far.
    """

    status: str
    nis: float
    theta: np.ndarray
    std: np.ndarray
    names: tuple[str, ...]
    excited: tuple[str, ...]
    readable: dict[str, list[float]]
    inflations: int
    held: int
    model: StaticsModel
    updates: int
    reopened: int = 0
    rejected_refits: int = 0


class JointEstimator:
    """The EKF of (lambda, tau) in a world the world filter estimates beside it.

    Parameters
    ----------
    model
        The plan's model (the file's world: theta = 0).
    ekf
        The configuration's EKF on ``model``.
    uncertainty
        The world's priors (None: :class:`WorldUncertainty`'s physical defaults).
    world_every
        A world correction every this many EKF updates (None: ``WORLD_RATE_HZ``).
    seeds
        lambdas on the branches the robot may be on (the plan's waypoints):
        where the world filter finds readings no nearby world explains, the
        robot is on another branch than the estimate, and these seed the
        search for it at the measured tau, in the estimated world.
    check
        Which equilibria that search may move to (None: the energy check).
    tracker
        The rig's tip tracker, if it has one (its readings come in
        ``SensorReading.tip_position_m``).
    """

    def __init__(self, model: StaticsModel, ekf: ManifoldEstimator, *,
                 uncertainty: WorldUncertainty | None = None, world_every: int | None = None,
                 seeds: tuple[np.ndarray, ...] = (), check: Check | None = None,
                 tracker: TipTracker | None = None) -> None:
        self.ekf = ekf
        self.check = Check(explain=False) if check is None else check
        self._seeds = tuple(np.asarray(s, dtype=float) for s in seeds)
        self._unexplained = 0
        self.withdrawn_flags = 0
        self._flagged_at: dict[str, int] = {}  # encoder -> the EKF update that flagged it
        self._pair_window = max(1, round(_PAIR_WINDOW_S / ekf.dt_s))
        self.world = WorldFilter(model, uncertainty, excursion_std_m=ekf.config.excursion_std_m, tracker=tracker)
        self.tracker = tracker
        self._last_world = 0  # the update of the last world correction (with a tracker)
        self.tip_readings = 0  # tracker readings stacked into world corrections
        self.world_every = (max(1, round(1.0 / (WORLD_RATE_HZ * ekf.dt_s))) if world_every is None
                            else int(world_every))
        cfg = ekf.config
        # Two load cells per differential tension, one encoder for the length.
        self._tau_cov = np.diag([2.0 * cfg.tension_std_n**2] * 2 + [cfg.length_std_m**2])
        self._floor = np.diag([cfg.residual_moment_std_nm**2] * 3 + [cfg.residual_force_std_n**2] * 3)
        self._tau: np.ndarray | None = None  # tau from the load cells and the length encoder alone
        self._tau_r = np.diag(self._tau_cov).copy()
        self._tau_var = self._tau_r.copy()
        self._tau_r_list = self._tau_r.tolist()
        self._drive_floor = ekf.drive_std(np.zeros(3)).tolist()  # the drives' sigma at rest
        self._drive_fraction = float(cfg.drive_rate_fraction)
        self._tau_gate = float(chi2.ppf(cfg.gate_probability, 3))
        self._count = 0
        self._updates = 0
        self._last: WorldEstimate | None = None
        self._g: np.ndarray | None = None  # d lambda*/d theta at the last world correction
        self._share: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (G, P_theta, G P_theta G^T)
        # The EKF fuses the excursions as far as the world's uncertainty leaves them known.
        x = ekf.x
        self._weigh_excursions_at(x[:6], x[6:])

    # The EKF's interface, for the executor and the benches.
    @property
    def model(self) -> StaticsModel:
        return self.world.model

    @property
    def x(self) -> np.ndarray:
        return self.ekf.x

    @property
    def covariance(self) -> np.ndarray:
        return self.ekf.covariance

    @property
    def flagged(self) -> tuple[str, ...]:
        return self.ekf.flagged

    @property
    def last(self) -> EstimatorUpdate | None:
        return self.ekf.last

    @property
    def world_estimate(self) -> WorldEstimate | None:
        return self._last

    def update(self, reading: SensorReading, commanded_delta_tau: np.ndarray) -> EstimatorUpdate:
        """The EKF's update; every ``world_every``-th, a world correction after it."""
        update = self.ekf.update(reading, commanded_delta_tau)
        update = self._model_not_sensors(update)
        if update.relocalized:
            self._restart_world(update.lam, update.tau)
        self._count += 1
        exc = np.asarray(reading.excursion_m, dtype=float)
        usable = (np.all(np.isfinite(exc)) and not any(name.startswith("excursion") for name in update.flagged))
        tensions = np.asarray(reading.tension_n, dtype=float)
        measured = np.all(np.isfinite(tensions)) and math.isfinite(reading.length_m)
        if measured:
            self._filter_tau(tensions, reading.length_m, np.asarray(commanded_delta_tau, dtype=float),
                             update.flagged)
        usable = usable and measured
        tip = reading.tip_position_m if self.tracker is not None else None
        if self.tracker is None:
            due = self._count % self.world_every == 0
        else:
            # Wait for a tracker reading, so that the tip and tau are of one instant; a tracker
            # gone silent delays the world by one period, then it goes on without the tip.
            since = self._count - self._last_world
            due = since >= self.world_every and (tip is not None or since >= 2 * self.world_every)
        if due and usable and self._tau is not None:
            self._last_world = self._count
            # tau as the load cells and the encoder read it, filtered, not the EKF's: the
            # EKF fuses the excursions too, and in a world off its file they drag its
            # tau (by ~1 N measured) to explain what only the world can.
            tau = np.clip(self._tau, self.ekf.model.robot.tau_lower, self.ekf.model.robot.tau_upper)
            tau_cov = np.diag(self._tau_var)
            try:
                # tau when the tip was read: the drives follow the commanded change (its rate
                # over this update) the reading's age back.
                lag = (-np.asarray(commanded_delta_tau, dtype=float) * (reading.tip_age_s / self.ekf.dt_s)
                       if tip is not None else None)
                w = self.world.update(update.lam, tau, tau_cov, exc, self.world_every * self.ekf.dt_s, tip_m=tip,
                                      tip_lag=lag)
                self.tip_readings += tip is not None
            except (np.linalg.LinAlgError, CrhilError) as exc_:
                # The world's estimate is an aid: a reading it cannot take leaves the EKF running.
                w = WorldUpdate(f"failed ({type(exc_).__name__})", math.nan, self.world.theta.copy(),
                                self.world.std, self.world.excited(), None)
            self._updates += 1
            # Readings refused in a row, one of them beyond any world near the estimate.
            self._unexplained = self._unexplained + 1 if w.status in ("held", "unexplained") else 0
            if self._unexplained >= 2 and w.status == "unexplained":
                moved = self._other_branch(update, tau, tau_cov, exc, tip)
                if moved is not None:
                    self._unexplained = 0
                    self._restart_world(moved.lam, moved.tau)
                    self._last = self._estimate(w)
                    return replace(moved, world=self._last)
                if self._unexplained >= _REOPEN_AFTER:
                    # The robot is on the estimate's branch and the world is not what the
                    # estimate says, more surely than its covariance allows: reopen it.
                    self.world.reopen()
                    self._unexplained = 0
            if w.status in ("accepted", "inflated") and w.lam is not None and w.g is not None:
                cov = self._covariance(w, tau_cov)
                self.ekf.use_world(self.world.model, lam=w.lam, tau=tau, covariance=cov)
                self._g = w.g
                self._weigh_excursions(w.h)
                self._last = self._estimate(w)
                return replace(update, lam=w.lam.copy(), tau=tau, covariance=cov, world=self._last)
            self._last = self._estimate(w)
        if self._last is None:
            return update
        # Between world corrections the EKF fuses the excursions as if its world were exact;
        # what the world is not known to still moves lambda: G P_theta G^T beside its own.
        cov = update.covariance.copy()
        if self._g is not None:
            cov[:6, :6] += self._world_share()
        return replace(update, covariance=cov, world=self._last)

    def _world_share(self) -> np.ndarray:
        """G P_theta G^T: what the world's uncertainty adds to lambda's covariance. theta's
        covariance and G change only at a world correction (both are replaced, never written in
        place), so it is computed once per correction, not on every EKF update."""
        g, p = self._g, self.world.p
        cached = self._share
        if cached is None or cached[0] is not g or cached[1] is not p:
            assert g is not None
            cached = self._share = (g, p, g @ p @ g.T)
        return cached[2]

    def _filter_tau(self, tensions: np.ndarray, length_m: float, dtau: np.ndarray,
                    flagged: tuple[str, ...] = ()) -> None:
        """tau from the load cells and the length encoder alone: the EKF's drive model
        (the commanded change, its tracking noise) and its readings, without the excursions.

        A single reading's tau is 0.07 N off (two load cells); filtered over
        the run it is known to the drives' tracking noise, and lambda*(tau)
        in the estimated world is as precise as the EKF's.
        """
        t = tensions
        z = (float(t[0]) - float(t[2]), float(t[1]) - float(t[3]), float(length_m))  # net_actuation
        # A channel the EKF flagged (stuck) reads nothing: its pair's tau is predicted only.
        read = (True, True, True) if not flagged else (
            *(not any(f"load_cell_{i}" in flagged for i in pair) for pair in ((0, 2), (1, 3))),
            "length" not in flagged)
        if self._tau is None:
            self._tau, self._tau_var = np.array(z), self._tau_r.copy()
            return
        # The three are independent (their readings, drives and prior are), so the
        # Kalman filter is three scalar ones (on floats: 3-vectors cost numpy more than the sums).
        tau, var, y, s = [], [], [], []
        spike = 0.0
        for i, (t_i, v_i, r_i, d_i, f_i) in enumerate(zip(self._tau.tolist(), self._tau_var.tolist(),
                                                           self._tau_r_list, dtau.tolist(), self._drive_floor, strict=True)):
            t_i += d_i
            v_i += (f_i + self._drive_fraction * abs(d_i)) ** 2  # ManifoldEstimator.drive_std
            y_i = z[i] - t_i if read[i] else 0.0
            s_i = v_i + r_i
            spike += y_i * y_i / s_i
            tau.append(t_i)
            var.append(v_i)
            y.append(y_i)
            s.append(s_i)
        if spike > self._tau_gate:  # a single-frame spike: predict only
            self._tau, self._tau_var = np.array(tau), np.array(var)
            return
        k = [v_i / s_i for v_i, s_i in zip(var, s, strict=True)]
        self._tau = np.array([t_i + k_i * y_i for t_i, k_i, y_i in zip(tau, k, y, strict=True)])
        self._tau_var = np.array([(1.0 - k_i) * v_i for k_i, v_i in zip(k, var, strict=True)])

    def _model_not_sensors(self, update: EstimatorUpdate) -> EstimatorUpdate:
        """Opposite tendons' encoders found stuck together: the model's error, not two faults.

        The stuck test flags a channel that stood still while the model
        said it moved. Opposite tendons' excursions move together (one
        bending sign each), so when the model's world is off, both of a pair
        "stand still" at once against it (their stuck tests may end a few
        updates apart); two independent encoders sticking within half a
        second of each other is no physical fault. Those flags are withdrawn
        (the first when the second comes); the world filter takes the
        readings as evidence instead.
        """
        now = self._count
        for name in update.newly_flagged:
            self._flagged_at[name] = now
        # Both of a pair flagged within _PAIR_WINDOW_S, the second just now.
        newly = set(update.newly_flagged)
        withdrawn = [name for pair in _OPPOSITE_ENCODERS
                     if newly & set(pair) and all(now - self._flagged_at.get(n, -10**9) <= self._pair_window for n in pair)
                     for name in pair]
        if not withdrawn:
            return update
        for name in withdrawn:
            self._flagged_at.pop(name, None)
        self.ekf.unflag(withdrawn)
        self.withdrawn_flags += len(withdrawn)
        return replace(update, flagged=tuple(n for n in update.flagged if n not in withdrawn),
                       newly_flagged=tuple(n for n in update.newly_flagged if n not in withdrawn),
                       withdrawn=tuple(n for n in withdrawn if n not in update.newly_flagged))

    def _other_branch(self, update: EstimatorUpdate, tau: np.ndarray, tau_cov: np.ndarray,
                      exc: np.ndarray, tip: np.ndarray | None = None) -> EstimatorUpdate | None:
        """The usable equilibrium at the measured tau, in the estimated world, whose excursions (and
        tip, with a tracker reading) fit the reading best, if it is not the estimate's: the EKF
        restarts there (relocalised)."""
        model = self.world.model
        sigma = self.world.excursion_std_m
        found = equilibria_at(model, tau, [update.lam, None, *self._seeds], self.check)
        if not found:
            return None
        tip_sigma = offset = None
        if tip is not None and self.tracker is not None:
            tip_sigma = math.hypot(self.world.tip_std_m, self.tracker.registration_std_m)
            offsets = self.world.layout.tracker
            offset = self.world.theta[offsets] if offsets is not None else np.zeros(3)

        def misfit_of(eq: object) -> float:
            meas = model.measure(eq.lam, tau)  # type: ignore[attr-defined]
            value = float(np.sum(((exc - meas.tendon_excursions_m) / sigma) ** 2))
            if tip_sigma is not None:
                value += float(np.sum(((tip - meas.tip_position_m - offset) / tip_sigma) ** 2))
            return value

        misfit = {k: misfit_of(eq) for k, eq in found.items()}
        best_k = min(misfit, key=misfit.__getitem__)
        current = misfit.get(0, math.inf)
        if misfit[best_k] >= 0.25 * current:
            return None
        best = (misfit[best_k], found[best_k])
        eq = best[1]
        e, h, h_tau, g, phi_lam = self.world.sensitivities(model, self.world.theta, eq.lam, tau)
        w = WorldUpdate("relocalized", math.nan, self.world.theta.copy(), self.world.std, self.world.excited(),
                        eq.lam, g, phi_lam)
        cov = self._covariance(w, tau_cov)
        self.ekf.use_world(model, lam=eq.lam, tau=tau, covariance=cov)
        self._g = g
        self._weigh_excursions(h)
        # The EKF restarted there (its last update is gone with its state): this update, moved.
        return replace(update, lam=eq.lam.copy(), tau=tau.copy(), covariance=cov, relocalized=True)

    def _restart_world(self, lam: np.ndarray, tau: np.ndarray) -> None:
        """The estimate moved to another branch: the world's readings so far were read on the
        wrong one, so the world filter starts again from its prior, and the EKF in the file's world."""
        self.world.restart()
        self._g = None
        self._unexplained = 0
        ekf = self.ekf
        if ekf.model is not self.world.model:
            # lam is the equilibrium of the world the estimate leaves: on the same branch in the
            # file's world it is another lambda, and the EKF's constraint would otherwise drag
            # tau (by newtons, measured) to make the old one fit.
            eq = self.world.model.solve(np.clip(tau, self.world.model.robot.tau_lower,
                                                self.world.model.robot.tau_upper), lam)
            ekf.use_world(self.world.model, lam=eq.lam if eq.converged else lam, tau=tau,
                          covariance=ekf.covariance)
        self._weigh_excursions_at(lam, tau)

    def _weigh_excursions_at(self, lam: np.ndarray, tau: np.ndarray) -> None:
        """``_weigh_excursions`` with the excursions' d e/d theta at (lam, tau) in the estimated world."""
        try:
            _, h, _, _, _ = self.world.sensitivities(self.world.model, self.world.theta, lam, tau)
        except (np.linalg.LinAlgError, CrhilError):
            h = None
        self._weigh_excursions(h)

    def _weigh_excursions(self, h: np.ndarray | None) -> None:
        """The EKF's excursion sigma: the encoder's, the model's own error, and what theta's
        covariance leaves of the excursions the model predicts (h P_theta h^T, ``h`` = d e/d theta).

        It is one reading's: the EKF's gate decides with it whether a
        reading fits this branch (a wrong branch is millimetres off, beyond
        a few sigma of even the prior world), and the world correction every
        ``world_every`` updates resets what the readings between told of
        theta's part twice.
        """
        if h is None:
            return
        from_world = np.clip(np.einsum("ij,jk,ik->i", h, self.world.p, h), 0.0, None)
        own = self.ekf.config.excursion_std_m**2 + self.world.uncertainty.excursion_model_std_m**2
        self.ekf.set_excursion_std(np.sqrt(own + from_world))

    def _covariance(self, w: WorldUpdate, tau_cov: np.ndarray) -> np.ndarray:
        """Cov(lambda*, tau) of the equilibrium at tau in the world: from theta's and tau's."""
        assert w.g is not None and w.phi_lam is not None
        cov = np.zeros((9, 9))
        cross = w.phi_lam @ tau_cov
        cov[:6, :6] = w.g @ self.world.p @ w.g.T + cross @ w.phi_lam.T + self._floor
        cov[:6, 6:] = cross
        cov[6:, :6] = cross.T
        cov[6:, 6:] = tau_cov
        return 0.5 * (cov + cov.T)

    def _estimate(self, w: WorldUpdate) -> WorldEstimate:
        names = self.world.layout.names
        return WorldEstimate(
            status=w.status, nis=w.nis, theta=w.theta, std=w.std, names=names,
            excited=tuple(n for n, e in zip(names, w.excited, strict=True) if e),
            readable=self.world.layout.describe(w.theta, w.std),
            inflations=self.world.inflations, held=self.world.held, model=self.world.model,
            updates=self._updates, reopened=self.world.reopened, rejected_refits=self.world.rejected_refits,
        )

    def explains_readings(self) -> bool:
        """The last readings fit the estimate: the world filter took its last reading and the
        EKF fused the excursions in its last update."""
        last = self.ekf.last
        excursions_fused = last is None or any(g.name == "excursion" and g.fused for g in last.groups)
        return self._unexplained == 0 and excursions_fused

    def tip(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The estimated tip [m] and its covariance (3, 3), world and tau sigma included."""
        x, cov = self.ekf.x, self.ekf.covariance
        return self.world.tip(x[:6], x[6:], cov[6:, 6:])
