"""The math imports no CAN, files-as-records, clocks or threads."""

from __future__ import annotations

import subprocess
import sys


def test_math_modules_do_not_import_io_libraries() -> None:
    code = (
        "import sys, crhil.model, crhil.config\n"
        "bad = [m for m in ('can', 'mcap', 'cantools', 'threading_extra') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_loading_the_compiled_model_keeps_subnormals() -> None:
    # A library linked with -ffast-math would switch the process to flush-to-zero.
    code = (
        "import numpy as np\n"
        "from crhil.model import RobotParameters, StaticsModel, World\n"
        "m = StaticsModel(RobotParameters(), World())\n"
        "m.solve(np.array([3.0, 0.0, 0.08]))\n"
        "print(m.compiled, (np.array([1e-310]) * np.array([1.0]))[0] > 0.0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]
