"""The estimator's compiled kernel against its numpy path, on the same samples.

``ManifoldEstimator`` does the common update's arithmetic in C
(``crhil.estimation.kernel``) and everything else on numpy; with
``compiled=False`` it does all of it on numpy (the path the filterpy
reference is held to, bit for bit). Both must take the same decisions and
agree on the estimate to rounding, through spikes, gaps, a stuck channel,
an update with nothing reported and a tension crossing zero; and the
kernel must actually carry the updates it covers (counted here), else the
comparison would be of numpy with itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from crhil.estimation import CHANNELS, ManifoldEstimator, SensorReading
from crhil.estimation import kernel as kernel_module
from crhil.model import StaticsModel

pytestmark = pytest.mark.skipif(not kernel_module.available(), reason="no C compiler for the estimator kernel")

X_TOL_SIGMAS = 1e-9
P_TOL = 1e-12


class _Counting:
    """Counts the kernel's routines while letting them run."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: dict[str, int] = {}
        for name in ("predict", "prepare", "measure_prepare", "stuck", "correct"):
            original = getattr(kernel_module.Kernel, name)

            def counted(self_: Any, _original: Any = original, _name: str = name) -> int:
                self.calls[_name] = self.calls.get(_name, 0) + 1
                return int(_original(self_))

            monkeypatch.setattr(kernel_module.Kernel, name, counted)


class _Wrapped:
    """The model behind a wrapper (as the bench's timing one): its Python measure is called."""

    def __init__(self, model: StaticsModel) -> None:
        self._model = model
        self.measure_calls = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._model, name)

    def measure(self, lam: np.ndarray, tau: np.ndarray) -> Any:
        self.measure_calls += 1
        return self._model.measure(lam, tau)


def _corrupt(k: int, z: np.ndarray, held: float) -> np.ndarray:
    if k % 17 == 3:
        z[5] += 50e-6  # an encoder spike: partial
    if k % 23 == 7:
        z[0:4] += 5.0  # the tension group rejected
    if k % 11 == 5:
        z[8] = np.nan  # the length unavailable
    if k == 40:
        z[:] = np.nan  # nothing reported
    if k >= 10:
        z[2] = held  # load_cell_2 stuck
    return z


def _run(model: Any, steps: list[Any], start: Any, *, compiled: bool, corrupt: bool) -> list[Any]:
    est = ManifoldEstimator(model, lam=start.lam, tau=start.tau, dt_s=0.02, compiled=compiled)
    held = float(steps[10].reading.tension_n[2])
    out = []
    for k, s in enumerate(steps[1:], start=1):
        reading = s.reading
        if corrupt:
            reading = SensorReading.from_stacked(_corrupt(k, reading.stacked().copy(), held))
        out.append(est.update(reading, s.commanded_delta_tau))
    return out


def _assert_close(fast: list[Any], plain: list[Any]) -> None:
    assert len(fast) == len(plain)
    for a, b in zip(fast, plain, strict=True):
        assert [(g.name, g.status, g.dof, g.excluded) for g in a.groups] == \
            [(g.name, g.status, g.dof, g.excluded) for g in b.groups], a.cycle
        assert (a.flagged, a.newly_flagged, a.relocalized) == (b.flagged, b.newly_flagged, b.relocalized), a.cycle
        sigma = np.sqrt(np.diag(b.covariance))
        assert np.all(np.abs(a.x - b.x) <= X_TOL_SIGMAS * sigma), (a.cycle, (a.x - b.x) / sigma)
        assert np.all(np.abs(a.covariance - b.covariance) <= P_TOL * np.outer(sigma, sigma)), a.cycle
        np.testing.assert_allclose(a.predicted_residual, b.predicted_residual, rtol=1e-6, atol=1e-12)
        for g, h in zip(a.groups, b.groups, strict=True):
            np.testing.assert_allclose(g.nis, h.nis, rtol=1e-6, atol=1e-12, err_msg=f"{a.cycle} {g.name}")


@pytest.mark.parametrize("corrupt", [False, True], ids=["clean", "spikes-gaps-stuck"])
def test_the_kernel_matches_the_numpy_path_and_carries_the_updates(s2, monkeypatch, corrupt) -> None:
    model, start, steps = s2
    plain = _run(model, steps, start, compiled=False, corrupt=corrupt)
    counting = _Counting(monkeypatch)
    fast = _run(model, steps, start, compiled=True, corrupt=corrupt)
    _assert_close(fast, plain)
    tau1 = np.array([s.tau[0] for s in steps])
    assert tau1[0] < 0.0 < tau1[-1]  # a tension crosses zero: that update runs on numpy
    n = len(steps) - 1
    # The first update (wide prior, trace(S) ~ 3e9) and the second (decided on the first's S) run
    # on numpy, the crossing on numpy after the kernel's prediction; the rest on the kernel, the
    # model called from it, every group fused whole on the clean run.
    assert counting.calls["predict"] == n - 2
    assert counting.calls["measure_prepare"] >= n - 3
    assert "prepare" not in counting.calls
    if corrupt:
        assert {("excursion", "partial"), ("tension", "rejected"), ("length", "unavailable")} <= \
            {(g.name, g.status) for r in fast for g in r.groups}
        assert fast[-1].flagged == (CHANNELS[2],)
        assert 0 < counting.calls["correct"] < n - 10
    else:
        assert counting.calls["correct"] >= n - 3


def test_the_first_update_from_the_wide_prior_is_the_numpy_one_bit_for_bit(s2) -> None:
    model, start, steps = s2
    fast = ManifoldEstimator(model, lam=start.lam, tau=start.tau, compiled=True)
    plain = ManifoldEstimator(model, lam=start.lam, tau=start.tau, compiled=False)
    a = fast.update(steps[1].reading, steps[1].commanded_delta_tau)
    b = plain.update(steps[1].reading, steps[1].commanded_delta_tau)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.covariance, b.covariance)


def test_a_wrapped_model_is_called_through_its_own_measure_with_the_same_result(s2, monkeypatch) -> None:
    model, start, steps = s2
    wrapped = _Wrapped(model)
    counting = _Counting(monkeypatch)
    through_python = _run(wrapped, steps[:30], start, compiled=True, corrupt=False)
    assert wrapped.measure_calls == 29 and counting.calls["prepare"] >= 27
    assert "measure_prepare" not in counting.calls
    from_c = _run(model, steps[:30], start, compiled=True, corrupt=False)
    for a, b in zip(through_python, from_c, strict=True):
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.covariance, b.covariance)


def test_the_model_called_from_the_kernel_is_statics_model_measure_bit_for_bit(s2) -> None:
    from crhil.model.statics import backend_for

    model, _, steps = s2
    address = backend_for(model.layout).entry_address("measure")
    assert address is not None
    kernel = kernel_module.new_kernel()
    assert kernel is not None
    kernel.use_model(address, model.params)
    f = kernel.fields
    for s in steps[::30]:
        assert kernel.measure(s.lam, s.tau) == 0
        meas = model.measure(s.lam, s.tau)
        np.testing.assert_array_equal(f["residual"], meas.residual)
        np.testing.assert_array_equal(f["jac"], meas.jacobian)
        np.testing.assert_array_equal(f["exc"], meas.tendon_excursions_m)
        np.testing.assert_array_equal(f["exc_jac"], meas.excursion_jacobian)
        np.testing.assert_array_equal(f["tip"][0:3], meas.tip_position_m)
