"""One builder per compiled library: the lock every builder takes, in-process and detached."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from crhil.model.compiled import _build_lock, _locked_build_command


def test_a_second_builder_sees_the_lock_taken(tmp_path: Path) -> None:
    target = tmp_path / "crhil_full_x.so"
    with _build_lock(target) as held:
        assert held
        with _build_lock(target, wait=False) as free:
            assert not free
    with _build_lock(target, wait=False) as free:
        assert free


def test_a_detached_build_waits_for_the_lock_and_skips_a_target_built_meanwhile(tmp_path: Path) -> None:
    target = tmp_path / "crhil_full_x.so"
    marker = tmp_path / "compiled"
    build = _locked_build_command(target, ["sh", "-c", f'echo once >> "{marker}"; touch "{target}"'])
    with _build_lock(target):
        first = subprocess.Popen(build)
        time.sleep(0.5)
        assert first.poll() is None and not marker.exists()  # it waits while another builder works
        target.touch()  # ... which finishes the library
    assert first.wait(timeout=30) == 0
    assert not marker.exists()
    target.unlink()
    assert subprocess.run(build, timeout=30).returncode == 0
    assert marker.read_text() == "once\n"
    assert subprocess.run(build, timeout=30).returncode == 0  # built: nothing to do
    assert marker.read_text() == "once\n"
