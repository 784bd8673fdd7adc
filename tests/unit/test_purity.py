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
