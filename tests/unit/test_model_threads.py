"""One compiled backend serves every model of a layout, from any thread.

The executor, the emulator and calibration's workers solve from their own
threads, and ctypes releases the GIL during a call: a call must not share
input or output buffers with another (it did; this test saw hundreds of
corrupted solves).
"""

from __future__ import annotations

import threading

import numpy as np

from crhil.model import StaticsModel
from crhil.model.stability import stability


def test_two_threads_on_one_backend_get_the_single_threaded_results(scenario2) -> None:
    models = [StaticsModel(scenario2.robot, scenario2.world) for _ in range(2)]
    assert models[0]._backend is models[1]._backend
    taus = [np.array([-12.0 + 0.5 * k, 0.1 * k, 0.085 - 0.0005 * k]) for k in range(40)]
    reference = [models[0].solve(t) for t in taus]
    expected = [(eq.lam, models[0].measure(eq.lam, eq.tau).tendon_excursions_m,
                 stability(models[0], eq).morse_index) for eq in reference]
    mismatches = []

    def work(model: StaticsModel) -> None:
        for _ in range(15):
            for tau, (lam, excursions, index) in zip(taus, expected, strict=True):
                eq = model.solve(tau)
                ok = (np.array_equal(eq.lam, lam)
                      and np.array_equal(model.measure(eq.lam, eq.tau).tendon_excursions_m, excursions)
                      and stability(model, eq).morse_index == index)
                if not ok:
                    mismatches.append(tau)

    threads = [threading.Thread(target=work, args=(m,)) for m in models]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert mismatches == []
