"""The supervisor beside the control cycle: same estimates as the inline path, and a failing or hung
worker stops the run safe."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from crhil.estimation import SensorReading
from crhil.execution import session
from crhil.execution.executor import EXIT_CODES, ExecutionSettings, StopReason
from crhil.execution.plan_view import ExecutionPlan
from crhil.execution.session import SessionOptions, run_session
from crhil.execution.supervisor import CycleSample, Supervision, ThreadedSupervisor
from crhil.model import StaticsModel
from crhil.records.run_log import read_run_log
from crhil.trajectory import plan_trajectory
from tests.conftest import straight_line_plan


@pytest.fixture(scope="module")
def line_plan(scenario2) -> ExecutionPlan:
    """Scenario 2's start to goal along a straight tau line, solved by continuation."""
    return straight_line_plan(scenario2, 8)


def _last_at(records: list, t_ns: int) -> dict:  # type: ignore[type-arg]
    return [p for t, p in records if t == t_ns][-1]


def test_estimates_replayed_through_the_inline_path_and_the_supervisor_are_the_same(line_plan, tmp_path,
                                                                                    monkeypatch) -> None:
    settings = ExecutionSettings()
    summary, _ = run_session(line_plan, line_plan.robot,
                             SessionOptions(sim=True, fast=True, log_path=tmp_path / "run.mcap", settings=settings),
                             plan_path=tmp_path / "plan.mcap")
    assert summary.completed, summary.message
    log = read_run_log(tmp_path / "run.mcap")
    # 500 Hz by default, and the emulated drives report at the control rate.
    config = log.config()
    assert config["settings"]["rate_hz"] == 500.0 and config["settings"]["estimator_rate_hz"] == 50.0
    assert config["run"]["rig"]["feedback_rate_hz"] == 500.0
    logged = log.messages["/estimate"]
    # 50 Hz over the execute phase (and its end), not a handful.
    assert len(logged) >= 40
    assert {b - a for (a, _), (b, _) in zip(logged[:-1], logged[1:], strict=True)} == {20_000_000}
    samples = []
    for t_ns, _ in logged:
        fb = _last_at(log.messages["/feedback"], t_ns)
        sp = _last_at(log.messages["/setpoints"], t_ns)
        samples.append(CycleSample(t_ns=t_ns, tensions_n=np.array(fb["tensions_n"]),
                                   excursions_m=np.array(fb["excursions_m"]), length_m=fb["elongation_m"],
                                   tau_cmd=np.array(sp["tau"])))
    model = StaticsModel(line_plan.robot, line_plan.world, n_steps=line_plan.n_steps)
    make = session._estimator_factory(line_plan, settings.estimator_dt_s)
    start_lam, start_tau = np.asarray(line_plan.lams[0]), np.asarray(line_plan.taus[0], dtype=float)

    # The path the estimator took inside the control cycle before the supervisor.
    inline = make(model, start_lam, start_tau)
    previous = start_tau
    inline_updates = []
    for s in samples:
        dtau = s.tau_cmd - previous
        previous = s.tau_cmd
        inline_updates.append(inline.update(SensorReading(tension_n=s.tensions_n, excursion_m=s.excursions_m,
                                                          length_m=s.length_m), dtau))

    # The supervisor's worker thread, fed the same samples.
    traj = plan_trajectory(np.asarray(line_plan.taus), line_plan.robot)
    work = Supervision(model=model, estimator=make(model, start_lam, start_tau), monitor=None, trajectory=traj,
                       trajectory_start_ns=samples[0].t_ns, tau_cmd=start_tau, t0_ns=0, latency_ns=10**9,
                       scene_period_ns=10**8)
    runner = ThreadedSupervisor(work)
    try:
        for s in samples:
            runner.submit(s)
        assert runner.wait_answered(60.0)
        outputs, failure = runner.due(samples[-1].t_ns + work.latency_ns)
        assert failure is None
    finally:
        runner.close()
    assert [o.sample_ns for o in outputs] == [s.t_ns for s in samples]
    for (t_ns, entry), old, out in zip(logged, inline_updates, outputs, strict=True):
        new = out.update
        assert np.array_equal(old.lam, new.lam) and np.array_equal(old.tau, new.tau)
        assert np.array_equal(old.covariance, new.covariance)
        # ... and what the run logged is that estimate (JSON floats round-trip exactly).
        assert entry["lambda"] == old.lam.tolist() and entry["tau"] == old.tau.tolist(), t_ns
    assert sum(o.backbone_m is not None for o in outputs) >= 5

    # The same log through the filterpy implementation the lean estimator replaced (the session's own
    # factory, hints and period): the same decisions, the estimate to rounding (measured 8e-12 sigma, P 2e-15).
    import crhil.estimation
    from crhil.estimation.reference import FilterpyManifoldEstimator

    monkeypatch.setattr(crhil.estimation, "ManifoldEstimator", FilterpyManifoldEstimator)
    reference = session._estimator_factory(line_plan, settings.estimator_dt_s)(model, start_lam, start_tau)
    monkeypatch.undo()
    # The run's estimator: the configuration's EKF (here filterpy's) with the world filter beside it.
    assert isinstance(reference.ekf, FilterpyManifoldEstimator)
    previous = start_tau
    for s, old in zip(samples, inline_updates, strict=True):
        dtau = s.tau_cmd - previous
        previous = s.tau_cmd
        ref = reference.update(SensorReading(tension_n=s.tensions_n, excursion_m=s.excursions_m,
                                             length_m=s.length_m), dtau)
        assert [g.status for g in ref.groups] == [g.status for g in old.groups]
        sigma = np.sqrt(np.diag(ref.covariance))
        # Once the world is corrected, the world filter's forward differences (steps of 1e-6
        # of its parameters) and its Newton solves (to 1e-9 N) amplify the two EKFs' rounding
        # (1e-11 sigma) by up to ~1e5 (measured 1.1e-6 sigma by the tenth update): the same
        # decisions and the same estimate, not the same bits.
        x_tol, p_tol = (1e-9, 1e-12) if old.world is None else (1e-4, 1e-4)
        x_ratio = float(np.max(np.abs(old.x - ref.x) / sigma))
        assert x_ratio <= x_tol, (old.cycle, x_ratio, ref.world is None)
        ratio = float(np.max(np.abs(old.covariance - ref.covariance) / np.outer(sigma, sigma)))
        assert ratio <= p_tol, (old.cycle, ratio)


class _Raising:
    """A monitor that fails on its third estimate."""

    holding = False
    replans = 0

    def __init__(self) -> None:
        self.calls = 0

    def on_estimate(self, t_s, update, state):  # type: ignore[no-untyped-def]
        self.calls += 1
        if self.calls >= 3:
            raise RuntimeError("chart lookup exploded")
        return None


class _Hanging:
    """A monitor that never returns from its second estimate (until released)."""

    holding = False
    replans = 0

    def __init__(self) -> None:
        self.calls = 0
        self.release = threading.Event()

    def on_estimate(self, t_s, update, state):  # type: ignore[no-untyped-def]
        self.calls += 1
        if self.calls >= 2:
            self.release.wait(30.0)
        return None


def _assert_stopped_safe(summary, log_path) -> dict:  # type: ignore[no-untyped-def]
    assert summary.reason is StopReason.SUPERVISOR_FAILED, summary.message
    assert summary.exit_code == EXIT_CODES[StopReason.SUPERVISOR_FAILED] == 1
    assert "\n" not in summary.message and summary.message.startswith("supervisor failed")
    assert summary.limit_violations == 0
    log = read_run_log(log_path)
    kinds = [e["kind"] for e in log.payloads("/events")]
    # The executor's one safe end: ramp down, then the end event with the reason.
    assert "ramp_down" in kinds and kinds.index("ramp_down") > kinds.index("execute")
    end = log.end()
    assert end is not None and end["reason"] == "supervisor_failed"
    return log


def test_a_monitor_that_raises_stops_the_run_safe(line_plan, tmp_path) -> None:
    monitor = _Raising()
    summary, _ = run_session(line_plan, line_plan.robot,
                             SessionOptions(sim=True, fast=True, log_path=tmp_path / "run.mcap"),
                             plan_path=tmp_path / "plan.mcap", monitor_factory=lambda *a, **k: monitor)
    assert "RuntimeError: chart lookup exploded" in summary.message
    log = _assert_stopped_safe(summary, tmp_path / "run.mcap")
    failed = [e for e in log.payloads("/events") if e["kind"] == "supervisor_failed"]
    assert failed and "Traceback" in failed[0]["traceback"]
    assert monitor.calls == 3


def test_a_hung_monitor_on_the_wall_clock_is_detected_and_the_run_stops_safe(line_plan, tmp_path) -> None:
    monitor = _Hanging()
    settings = ExecutionSettings(settle_s=0.05)
    try:
        summary, _ = run_session(line_plan, line_plan.robot,
                                 SessionOptions(sim=True, fast=False, log_path=tmp_path / "run.mcap",
                                                settings=settings),
                                 plan_path=tmp_path / "plan.mcap", monitor_factory=lambda *a, **k: monitor)
    finally:
        monitor.release.set()
    assert "no estimate for" in summary.message and "timeout 500 ms" in summary.message
    assert "hung" in summary.message
    _assert_stopped_safe(summary, tmp_path / "run.mcap")
    assert monitor.calls == 2
