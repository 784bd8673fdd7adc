"""The atlas planners' tension box: the robot's limits by default, a fixed margin box only when asked."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.errors import ConfigError
from crhil.model import RobotParameters
from crhil.planning import default_config
from crhil.planning.tension_box import TensionBox

ROBOT = RobotParameters(max_tension_n=30.0)
ENDS = np.array([[3.0, 0.0, 0.085], [25.0, -2.0, 0.060]])


def test_the_default_box_is_the_robots_whole_actuation_range() -> None:
    config = default_config()
    assert (config.tension_box, config.tension_margin_n) == ("limits", None)
    box = TensionBox(ROBOT, config.tension_box, ENDS, config.tension_margin_n)
    np.testing.assert_array_equal(box.lo, [-30.0, -30.0, ROBOT.min_length_m])
    np.testing.assert_array_equal(box.hi, [30.0, 30.0, ROBOT.max_length_m])
    np.testing.assert_array_equal(box.clip(np.array([40.0, -31.0, 0.2])), [30.0, -30.0, ROBOT.max_length_m])


def test_a_margin_box_spans_the_ends_widened_and_cut_to_the_limits_the_length_whole() -> None:
    box = TensionBox(ROBOT, "margin", ENDS, 8.0)
    np.testing.assert_array_equal(box.lo, [-5.0, -10.0, ROBOT.min_length_m])
    np.testing.assert_array_equal(box.hi, [30.0, 8.0, ROBOT.max_length_m])  # 25 + 8 cut to 30


def test_a_margin_needs_the_margin_box_and_the_margin_box_needs_a_margin() -> None:
    with pytest.raises(ConfigError, match="tension_margin_n goes with tension_box"):
        default_config(tension_margin_n=8.0)
    with pytest.raises(ConfigError, match="tension_margin_n goes with tension_box"):
        default_config(tension_box="margin")
    with pytest.raises(ConfigError, match="tension_box must be one of limits, margin"):
        default_config(tension_box="grow")
    assert default_config(tension_box="margin", tension_margin_n=8.0).tension_margin_n == 8.0


def test_crhil_plan_refuses_an_old_style_margin_in_one_line(run_crhil, tmp_path) -> None:
    from tests.conftest import PLANS

    problem = tmp_path / "old.toml"
    problem.write_text((PLANS / "bar.toml").read_text() + "\n[planner]\ntension_margin_n = 25.0\n")
    out = run_crhil("plan", problem, "-o", tmp_path / "x.mcap")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    line = out.stderr.strip().splitlines()[-1]
    assert "old.toml" in line and 'tension_box = "margin"' in line
    assert not (tmp_path / "x.mcap").exists()
