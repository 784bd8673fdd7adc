"""Strangers on the bus, through ``crhil execute --sim --fast``.

A third party on the rig's bus sends frames with the host's own ids
(forged setpoints asking for 60 N) or from a node the DBC does not have:
the run stops (``foreign_frame``, exit 3) through the safe end, and the
log says what came and whose counter it carried.
"""

from __future__ import annotations

import json

import can
import pytest

from crhil.records.run_log import read_run_log
from firmware_interface.protocol import Codec
from tests.conftest import PLANS
from tests.integration.test_safe_end import assert_safe_end

PLAN = str(PLANS / "scenario2.mcap")
FORGE_AT_NS = 3_000_000_000


def _forger(monkeypatch, make_frame) -> None:  # type: ignore[no-untyped-def]
    """From 3 s on the rig's clock, a stranger's frame on the rig's bus every 10 ms (sent from the drives' side)."""
    from firmware_interface.emulator import Emulator

    tick = Emulator.tick
    last = [0]

    def tick_and_forge(self, t_ns):  # type: ignore[no-untyped-def]
        tick(self, t_ns)
        if t_ns >= FORGE_AT_NS and t_ns - last[0] >= 10_000_000:
            last[0] = t_ns
            self.bus.send(make_frame())

    monkeypatch.setattr(Emulator, "tick", tick_and_forge)


def _execute(tmp_path, capsys):  # type: ignore[no-untyped-def]
    from crhil.cli import main

    log_path = tmp_path / "run.mcap"
    code = main(["execute", PLAN, "--sim", "--fast", "--log", str(log_path), "--json"])
    out = capsys.readouterr()
    return code, json.loads(out.out), out.err, read_run_log(log_path)


@pytest.mark.parametrize("frame,words", [
    (lambda: Codec().encode("TensionSetpoint", {"Tension0": 60.0, "Tension1": 0.0, "Tension2": 0.0,
                                                 "Tension3": 0.0, "Counter": 7}),
     ["0x100 (TensionSetpoint), which only this host sends", "not this host"]),
    (lambda: Codec().encode("HostCommand", {"Command": 1, "NodeMask": 31}), ["0x001 (HostCommand)"]),
    (lambda: can.Message(arbitration_id=0x707, data=bytes(7), is_extended_id=False),
     ["0x707 from node 7, which the DBC does not have"]),
], ids=["forged-setpoint", "forged-command", "unknown-node"])
def test_a_stranger_on_the_bus_stops_the_run(tmp_path, monkeypatch, capsys, frame, words) -> None:
    _forger(monkeypatch, frame)
    code, s, err, log = _execute(tmp_path, capsys)
    assert code == 3 and s["reason"] == "foreign_frame", s["message"]
    for w in words:
        assert w in s["message"]
    assert "foreign_frame" in err.strip().splitlines()[-1]
    assert_safe_end(log, 3)
    foreign = [e for e in log.payloads("/events") if e["kind"] == "foreign_frame"]
    assert foreign and all(w in foreign[0]["message"] for w in words)
