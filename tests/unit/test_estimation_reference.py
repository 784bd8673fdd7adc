"""The lean estimator against its filterpy reference, on the same samples.

``ManifoldEstimator`` computes filterpy's predict and Joseph-form update
itself; ``FilterpyManifoldEstimator`` is the same estimator (a subclass)
with those two steps done by filterpy's ``ExtendedKalmanFilter``, as it
was first written. Fed the same readings and commands, they must take the
same decisions (group statuses, flags, relocalisation) and agree on the
estimate to rounding.

Tolerances, and what was measured (scenario 2, 300 updates): x within
1e-9 of its sigma (measured 7e-12), P within 1e-12 of
sqrt(P_ii P_jj) (measured 4e-15), NIS within 1e-6 relative (measured 2e-8,
in the first update from the wide prior, where the gate's covariance is
the difference of two numbers 1e6 times larger than itself). Everything but the
two filter steps is shared, so the residue is the rounding of those. The gain
K = P H^T S^-1 must be formed with S inverted as filterpy does: with
cond(S) ~ 1e9 in the first updates, a solve in its place is 1e5 times
closer to the exact gain but 1.4e-3 sigma away from filterpy's.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np

from crhil.estimation import (
    CHANNELS,
    EstimatorConfig,
    ManifoldEstimator,
    SensorReading,
    line_path,
    simulate_motion,
)
from crhil.estimation.reference import FilterpyManifoldEstimator
from crhil.model import Check, StabilityMode, StaticsModel

X_TOL_SIGMAS = 1e-9
P_TOL = 1e-12
NIS_RTOL = 1e-6


def _run(cls, model, steps, lam, tau, corrupt=None, **kwargs):  # type: ignore[no-untyped-def]
    est = cls(model, lam=lam, tau=tau, **kwargs)
    out = []
    for k, s in enumerate(steps[1:], start=1):
        reading = s.reading if corrupt is None else SensorReading.from_stacked(corrupt(k, s.reading.stacked().copy()))
        out.append(est.update(reading, s.commanded_delta_tau))
    return out


def _assert_same(lean, reference) -> None:  # type: ignore[no-untyped-def]
    assert len(lean) == len(reference)
    for a, b in zip(lean, reference, strict=True):
        assert a.cycle == b.cycle
        assert [(g.name, g.status, g.dof, g.excluded) for g in a.groups] == \
            [(g.name, g.status, g.dof, g.excluded) for g in b.groups], a.cycle
        assert (a.flagged, a.newly_flagged, a.relocalized) == (b.flagged, b.newly_flagged, b.relocalized), a.cycle
        sigma = np.sqrt(np.diag(b.covariance))
        assert np.all(np.abs(a.x - b.x) <= X_TOL_SIGMAS * sigma), (a.cycle, (a.x - b.x) / sigma)
        assert np.all(np.abs(a.covariance - b.covariance) <= P_TOL * np.outer(sigma, sigma)), a.cycle
        np.testing.assert_array_equal(a.predicted_residual == a.predicted_residual,
                                      b.predicted_residual == b.predicted_residual)
        for g, h in zip(a.groups, b.groups, strict=True):
            np.testing.assert_allclose(g.nis, h.nis, rtol=NIS_RTOL, atol=1e-12, err_msg=f"{a.cycle} {g.name}")
            scale = float(np.max(np.abs(np.nan_to_num(h.innovation))))
            # The innovation inherits x's differences (X_TOL_SIGMAS) through the model: 1e-10 of its scale.
            np.testing.assert_allclose(g.innovation, h.innovation, rtol=1e-9, atol=1e-10 * scale)


def test_the_lean_path_matches_filterpy_along_scenario2_through_a_tension_crossing_zero(s2) -> None:
    model, start, steps = s2
    tau1 = np.array([s.tau[0] for s in steps])
    assert tau1[0] < 0.0 < tau1[-1]  # the kink of the tension model is crossed on the way
    lean = _run(ManifoldEstimator, model, steps, start.lam, start.tau, dt_s=0.02)
    reference = _run(FilterpyManifoldEstimator, model, steps, start.lam, start.tau, dt_s=0.02)
    _assert_same(lean, reference)
    assert all(g.status == "accepted" for r in lean for g in r.groups)


def test_the_lean_path_matches_filterpy_through_spikes_gaps_and_a_stuck_channel(s2) -> None:
    model, start, steps = s2
    stuck = CHANNELS.index("load_cell_2")  # the loaded tendon at the start: its reading must move
    held = float(steps[10].reading.tension_n[2])

    def corrupt(k: int, z: np.ndarray) -> np.ndarray:
        if k % 17 == 3:
            z[5] += 50e-6  # an encoder spike: the excursions fused without it (partial)
        if k % 23 == 7:
            z[0:4] += 5.0  # every load cell off: the tension group rejected
        if k % 11 == 5:
            z[8] = np.nan  # the length did not report: unavailable
        if k == 40:
            z[:] = np.nan  # nothing reported
        if k >= 10:
            z[stuck] = held  # stuck: flagged after a few tests, never used again
        return z

    lean = _run(ManifoldEstimator, model, steps, start.lam, start.tau, corrupt)
    reference = _run(FilterpyManifoldEstimator, model, steps, start.lam, start.tau, corrupt)
    _assert_same(lean, reference)
    statuses = {(g.name, g.status) for r in lean for g in r.groups}
    assert {("excursion", "partial"), ("tension", "rejected"), ("length", "unavailable")} <= statuses
    assert lean[-1].flagged == (CHANNELS[stuck],)


def test_the_lean_path_matches_filterpy_when_it_relocalizes_from_the_wrong_branch(scenario1) -> None:
    model = StaticsModel(scenario1.robot, scenario1.world, n_steps=scenario1.n_steps)
    tau = np.array(scenario1.start.tau)
    truth = model.solve(tau, scenario1.start.lambda_guess)
    wrong = model.solve(tau, scenario1.goal.lambda_guess)
    steps = simulate_motion(model, line_path(truth.tau, truth.tau + [0.5, 1.0, -0.002], 12), truth.lam,
                            np.random.default_rng(3))
    hints = [scenario1.start.lambda_guess, scenario1.goal.lambda_guess]
    # The truth's branch is a saddle of the energy: only the rank check lets the EKF move there.
    rank = Check(StabilityMode.RANK, explain=False)
    lean = _run(ManifoldEstimator, model, steps, wrong.lam, wrong.tau, branch_hints=hints, check=rank)
    reference = _run(FilterpyManifoldEstimator, model, steps, wrong.lam, wrong.tau, branch_hints=hints,
                     check=rank)
    _assert_same(lean, reference)
    assert [r.cycle for r in lean if r.relocalized] == [EstimatorConfig().relocalize_after]


def test_prediction_alone_and_a_given_covariance_match_filterpy(s2) -> None:
    model, start, steps = s2
    cov = np.diag(np.array([1e-3] * 3 + [0.5] * 3 + [0.02, 0.02, 1e-5]) ** 2)
    lean = ManifoldEstimator(model, lam=start.lam, tau=start.tau, covariance=cov, dt_s=0.005)
    reference = FilterpyManifoldEstimator(model, lam=start.lam, tau=start.tau, covariance=cov, dt_s=0.005)
    for s in steps[1:4]:
        lean.predict(s.commanded_delta_tau)
        reference.predict(s.commanded_delta_tau)
    np.testing.assert_array_equal(lean.covariance, reference.covariance)
    np.testing.assert_allclose(lean.x, reference.x, rtol=1e-14, atol=0.0)
    _assert_same([lean.update(s.reading, s.commanded_delta_tau) for s in steps[4:10]],
                 [reference.update(s.reading, s.commanded_delta_tau) for s in steps[4:10]])


def test_the_bench_times_both_on_the_same_samples_and_reports_their_agreement() -> None:
    out = subprocess.run([sys.executable, "-m", "crhil.bench.estimation", "--json", "--updates", "20", "--rounds", "2"],
                         capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stderr
    v = json.loads(out.stdout)
    assert (v["updates"], v["rounds"]) == (20, 2)
    for key in ("estimator_update_us_median", "reference_update_us_median", "measure_us_median",
                "overhead_us_median", "reference_overhead_us_median", "estimator_update_cpu_us_median"):
        assert math.isfinite(v[key]) and v[key] > 0.0, key
    assert v["same_decisions"] is True
    assert v["max_x_difference_sigmas"] <= X_TOL_SIGMAS and v["max_covariance_difference"] <= P_TOL
