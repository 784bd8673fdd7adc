"""The emulator's control channel: the token on every request, and RIG.toml's ranges on every value."""

from __future__ import annotations

import pytest

from crhil.errors import ConfigError
from firmware_interface.simrig import ControlServer, RemoteSimControl, SimulatedRig, new_control_token
from tests.integration.test_strangers_two_process import ask


@pytest.fixture
def served():
    with SimulatedRig() as sim:
        token = new_control_token()
        server = ControlServer(sim.emulator, 0, token=token)
        control = RemoteSimControl(server.port, token=token)
        try:
            yield sim, server, control, token
        finally:
            control.close()
            server.close()


def test_a_request_without_the_token_is_refused_and_changes_nothing(served) -> None:
    sim, server, _, token = served
    assert ask(server.port, {"op": "silence", "args": ["tendon0"]}) == {"ok": False, "error": "unauthorized"}
    assert ask(server.port, {"op": "truth", "args": [], "token": token[:-1] + "x"})["error"] == "unauthorized"
    assert sim.control.injections().silent_nodes == ()
    assert server.refused == 2
    assert ask(server.port, {"op": "ping", "args": [], "token": token}) == {"ok": True, "value": "pong"}


@pytest.mark.parametrize("op,args,words", [
    ("set_delay", [5.0], "set_delay: delay_s must lie in [0, 1] s"),
    ("set_delay", [float("nan")], "set_delay: delay_s must be a finite number"),
    ("set_drop_rate", [1.5], "set_drop_rate: probability must lie in [0, 1]"),
    ("hang_reference_mass", [0, 100.0], "hang_reference_mass: mass_kg must lie in [0, 9.18] kg"),
])
def test_an_injection_outside_the_rig_ranges_is_refused(served, op, args, words) -> None:
    sim, server, control, _ = served
    with pytest.raises(ConfigError) as info:
        getattr(control, op)(*args)
    assert words in str(info.value)
    assert sim.control.injections().delay_s == 0.0
    control.set_delay(0.5)  # inside the range: accepted
    assert sim.control.injections().delay_s == 0.5 and control.injections() == sim.control.injections()


def test_what_is_injected_reads_the_same_over_the_channel(served) -> None:
    sim, _, control, _ = served
    control.set_drop_rate(0.25)
    control.silence("elongation")
    control.stick_sensor(2)
    control.hang_reference_mass(1, 0.5)
    now = sim.control.injections()
    assert (now.drop_rate, now.silent_nodes, now.stuck_sensors) == (0.25, ("elongation",), (2,))
    assert now.reference_masses_kg == (None, 0.5, None, None)
    assert control.injections() == now
