"""The protocol: every message round-trips at its limits, out-of-range raises, enums match the DBC."""

from __future__ import annotations

import itertools

import can
import pytest

from crhil.errors import LimitError
from firmware_interface.protocol import (
    NODE_NAMES,
    Codec,
    Command,
    DriveState,
    FaultCode,
    FrameStatus,
    HostState,
    load_database,
)

DB = load_database()
CODEC = Codec()


def _signal_ids():
    return [(m.name, s.name) for m in DB.messages for s in m.signals]


def _limits(signal):
    return float(signal.minimum), float(signal.maximum)


def _at(message, which):
    """Every signal of ``message`` at its minimum or maximum."""
    return {s.name: _limits(s)[0 if which == "min" else 1] for s in message.signals}


def test_database_covers_the_protocol():
    names = {m.name for m in DB.messages}
    assert {"HostCommand", "TensionSetpoint", "ElongationSetpoint", "HostHeartbeat",
            "ElongationFeedback"} <= names
    assert {f"TendonFeedback{i}" for i in range(4)} <= names
    assert {f"DriverStatus{i}" for i in range(len(NODE_NAMES))} <= names
    ids = [m.frame_id for m in DB.messages]
    assert len(set(ids)) == len(ids)
    assert all(not m.is_extended_frame and m.length <= 8 for m in DB.messages)
    # E-stop and enable travel in the highest-priority frame.
    assert DB.get_message_by_name("HostCommand").frame_id == min(ids)


def test_every_signal_has_limits_and_units():
    for message in DB.messages:
        for s in message.signals:
            assert s.minimum is not None and s.maximum is not None, (message.name, s.name)
    units = {(m.name, s.name): s.unit for m in DB.messages for s in m.signals}
    assert units[("TensionSetpoint", "Tension0")] == "N"
    assert units[("TendonFeedback2", "Tension")] == "N"
    assert units[("TendonFeedback2", "Payout")] == "m"
    assert units[("ElongationSetpoint", "Length")] == "m"
    assert units[("ElongationFeedback", "Position")] == "m"


def test_resolution_is_at_least_a_hundredth_newton_and_a_micrometre():
    for message in DB.messages:
        for s in message.signals:
            if s.unit == "N":
                assert s.scale <= 0.01, (message.name, s.name)
            if s.unit == "m":
                assert s.scale <= 1e-6, (message.name, s.name)


def test_dbc_ranges_contain_the_robots_limits():
    from crhil.model import RobotParameters

    robot = RobotParameters()
    tension = DB.get_message_by_name("TensionSetpoint").get_signal_by_name("Tension0")
    length = DB.get_message_by_name("ElongationSetpoint").get_signal_by_name("Length")
    assert tension.minimum <= 0 and tension.maximum >= robot.max_tension_n
    assert length.minimum <= robot.min_length_m and length.maximum >= robot.max_length_m


@pytest.mark.parametrize("which", ["min", "max"])
@pytest.mark.parametrize("name", [m.name for m in DB.messages])
def test_every_message_round_trips_with_all_signals_at_a_limit(name, which):
    message = DB.get_message_by_name(name)
    values = _at(message, which)
    frame = CODEC.encode(name, values)
    assert frame.arbitration_id == message.frame_id and len(frame.data) == message.length
    decoded = CODEC.decode(frame)
    assert decoded.status is FrameStatus.OK and decoded.name == name
    for s in message.signals:
        assert decoded.signals[s.name] == pytest.approx(values[s.name], abs=s.scale / 2 + 1e-12), s.name


@pytest.mark.parametrize("name,signal", _signal_ids())
def test_each_signal_round_trips_at_both_limits_alone(name, signal):
    message = DB.get_message_by_name(name)
    s = message.get_signal_by_name(signal)
    for value in _limits(s):
        values = _at(message, "min")
        values[signal] = value
        decoded = CODEC.decode(CODEC.encode(name, values))
        assert decoded.signals[signal] == pytest.approx(value, abs=s.scale / 2 + 1e-12)


@pytest.mark.parametrize("name,signal", _signal_ids())
def test_a_value_beyond_either_limit_raises_before_a_frame_exists(name, signal):
    message = DB.get_message_by_name(name)
    s = message.get_signal_by_name(signal)
    lo, hi = _limits(s)
    for bad in (lo - s.scale, hi + s.scale):
        values = _at(message, "min")
        values[signal] = bad
        with pytest.raises(LimitError, match=name):
            CODEC.encode(name, values)


def test_missing_or_non_numeric_signals_raise_limit_error():
    with pytest.raises(LimitError):
        CODEC.encode("ElongationSetpoint", {"Length": 0.05})
    with pytest.raises(LimitError):
        CODEC.encode("ElongationSetpoint", {"Length": "far", "Counter": 0})
    with pytest.raises(LimitError):
        CODEC.encode("ElongationSetpoint", {"Length": float("nan"), "Counter": 0})


def test_scaling_rounds_to_the_nearest_step():
    frame = CODEC.encode("TensionSetpoint", {"Tension0": 12.3449, "Tension1": 12.3451, "Tension2": 0.0,
                                            "Tension3": 70.0, "Counter": 7})
    s = CODEC.decode(frame).signals
    assert s["Tension0"] == pytest.approx(12.34)
    assert s["Tension1"] == pytest.approx(12.35)
    assert s["Tension3"] == pytest.approx(70.0)


@pytest.mark.parametrize("enum_type,message,signal", [
    (Command, "HostCommand", "Command"),
    (HostState, "HostHeartbeat", "HostState"),
    *[(DriveState, m.name, "State") for m in DB.messages if m.name.startswith(("TendonFeedback", "Elong", "Driver"))
      and any(s.name == "State" for s in m.signals)],
    *[(FaultCode, f"DriverStatus{i}", "FaultCode") for i in range(len(NODE_NAMES))],
])
def test_python_enums_mirror_the_dbc_value_tables(enum_type, message, signal):
    choices = DB.get_message_by_name(message).get_signal_by_name(signal).choices
    assert {int(k): str(v) for k, v in choices.items()} == {e.value: e.name for e in enum_type}


def test_unknown_ids_and_wrong_lengths_are_statuses_not_exceptions():
    assert CODEC.decode(can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False)).status \
        is FrameStatus.UNKNOWN_ID
    assert CODEC.decode(can.Message(arbitration_id=0x100, data=b"\x00" * 8, is_extended_id=True)).status \
        is FrameStatus.UNKNOWN_ID
    for length in (0, 1, 7):
        frame = can.Message(arbitration_id=0x100, data=b"\xff" * length, is_extended_id=False)
        assert CODEC.decode(frame).status is FrameStatus.MALFORMED
    remote = can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False)
    assert CODEC.decode(remote).status is FrameStatus.UNKNOWN_ID


def test_counters_wrap_within_their_fields():
    for counter, name in itertools.product((0, 255), ("TensionSetpoint", "ElongationSetpoint")):
        values = _at(DB.get_message_by_name(name), "min")
        values["Counter"] = counter
        assert CODEC.decode(CODEC.encode(name, values)).signals["Counter"] == counter
