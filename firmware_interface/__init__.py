"""The rig's CAN interface: protocol (DBC), host driver, and a firmware emulator.

- ``crhil_drives.dbc``: the protocol, single source of truth (see README.md).
- ``Codec``: cantools encode (strict) / decode (never raises) of its frames.
- ``HostDriver``: the host client over any python-can bus.
- ``Emulator``: the five drives and the true robot, a second node on the bus.
- ``SimulatedRig``: driver + emulator on a private virtual bus and one simulated clock.
- ``open_bus`` / ``add_bus_arguments``: bus choice as configuration.
- ``bus_budget``: worst-case bus load of the control cycle.
"""

from firmware_interface.budget import BusBudget, bus_budget, frame_bits_worst_case
from firmware_interface.bus import (
    DEFAULT_BITRATE,
    DEFAULT_CHANNEL,
    DEFAULT_INTERFACE,
    add_bus_arguments,
    bus_from_args,
    open_bus,
)
from firmware_interface.driver import RX, TX, DriverCounters, Feedback, FrameHook, HostDriver, NodeStatus
from firmware_interface.emulator import Emulator, EmulatorCounters, GroundTruth
from firmware_interface.operator import Operator, PromptOperator, ReferenceLoad, SimulatedOperator
from firmware_interface.plant import Plant, PlantEvent, PlantState
from firmware_interface.protocol import (
    DEFAULT_CONTROL_RATE_HZ,
    NODE_NAMES,
    TENDON_COUNT,
    Codec,
    Command,
    DriveState,
    FaultCode,
    HostState,
    dbc_path,
    load_database,
)
from firmware_interface.rig import RigParameters, load_rig, rig_from_dict
from firmware_interface.simrig import SimulatedRig

__all__ = [
    "DEFAULT_BITRATE", "DEFAULT_CHANNEL", "DEFAULT_CONTROL_RATE_HZ", "DEFAULT_INTERFACE", "NODE_NAMES",
    "RX", "TENDON_COUNT", "TX",
    "BusBudget", "Codec", "Command", "DriveState", "DriverCounters", "Emulator", "EmulatorCounters",
    "FaultCode", "Feedback", "FrameHook", "GroundTruth", "HostDriver", "HostState", "NodeStatus", "Operator",
    "Plant", "PlantEvent", "PlantState", "PromptOperator", "ReferenceLoad", "RigParameters",
    "SimulatedOperator", "SimulatedRig",
    "add_bus_arguments", "bus_budget", "bus_from_args", "dbc_path", "frame_bits_worst_case",
    "load_database", "load_rig", "open_bus", "rig_from_dict",
]
