"""Requests the host makes of the person at the rig, and who answers them.

Calibration needs physical actions no frame can perform, such as hanging a
known mass on a load cell. The host code states the action as a request
value and hands it to an ``Operator``: on the rig a person reads the prompt
and confirms; in simulation ``SimulatedOperator`` performs it through the
simulated rig's ``SimControl``. The calibration code cannot tell which answered.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from firmware_interface.rig import STANDARD_GRAVITY_M_PER_S2


@dataclass(frozen=True, slots=True)
class ReferenceLoad:
    """Hang ``mass_kg`` on ``tendon``'s load cell (tendon detached, drive disabled); None removes it."""

    tendon: int
    mass_kg: float | None

    @property
    def force_n(self) -> float:
        """The weight the load cell should read once it hangs [N]."""
        return 0.0 if self.mass_kg is None else self.mass_kg * STANDARD_GRAVITY_M_PER_S2

    def prompt(self) -> str:
        if self.mass_kg is None:
            return (f"Remove the reference mass from tendon {self.tendon}'s load cell and reattach the tendon, "
                    "then press Enter.")
        return (f"Disable drive tendon{self.tendon}, detach its tendon and hang the {self.mass_kg:.3f} kg "
                "reference mass on its load cell, then press Enter.")


class Operator(Protocol):
    """Whoever performs the physical steps the host asks for; returns when done."""

    def reference_load(self, request: ReferenceLoad) -> None: ...


class PromptOperator:
    """A person at the rig: shows the prompt and waits for confirmation.

    ``ask`` is the prompt function (``input`` on a terminal; the CLI passes
    its own so no library code prints).
    """

    def __init__(self, ask: Callable[[str], object]) -> None:
        self._ask = ask

    def reference_load(self, request: ReferenceLoad) -> None:
        self._ask(request.prompt())


class _HangsMasses(Protocol):
    def hang_reference_mass(self, tendon: int, mass_kg: float | None) -> None: ...


class SimulatedOperator:
    """Answers requests by acting on a simulated rig through its ``SimControl``."""

    def __init__(self, control: _HangsMasses) -> None:
        self._control = control
        self.requests: list[ReferenceLoad] = []

    def reference_load(self, request: ReferenceLoad) -> None:
        self.requests.append(request)
        self._control.hang_reference_mass(request.tendon, request.mass_kg)
