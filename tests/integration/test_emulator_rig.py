"""RIG.toml: the simulated rig's true parameters, and ``crhil sim``."""

from __future__ import annotations

import signal
import subprocess
import time

import pytest

from crhil.errors import ConfigError
from crhil.model import RobotParameters
from firmware_interface import RigParameters, load_rig

RIG = """\
[rig]
load_cell_offset_n = [0.1, -0.05, 0.0, 0.02]
load_cell_gain = [1.02, 0.98, 1.0, 1.0]
load_cell_noise_n = 0.01
spool_radius_m = [0.0051, 0.005, 0.0049, 0.005]
tendon_slack_m = [0.001, 0.0, 0.0, 0.0]
watchdog_timeout_s = 0.3
seed = 4

[rig.robot]
youngs_modulus_pa = 45.0e9

[[rig.obstacle]]
shape = "sphere"
center_m = [0.0, 0.0, 0.06]
radius_m = 0.008
field_radius_m = 0.025
stiffness_n_per_m2 = 2.0e4
"""


def test_rig_file_overrides_the_nominal_robot_and_world(tmp_path, scenario2):
    path = tmp_path / "rig.toml"
    path.write_text(RIG)
    rig = load_rig(path, robot=scenario2.robot, world=scenario2.world)
    assert rig.load_cell_gain == (1.02, 0.98, 1.0, 1.0)
    assert rig.spool_radius_m[0] == 0.0051 and rig.seed == 4 and rig.watchdog_timeout_s == 0.3
    assert rig.robot.youngs_modulus_pa == 45.0e9
    assert rig.robot.max_tension_n == scenario2.robot.max_tension_n
    assert len(rig.world.obstacles) == 1
    assert rig.world.obstacles[0].start_m == (0.0, 0.0, 0.06)
    d = rig.as_dict()
    assert d["robot"]["youngs_modulus_pa"] == 45.0e9 and d["load_cell_gain"] == [1.02, 0.98, 1.0, 1.0]


def test_rig_file_without_world_keeps_the_base(tmp_path, scenario1):
    path = tmp_path / "rig.toml"
    path.write_text("[rig]\nload_cell_noise_n = 0.0\n")
    rig = load_rig(path, robot=scenario1.robot, world=scenario1.world)
    assert rig.world == scenario1.world and rig.robot == scenario1.robot


@pytest.mark.parametrize("text,match", [
    ("[rig]\nload_cel_gain = [1, 1, 1, 1]\n", "rig.load_cel_gain is not a known key"),
    ("[rig]\nload_cell_gain = [1, 1, 1]\n", "rig.load_cell_gain must be a list of 4"),
    ("[rig]\nload_cell_gain = [1, 1, 1, -1]\n", "load_cell_gain must be positive"),
    ("[rig]\nseed = 1.5\n", "rig.seed must be an integer"),
    ("[rig]\nwatchdog_timeout_s = 0\n", "watchdog_timeout_s must be a positive"),
    ("[rig]\ninitial_length_m = 0.2\n", "initial_length_m"),
    ("[rig.robot]\nyoungs_modulus = 1\n", "rig.robot.youngs_modulus is not a known key"),
    ("[[rig.obstacle]]\nshape = 'cube'\n", "rig.obstacle"),
    ("[robot]\n", "top-level"),
    ("[rig\n", "malformed TOML"),
])
def test_bad_rig_files_fail_with_one_line_naming_file_and_key(tmp_path, text, match):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        load_rig(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_rig_parameters_validate_against_the_true_robot():
    with pytest.raises(ConfigError, match="overload"):
        RigParameters(robot=RobotParameters(max_tension_n=95.0))


def test_crhil_sim_help_says_virtual_is_in_process_only(run_crhil):
    out = run_crhil("sim", "--help", timeout=60)
    assert out.returncode == 0
    text = " ".join(out.stdout.split())
    assert "--interface" in text and "--world" in text and "--rig" in text
    assert "only connects buses inside one process" in text


def test_crhil_sim_runs_for_a_duration_and_reports(run_crhil, tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("[rig]\nfeedback_rate_hz = 100.0\nplant_rate_hz = 50.0\n")
    from tests.conftest import PLANS

    out = run_crhil("sim", "--world", PLANS / "scenario1.toml", "--rig", rig, "--duration", "0.5", timeout=120)
    assert out.returncode == 0, out.stderr
    assert "emulating 5 drives on udp_multicast:239.74.163.2:43113 at 1000000 bit/s (from crhil sim's default), 1 obstacles" in out.stderr
    sent = int(out.stderr.split("sent ")[1].split(",")[0])
    assert 100 < sent < 600  # 5 nodes at 100 Hz for 0.5 s, plus status frames


def test_crhil_sim_stops_cleanly_on_sigint():
    from tests.conftest import _crhil_command

    proc = subprocess.Popen([*_crhil_command(), "sim", "--interface", "virtual", "--channel", "sigint-test"],
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        assert "Ctrl-C stops" in line
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert "stopped" in err and "Traceback" not in err


@pytest.mark.parametrize("args,match", [
    (("--rig", "nope.toml"), "no such file"),
    (("--world", "nope.toml"), "no such file"),
    (("--interface", "bogus"), "not a python-can interface"),
    (("--duration", "-1"), "--duration"),
])
def test_crhil_sim_bad_input_is_one_line(run_crhil, args, match):
    out = run_crhil("sim", *args, timeout=60)
    assert out.returncode == 2
    assert match in out.stderr and out.stderr.count("\n") == 1
