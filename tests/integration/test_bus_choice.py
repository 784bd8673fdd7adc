"""The operator's bare `crhil execute plan.mcap` drives the lab's bus: python-can's configuration, else can0.

Each test isolates HOME and the CAN_* variables, and checks one source of the choice.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from firmware_interface.bus import choose_bus, open_bus
from tests.conftest import PLANS, _crhil_command

SCENARIO2 = PLANS / "scenario2.mcap"
# Resolved before any test moves HOME: the compiled models stay in the shared cache.
_MODEL_CACHE = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")


@pytest.fixture
def clean_can_env(tmp_path, monkeypatch):
    """No CAN_* variables, and a HOME with no python-can config file in it."""
    for name in list(os.environ):
        if name.startswith("CAN_"):
            monkeypatch.delenv(name)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    if any(Path(p).is_file() for p in ("/etc/can.conf",)):
        pytest.skip("this machine has /etc/can.conf")
    return home


def test_nothing_configured_is_socketcan_on_can0(clean_can_env) -> None:
    choice = choose_bus()
    assert (choice.interface, choice.channel, choice.bitrate) == ("socketcan", "can0", 1_000_000)
    assert choice.source == "default: nothing configured"


def test_environment_variables_choose_the_bus(clean_can_env, monkeypatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "lab-bus")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    choice = choose_bus()
    assert (choice.interface, choice.channel, choice.bitrate) == ("virtual", "lab-bus", 500_000)
    assert choice.source == "CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE"


def test_a_canrc_chooses_the_bus(clean_can_env) -> None:
    canrc = clean_can_env / ".canrc"
    canrc.write_text("[default]\ninterface = virtual\nchannel = canrc-bus\n")
    choice = choose_bus()
    assert (choice.interface, choice.channel, choice.bitrate) == ("virtual", "canrc-bus", 1_000_000)
    assert choice.source == str(canrc)


def test_can_config_json_chooses_the_bus(clean_can_env, monkeypatch) -> None:
    monkeypatch.setenv("CAN_CONFIG", '{"interface": "virtual", "channel": "json-bus"}')
    choice = choose_bus()
    assert (choice.interface, choice.channel) == ("virtual", "json-bus")
    assert choice.source == "CAN_CONFIG"


def test_explicit_flags_win_key_by_key(clean_can_env, monkeypatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "env-bus")
    choice = choose_bus(channel="flag-bus")
    assert (choice.interface, choice.channel) == ("virtual", "flag-bus")
    assert choice.source == "CAN_INTERFACE, --channel"
    choice = choose_bus("udp_multicast", "239.255.1.1:40000", 1_000_000)
    assert choice.source == "--interface, --channel, --bitrate"


@pytest.mark.parametrize("env,match", [
    ({"CAN_CONFIG": "not json"}, "CAN_CONFIG"),
    ({"CAN_INTERFACE": "bogus"}, "bogus"),
    ({"CAN_INTERFACE": "virtual"}, "no channel"),
    ({"CAN_BITRATE": "fast"}, "fast"),
])
def test_a_bad_python_can_configuration_is_a_config_error(clean_can_env, monkeypatch, env, match) -> None:
    from crhil.errors import ConfigError

    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ConfigError, match=match):
        choose_bus()


def test_loopback_multicast_drops_its_own_echo_and_stays_on_this_host() -> None:
    import can

    from firmware_interface.simrig import private_multicast_channel

    channel = private_multicast_channel()
    a, b = open_bus("udp_multicast", channel), open_bus("udp_multicast", channel)
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(timeout=2.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
        assert a.recv(timeout=0.2) is None, "a bus must not hear its own frames"
        b.send(can.Message(arbitration_id=0x456, data=b"\x03", is_extended_id=False))
        got = a.recv(timeout=2.0)
        assert got is not None and got.arbitration_id == 0x456
    finally:
        a.shutdown()
        b.shutdown()


def _bare_execute(home: Path, tmp_path: Path, extra_env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    # The compiled-model cache stays where it is; only python-can's view of HOME changes.
    env.setdefault("XDG_CACHE_HOME", _MODEL_CACHE)
    env.update(HOME=str(home), **extra_env)
    return subprocess.run([*_crhil_command(), "execute", str(SCENARIO2), "--log", str(tmp_path / "run.mcap"), *args],
                          capture_output=True, text=True, timeout=300, env=env)


def test_the_bare_command_follows_the_environment_and_says_so(clean_can_env, tmp_path) -> None:
    out = _bare_execute(clean_can_env, tmp_path, {"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "nobody-here"})
    assert "crhil execute: CAN bus virtual:nobody-here at 1000000 bit/s (from CAN_INTERFACE, CAN_CHANNEL)" \
        in out.stderr.splitlines()
    # A virtual bus of its own process has no drives on it: the run stops safe on silent nodes.
    assert out.returncode == 3, out.stderr
    assert "Traceback" not in out.stderr


def test_the_bare_command_follows_a_canrc(clean_can_env, tmp_path) -> None:
    (clean_can_env / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-canrc\n")
    out = _bare_execute(clean_can_env, tmp_path, {})
    assert f"crhil execute: CAN bus virtual:from-canrc at 1000000 bit/s (from {clean_can_env / '.canrc'})" \
        in out.stderr.splitlines()
    assert out.returncode == 3, out.stderr


def test_the_bare_command_without_configuration_opens_can0(clean_can_env, tmp_path) -> None:
    out = _bare_execute(clean_can_env, tmp_path, {})
    lines = out.stderr.strip().splitlines()
    assert lines[0] == "crhil execute: CAN bus socketcan:can0 (from default: nothing configured)"
    if Path("/sys/class/net/can0").exists():
        pytest.skip("this machine has a can0")
    # No can0 here: one clear line, the bus-error exit code, no traceback.
    assert out.returncode == 3, out.stderr
    # (The real-time settings' own line may come between: it is not an error.)
    errors = [line for line in lines[1:] if not line.startswith(("crhil: real-time", "crhil: memory", "crhil: pinned"))]
    assert len(errors) == 1 and errors[0].startswith("crhil: error: cannot open CAN bus socketcan:can0"), lines


def test_explicit_flags_win_over_the_configuration(clean_can_env, tmp_path) -> None:
    out = _bare_execute(clean_can_env, tmp_path, {"CAN_INTERFACE": "socketcan", "CAN_CHANNEL": "can7"},
                        "--interface", "virtual", "--channel", "flagged")
    assert "crhil execute: CAN bus virtual:flagged at 1000000 bit/s (from --interface, --channel)" \
        in out.stderr.splitlines()
    assert out.returncode == 3, out.stderr


def test_sim_ignores_the_python_can_configuration(clean_can_env, tmp_path) -> None:
    (clean_can_env / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = can0\n")
    out = _bare_execute(clean_can_env, tmp_path, {"CAN_INTERFACE": "socketcan", "CAN_CHANNEL": "can0"},
                        "--sim", "--fast", "--json")
    assert out.returncode == 0, out.stderr
    assert "CAN bus" not in out.stderr
