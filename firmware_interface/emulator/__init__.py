"""The drive emulator: the rig's five drives and the true robot, one module per part of a drive.

- ``drives``: ``Emulator``, the tick that runs the parts, and its ground truth;
- ``node``: the state machine and watchdog every drive shares;
- ``loops``: the tension loop and the elongation stage's position loop;
- ``load_cell`` and ``encoder``: a tendon drive's sensors;
- ``link``: the bus side, with injected frame loss and delay;
- ``dispatch``: host frames routed to the drives, drive frames built (saturated to the DBC's ranges);
- ``faults``: what may be injected, and the timed faults of a RIG.toml;
- ``tracker``: the optional tip tracker's bridge (``TipPosition`` readings).
"""

from firmware_interface.emulator.drives import Emulator, EmulatorCounters, GroundTruth
from firmware_interface.emulator.faults import Injections
from firmware_interface.emulator.node import BOOT_TIME_S

__all__ = ["BOOT_TIME_S", "Emulator", "EmulatorCounters", "GroundTruth", "Injections"]
