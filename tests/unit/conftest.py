"""Fixtures the estimator's unit tests share."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.estimation import line_path, simulate_motion
from crhil.model import StaticsModel


@pytest.fixture(scope="module")
def s2(scenario2):  # type: ignore[no-untyped-def]
    """Scenario 2's model, its start and a simulated 120-step motion to the goal (seed 0)."""
    model = StaticsModel(scenario2.robot, scenario2.world, n_steps=scenario2.n_steps)
    start = model.solve(np.array(scenario2.start.tau), scenario2.start.lambda_guess)
    steps = simulate_motion(model, line_path(scenario2.start.tau, scenario2.goal.tau, 120), start.lam,
                            np.random.default_rng(0))
    return model, start, steps
