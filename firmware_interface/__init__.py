"""The rig's CAN interface: protocol (DBC), host driver, and a firmware emulator.

- ``crhil_drives.dbc``: the protocol, single source of truth (see README.md).
- ``Codec``: strict encode / decode (never raises) of its frames, through layouts
  derived from the DBC at start (``FrameLayout``; cantools for any other message).
- ``HostDriver``: the host client over any python-can bus.
- ``Emulator``: the five drives and the true robot, a second node on the bus.
- ``SimulatedRig`` / ``InProcessRig`` / ``EmulatorProcess``: the simulated rig in this
  process (private virtual bus) or its own (``crhil sim``), with a ``SimControl``.
- ``open_bus`` / ``choose_bus`` / ``add_bus_arguments``: exactly the bus given, or the operator's
  default (python-can's configuration, else socketcan on can0).
- ``bus_budget``: worst-case bus load of the control cycle.

Names are imported on first use, so ``crhil`` commands that only register
``--interface`` options do not pay for python-can, cantools and the model.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the same names, eagerly, for type checkers and IDEs
    from firmware_interface.budget import BusBudget, bus_budget, frame_bits_worst_case  # noqa: F401
    from firmware_interface.bus import (  # noqa: F401
        DEFAULT_BITRATE,
        DEFAULT_CHANNEL,
        DEFAULT_INTERFACE,
        BusChoice,
        add_bus_arguments,
        bus_from_args,
        choose_bus,
        open_bus,
    )
    from firmware_interface.driver import (  # noqa: F401
        RX,
        TX,
        DriverCounters,
        Feedback,
        FrameHook,
        HostDriver,
        NodeStatus,
    )
    from firmware_interface.emulator import Emulator, EmulatorCounters, GroundTruth  # noqa: F401
    from firmware_interface.operator import (  # noqa: F401
        Operator,
        PromptOperator,
        ReferenceLoad,
        SimulatedOperator,
    )
    from firmware_interface.plant import Plant, PlantEvent, PlantState  # noqa: F401
    from firmware_interface.protocol import (  # noqa: F401
        DEFAULT_CONTROL_RATE_HZ,
        NODE_NAMES,
        TENDON_COUNT,
        Codec,
        Command,
        DriveState,
        FaultCode,
        HostState,
        TrackerStatus,
        dbc_path,
        load_database,
    )
    from firmware_interface.rig import RigParameters, TipTrackerRig, load_rig, rig_from_dict  # noqa: F401
    from firmware_interface.simrig import (  # noqa: F401
        EmulatorProcess,
        InProcessRig,
        LocalSimControl,
        RemoteSimControl,
        SimControl,
        SimulatedRig,
    )

_EXPORTS = {
    "budget": ("BusBudget", "bus_budget", "frame_bits_worst_case"),
    "bus": ("DEFAULT_BITRATE", "DEFAULT_CHANNEL", "DEFAULT_INTERFACE", "BusChoice", "add_bus_arguments",
            "bus_from_args", "choose_bus", "open_bus"),
    "driver": ("RX", "TX", "DriverCounters", "Feedback", "FrameHook", "HostDriver", "NodeStatus"),
    "emulator": ("Emulator", "EmulatorCounters", "GroundTruth"),
    "operator": ("Operator", "PromptOperator", "ReferenceLoad", "SimulatedOperator"),
    "plant": ("Plant", "PlantEvent", "PlantState"),
    "protocol": ("DEFAULT_CONTROL_RATE_HZ", "NODE_NAMES", "TENDON_COUNT", "Codec", "Command", "DriveState",
                 "FaultCode", "HostState", "TrackerStatus", "dbc_path", "load_database"),
    "rig": ("RigParameters", "TipTrackerRig", "load_rig", "rig_from_dict"),
    "simrig": ("EmulatorProcess", "InProcessRig", "LocalSimControl", "RemoteSimControl", "SimControl",
               "SimulatedRig"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'firmware_interface' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"firmware_interface.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
