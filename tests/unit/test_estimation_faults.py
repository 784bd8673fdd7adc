"""Sensor faults: spikes are rejected for the update they happen in, a stuck
load cell or encoder is flagged and never trusted again, and the estimate
keeps tracking through all of it."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.estimation import (
    CHANNELS,
    EstimatorConfig,
    ManifoldEstimator,
    SensorReading,
    line_path,
    simulate_motion,
)
from crhil.model import StaticsModel

N_UPDATES = 80
# Scenario 2 from the start towards the goal: tau1 rises from -12 N, so the
# 180-degree tendon (load cell 2) carries the load and its reading must move.
LOADED_CELL = CHANNELS.index("load_cell_2")


@pytest.fixture(scope="module")
def motion(scenario2):  # type: ignore[no-untyped-def]
    model = StaticsModel(scenario2.robot, scenario2.world, n_steps=scenario2.n_steps)
    start = model.solve(np.array(scenario2.start.tau))
    path = line_path(scenario2.start.tau, scenario2.goal.tau, 2 * N_UPDATES)[: N_UPDATES + 1]
    steps = simulate_motion(model, path, start.lam, np.random.default_rng(10))
    return model, start, steps


def run_with(motion, corrupt):  # type: ignore[no-untyped-def]
    """Run the estimator with readings passed through ``corrupt(k, z) -> z`` (z stacked, (9,))."""
    model, start, steps = motion
    est = ManifoldEstimator(model, lam=start.lam, tau=start.tau)
    results = []
    for k, s in enumerate(steps[1:], start=1):
        z = corrupt(k, s.reading.stacked().copy())
        results.append(est.update(SensorReading.from_stacked(z), s.commanded_delta_tau))
    return results, est


def max_error_sigmas(results, steps) -> float:  # type: ignore[no-untyped-def]
    return max(float(np.max(np.abs(r.x - np.concatenate([s.lam, s.tau])) / r.std))
               for r, s in zip(results, steps[1:], strict=True))


SPIKES = {  # update -> (channel, added value)
    10: ("load_cell_2", 5.0),  # N
    20: ("encoder_1", 200e-6),  # m
    30: ("length", 100e-6),  # m: about the motion of one update, of opposite sign
    40: ("load_cell_0", -3.0),
}


def test_spikes_are_rejected_for_their_update_and_flag_nothing(motion) -> None:
    def corrupt(k: int, z: np.ndarray) -> np.ndarray:
        if k in SPIKES:
            channel, value = SPIKES[k]
            z[CHANNELS.index(channel)] += value
        return z

    results, est = run_with(motion, corrupt)
    group_of = {"load_cell": "tension", "encoder": "excursion", "length": "length"}
    for k, (channel, _) in SPIKES.items():
        g = results[k - 1].group(group_of[channel.rsplit("_", 1)[0]])
        # The spiked channel did not enter the state: the group was rejected, or
        # fused without exactly that channel.
        assert g.status == "rejected" or (g.status == "partial" and channel in g.excluded), (k, g)
        assert results[k].group(g.name).status == "accepted"  # and the next update trusts it again
    assert est.flagged == ()
    assert max_error_sigmas(results, motion[2]) < 5.0
    clean, _ = run_with(motion, lambda k, z: z)
    assert all(r.group(n).status == "accepted" for r in clean for n in ("tension", "excursion", "length"))


@pytest.mark.parametrize("channel", ["load_cell_2", "encoder_0"])
def test_a_stuck_sensor_is_flagged_and_never_trusted_again(motion, channel) -> None:
    index = CHANNELS.index(channel)
    stuck_from = 20
    held: list[float] = []

    def corrupt(k: int, z: np.ndarray) -> np.ndarray:
        if k >= stuck_from:
            if not held:
                held.append(float(z[index]))
            z[index] = held[0]
        return z

    results, est = run_with(motion, corrupt)
    flagged_at = [r.cycle for r in results if channel in r.newly_flagged]
    assert len(flagged_at) == 1 and stuck_from < flagged_at[0] <= stuck_from + 15
    assert est.flagged == (channel,)
    group = "tension" if channel.startswith("load") else "excursion"
    for r in results:
        g = r.group(group)
        if r.cycle >= flagged_at[0]:
            assert channel in g.excluded and g.dof == 3
        if r.cycle >= stuck_from:
            # Between sticking and flagging it is already kept out, by the gate.
            assert g.status == "rejected" or channel in g.excluded or abs(g.innovation[index % 4]) < 5 * (
                EstimatorConfig().tension_std_n if group == "tension" else EstimatorConfig().excursion_std_m)
    assert max_error_sigmas(results, motion[2]) < 5.0
    # Once flagged, the remaining channels of its group are consistent again.
    tail = [r.group(group) for r in results if r.cycle > flagged_at[0] + 2]
    assert all(g.status == "accepted" for g in tail)


def test_a_sensor_that_holds_still_while_nothing_moves_is_not_flagged(motion) -> None:
    model, start, _ = motion
    est = ManifoldEstimator(model, lam=start.lam, tau=start.tau)
    exc = model.measure(start.lam, start.tau).tendon_excursions_m
    reading = SensorReading(model.robot.tendon_tensions(start.tau), exc, float(start.tau[2]))
    for _ in range(30):  # a hold: same reading, no commanded motion
        r = est.update(reading, np.zeros(3))
    assert r.flagged == ()


def test_clear_flags_trusts_the_channel_again(motion) -> None:
    held: list[float] = []

    def corrupt(k: int, z: np.ndarray) -> np.ndarray:
        if k >= 5:
            if not held:
                held.append(float(z[LOADED_CELL]))
            z[LOADED_CELL] = held[0]
        return z

    results, est = run_with(motion, corrupt)
    assert est.flagged == ("load_cell_2",)
    est.clear_flags()
    assert est.flagged == ()
