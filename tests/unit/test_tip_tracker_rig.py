"""A RIG.toml's ``[tip_tracker]`` table: read into ``TipTrackerRig``, or one line naming the file and the key."""

from __future__ import annotations

import pickle

import pytest

from crhil.errors import ConfigError
from firmware_interface.rig import RigParameters, TipTrackerRig, load_rig, rig_from_dict

GOOD = {"rate_hz": 40, "noise_std_m": 0.0003, "registration_offset_m": [0.001, -0.002, 0.0005],
        "visible_radius_m": 0.3}


def test_the_table_sets_the_tracker_and_the_resolved_rig_records_it():
    rig = rig_from_dict({"tip_tracker": GOOD}, "rig.toml")
    assert rig.tip_tracker == TipTrackerRig(rate_hz=40.0, noise_std_m=0.0003,
                                            registration_offset_m=(0.001, -0.002, 0.0005), visible_radius_m=0.3)
    assert rig.as_dict()["tip_tracker"] == {**GOOD, "rate_hz": 40.0}
    assert pickle.loads(pickle.dumps(rig)) == rig  # crhil execute --sim hands the rig to its child pickled


def test_no_table_no_tracker():
    rig = rig_from_dict({"rig": {"seed": 3}}, "rig.toml")
    assert rig.tip_tracker is None and RigParameters().tip_tracker is None
    assert rig.as_dict()["tip_tracker"] is None


def test_offset_and_radius_are_optional():
    tracker = rig_from_dict({"tip_tracker": {"rate_hz": 40.0, "noise_std_m": 0.0}}, "rig.toml").tip_tracker
    assert tracker == TipTrackerRig(rate_hz=40.0, noise_std_m=0.0)
    assert tracker.registration_offset_m == (0.0, 0.0, 0.0) and tracker.visible_radius_m is None


@pytest.mark.parametrize("change,key", [
    ({"colour": "red"}, "tip_tracker.colour"),
    ({"noise_std_m": -1e-4}, "tip_tracker.noise_std_m"),
    ({"noise_std_m": "small"}, "tip_tracker.noise_std_m"),
    ({"rate_hz": 0}, "tip_tracker.rate_hz"),
    ({"rate_hz": float("inf")}, "tip_tracker.rate_hz"),
    ({"rate_hz": True}, "tip_tracker.rate_hz"),
    ({"rate_hz": 2000.0}, "tip_tracker.rate_hz"),            # above the emulator's 1 kHz tick
    ({"registration_offset_m": [0.0, 0.0]}, "tip_tracker.registration_offset_m"),
    ({"registration_offset_m": 0.001}, "tip_tracker.registration_offset_m"),
    ({"registration_offset_m": [0.0, "x", 0.0]}, "tip_tracker.registration_offset_m"),
    ({"visible_radius_m": 0.0}, "tip_tracker.visible_radius_m"),
    ({"visible_radius_m": -0.2}, "tip_tracker.visible_radius_m"),
])
def test_bad_values_are_one_line_naming_the_file_and_key(change, key):
    with pytest.raises(ConfigError) as info:
        rig_from_dict({"tip_tracker": {**GOOD, **change}}, "lab/rig.toml")
    message = str(info.value)
    assert message.startswith("lab/rig.toml: ") and key in message and "\n" not in message


@pytest.mark.parametrize("missing", ["rate_hz", "noise_std_m"])
def test_rate_and_noise_are_required(missing):
    table = {k: v for k, v in GOOD.items() if k != missing}
    with pytest.raises(ConfigError, match=f"rig.toml: tip_tracker.{missing} is missing"):
        rig_from_dict({"tip_tracker": table}, "rig.toml")


def test_the_table_must_be_a_table():
    with pytest.raises(ConfigError, match="rig.toml: tip_tracker must be a table"):
        rig_from_dict({"tip_tracker": 40}, "rig.toml")


def test_the_tracker_rate_is_held_to_the_rigs_tick_rate():
    rig = rig_from_dict({"rig": {"tick_rate_hz": 5000}, "tip_tracker": {**GOOD, "rate_hz": 2000}}, "rig.toml")
    assert rig.tip_tracker.rate_hz == 2000.0
    with pytest.raises(ConfigError, match="tip_tracker.rate_hz .* must not exceed rig.tick_rate_hz"):
        RigParameters(tick_rate_hz=100.0, feedback_rate_hz=100.0, plant_rate_hz=100.0,
                      tip_tracker=TipTrackerRig(rate_hz=200.0, noise_std_m=0.0))


def test_the_dataclass_validates_itself():
    with pytest.raises(ConfigError, match="tip_tracker.noise_std_m"):
        TipTrackerRig(rate_hz=40.0, noise_std_m=-1.0)
    with pytest.raises(ConfigError, match="tip_tracker.registration_offset_m"):
        TipTrackerRig(rate_hz=40.0, noise_std_m=0.0, registration_offset_m=(0.0, float("nan"), 0.0))


def test_a_rig_file_with_the_table(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[rig]\nseed = 4\n\n[tip_tracker]\nrate_hz = 40.0\nnoise_std_m = 2e-4\n"
                    "registration_offset_m = [0.0005, 0.0, -0.001]\n")
    rig = load_rig(path)
    assert rig.seed == 4 and rig.tip_tracker == TipTrackerRig(rate_hz=40.0, noise_std_m=2e-4,
                                                              registration_offset_m=(0.0005, 0.0, -0.001))
    path.write_text("[tip_tracker]\nrate_hz = 40.0\nnoise_std_m = -2e-4\n")
    with pytest.raises(ConfigError, match=f"^{path}: tip_tracker.noise_std_m"):
        load_rig(path)


def test_an_unknown_top_level_table_names_the_tracker_table():
    with pytest.raises(ConfigError, match=r"\[tip_tracker\]"):
        rig_from_dict({"tracker": {}}, "rig.toml")
