"""Rig calibration: routines that drive the rig through ``firmware_interface`` and the file they write.

- ``Calibration``, ``load_calibration``, ``write_calibration``: the calibration
  file and the per-cycle corrections the executor applies
  (``setpoints_to_drive``, ``correct_feedback``, ``corrected_robot``).
- ``run_calibration``: the routines (``ROUTINES``: tare, gain, slack, spool,
  homing, stiffness) on a ``HostDriver``, stopped safely on any failure.
- ``RigSession``: limit-checked, jerk-limited moves and averaged feedback.
- ``SimulatedCalibrationRig``: an emulated rig with a simulated operator.
- ``fitting``: the pure fits (lines, slack hinge, home offset, stiffness).

Names are imported on first use, so loading a calibration file does not
import python-can, cantools or ruckig.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from calibration.file import (  # noqa: F401
        ROUTINE_ORDER,
        ROUTINE_VERSIONS,
        SCHEMA_VERSION,
        Calibration,
        RoutineRecord,
        calibration_from_dict,
        load_calibration,
        write_calibration,
    )
    from calibration.fitting import FitError  # noqa: F401
    from calibration.routines import ROUTINES, CalibrationSettings  # noqa: F401
    from calibration.runner import CalibrationError, CalibrationRun, resolve_routines, run_calibration  # noqa: F401
    from calibration.session import RigSession, Sample  # noqa: F401
    from calibration.simulated import SimulatedCalibrationRig, exact_calibration  # noqa: F401

_EXPORTS = {
    "file": ("ROUTINE_ORDER", "ROUTINE_VERSIONS", "SCHEMA_VERSION", "Calibration", "RoutineRecord",
             "calibration_from_dict", "load_calibration", "write_calibration"),
    "fitting": ("FitError",),
    "routines": ("ROUTINES", "CalibrationSettings"),
    "runner": ("CalibrationError", "CalibrationRun", "resolve_routines", "run_calibration"),
    "session": ("RigSession", "Sample"),
    "simulated": ("SimulatedCalibrationRig", "exact_calibration"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'calibration' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"calibration.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
