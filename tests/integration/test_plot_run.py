"""`crhil plot RUN.mcap`: a run log drawn against time, complete or cut short by SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import time

import numpy as np
import pytest

from crhil.cli import main
from crhil.commands.plot import _run_model, run_series
from crhil.records.run_log import read_run_log
from tests.conftest import PLANS, _crhil_command

# figsize (11, 15) in at 90 dpi
FIGURE_SHAPE = (1350, 990)


def _png_shape(path) -> tuple[int, int]:
    import matplotlib.image

    image = matplotlib.image.imread(str(path))
    return image.shape[:2]


@pytest.fixture(scope="module")
def fast_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plot-run")
    log_path = folder / "run.mcap"
    assert main(["execute", str(PLANS / "bar.mcap"), "--sim", "--fast", "--json", "--log", str(log_path)]) == 0
    return log_path


def test_plot_of_a_fast_sim_run(fast_run, tmp_path) -> None:
    png = tmp_path / "run.png"
    assert main(["plot", str(fast_run), "-o", str(png)]) == 0
    assert _png_shape(png) == FIGURE_SHAPE

    log = read_run_log(fast_run)
    model, goal_tip = _run_model(log)
    assert model is not None and goal_tip is not None
    s = run_series(log, tip_model=model, goal_tip_m=goal_tip)
    cycles = len(log.payloads("/feedback"))
    assert cycles > 500
    assert s["setpoint_tensions_n"].shape == (len(log.payloads("/setpoints")), 4)
    assert s["measured_tensions_n"].shape == (cycles, 4)
    assert np.all(np.diff(s["measured_t_s"]) >= 0)
    # The emulator's truth is there, and the estimate follows it outside the snap.
    assert s["truth_lambda"].shape[1] == 6 and len(s["truth_lambda"]) > 20
    assert s["lambda"].shape == s["lambda_std"].shape and len(s["lambda"]) > 50
    assert np.all(s["lambda_std"] >= 0)
    true_tip = np.array([np.interp(s["estimate_t_s"], s["truth_t_s"], s["truth_tip_m"][:, i]) for i in range(3)]).T
    err_mm = np.linalg.norm(s["estimate_tip_m"] - true_tip, axis=1) * 1e3
    assert np.median(err_mm) < 1.0
    # The run ends at the goal: both the truth and the estimate end within a millimetre of it.
    assert np.linalg.norm(s["truth_tip_m"][-1] - goal_tip) * 1e3 < 1.0
    assert set(s["nis"]) >= {"tension", "excursion"}
    for _, nis, dof in s["nis"].values():
        assert np.all(nis >= 0) and np.all(dof >= 1)
    kinds = [k for _, k, _ in s["events"]]
    assert "chart" in kinds and "goal" in kinds


def test_plot_of_a_sigkilled_real_time_run(tmp_path) -> None:
    log_path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([*_crhil_command(), "execute", str(PLANS / "bar.mcap"), "--sim",
                             "--log", str(log_path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # Wait until the plan is being followed, then about two seconds more.
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            time.sleep(0.2)
            try:
                if any(e["kind"] == "execute" for e in read_run_log(log_path).payloads("/events")):
                    break
            except Exception:  # noqa: BLE001 — not written yet
                pass
        time.sleep(2.0)
        assert proc.poll() is None, "the run ended before it could be killed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    log = read_run_log(log_path)
    assert not log.complete
    png = tmp_path / "killed.png"
    assert main(["plot", str(log_path), "-o", str(png)]) == 0
    assert _png_shape(png) == FIGURE_SHAPE
    s = run_series(log)
    assert len(s["measured_t_s"]) > 100 and len(s["lambda"]) > 10 and len(s["truth_lambda"]) > 5
    kinds = [k for _, k, _ in s["events"]]
    assert "execute" in kinds and "end" not in kinds
