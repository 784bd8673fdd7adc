"""The fast frame layouts against cantools: same bytes, same values, same refusals, for every signal."""

from __future__ import annotations

import math

import cantools
import numpy as np
import pytest

from crhil.errors import LimitError
from firmware_interface.protocol import Codec, FrameLayout, load_database

DB = load_database()
CODEC = Codec()


def _cantools_encode(message, values):
    try:
        return message.encode(values, strict=True)
    except (cantools.database.EncodeError, KeyError, TypeError, ValueError, OverflowError):
        return None


def _layout_encode(layout, values):
    try:
        return layout.pack_signals(values)
    except LimitError:
        return None


def _mid(signal):
    return 0.5 * (float(signal.minimum) + float(signal.maximum))


def test_every_protocol_message_has_a_fast_layout_derived_from_the_dbc():
    for message in DB.messages:
        layout = CODEC.layout(message.name)
        assert layout.frame_id == message.frame_id and layout.length == message.length
        assert layout.signal_names == tuple(s.name for s in message.signals)


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
def test_encoding_matches_cantools_strict_over_each_signals_range(name):
    message = DB.get_message_by_name(name)
    layout = CODEC.layout(name)
    rng = np.random.default_rng(sum(map(ord, name)))
    base = {s.name: _mid(s) if s.conversion.scale != 1 else round(_mid(s)) for s in message.signals}
    checked = refused = 0
    for sig in message.signals:
        lo, hi = float(sig.minimum), float(sig.maximum)
        step = abs(sig.conversion.scale)
        # The limits, just inside and outside cantools' tolerance, half steps (rounding), random values.
        probes = [lo, hi, lo + step, hi - step, lo - 1e-7 * step, hi + 1e-7 * step, lo - 2e-6 * step,
                  hi + 2e-6 * step, lo - step, hi + step, lo + 0.5 * step, lo + 1.5 * step,
                  *rng.uniform(lo, hi, 40).tolist(), math.nan, math.inf, -math.inf]
        if step == 1:
            probes += [int(lo), int(hi), int(hi) + 1, int(lo) - 1, *rng.integers(int(lo), int(hi), 20,
                                                                                 endpoint=True).tolist()]
        for value in probes:
            values = {**base, sig.name: value}
            want = _cantools_encode(message, values)
            got = _layout_encode(layout, values)
            assert got == want, (name, sig.name, value, got, want)
            checked += 1
            refused += want is None
    assert refused > 0 and checked - refused > 0
    # What cantools' strict mode refuses, by shape: a missing, an unknown or a non-numeric signal.
    for bad in ({k: v for k, v in base.items() if k != message.signals[0].name}, {**base, "Bogus": 1},
                {**base, message.signals[0].name: None}, {**base, message.signals[0].name: "x"}):
        assert _cantools_encode(message, bad) is None
        with pytest.raises(LimitError):
            layout.pack_signals(bad)


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
def test_decoding_matches_cantools_on_random_payloads(name):
    message = DB.get_message_by_name(name)
    layout = CODEC.layout(name)
    rng = np.random.default_rng(1 + sum(map(ord, name)))
    payloads = [bytes(message.length), b"\xff" * message.length,
                *(rng.integers(0, 256, message.length, dtype=np.uint8).tobytes() for _ in range(300))]
    for data in payloads:
        want = message.decode(data, decode_choices=False)
        got = dict(zip(layout.signal_names, layout.unpack(data), strict=True))
        assert got == want, (name, data.hex())
        assert all(type(got[k]) is type(want[k]) for k in want), (name, data.hex())


def test_pack_takes_positional_values_in_dbc_order_and_checks_the_count():
    layout = CODEC.layout("TensionSetpoint")
    assert layout.pack(1.0, 2.0, 3.0, 4.0, 7) == DB.get_message_by_name("TensionSetpoint").encode(
        {"Tension0": 1.0, "Tension1": 2.0, "Tension2": 3.0, "Tension3": 4.0, "Counter": 7}, strict=True)
    with pytest.raises(LimitError, match="TensionSetpoint"):
        layout.pack(1.0, 2.0, 3.0, 4.0)
    with pytest.raises(LimitError, match="Tension2"):
        layout.pack(1.0, 2.0, 100.5, 4.0, 7)


def test_a_message_the_layouts_do_not_cover_goes_through_cantools():
    dbc = ('VERSION ""\nBS_:\nBU_: A\nBO_ 5 Big: 2 A\n SG_ Word : 7|16@0+ (1,0) [0|65535] "" A\n')
    db = cantools.database.load_string(dbc, database_format="dbc")
    assert not FrameLayout.supports(db.get_message_by_name("Big"))
    codec = Codec(db)
    frame = codec.encode("Big", {"Word": 0x1234})
    assert bytes(frame.data) == b"\x12\x34"
    assert codec.decode(frame).signals == {"Word": 0x1234}
    with pytest.raises(LimitError):
        codec.encode("Big", {"Word": 70000})
