"""Run files nobody can redirect, through ``crhil execute --sim --fast`` (and the other writers).

The default run log's name cannot be guessed ahead (a random suffix), and
every output is created exclusively: a planted symlink is never followed,
an existing file never replaced. A compiled-model cache others can write
is refused before anything loads from it.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil

import pytest

from crhil.records.run_log import read_run_log
from tests.conftest import PLANS


def _main(capsys, *args: object) -> tuple[int, str, str]:
    from crhil.cli import main

    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_symlinks_planted_under_the_old_names_catch_nothing(tmp_path, capsys) -> None:
    plan = tmp_path / "plan.mcap"
    shutil.copy(PLANS / "scenario2.mcap", plan)
    target = tmp_path / "victim"
    target.write_bytes(b"precious")
    now = dt.datetime.now()
    # The predictable PLAN-run-YYYYMMDD-HHMMSS.mcap for the next two minutes.
    for s in range(-5, 120):
        stamp = (now + dt.timedelta(seconds=s)).strftime("%Y%m%d-%H%M%S")
        (tmp_path / f"plan-run-{stamp}.mcap").symlink_to(target)
    code, _, err = _main(capsys, "execute", plan, "--sim", "--fast", "--json")
    assert code == 0, err
    assert target.read_bytes() == b"precious"
    logs = [p for p in tmp_path.glob("plan-run-*.mcap") if not p.is_symlink()]
    assert len(logs) == 1 and len(logs[0].stem.rsplit("-", 1)[1]) == 8, logs
    assert read_run_log(logs[0]).complete


def test_the_default_name_differs_every_time() -> None:
    from pathlib import Path

    from crhil.execution.session import default_log_path

    names = {default_log_path(Path("p.mcap")).name for _ in range(100)}
    assert len(names) == 100


@pytest.mark.parametrize("kind", ["symlink", "file", "dangling"])
def test_a_log_path_that_exists_is_refused_and_left_alone(tmp_path, capsys, kind) -> None:
    target = tmp_path / "victim"
    target.write_bytes(b"precious")
    log = tmp_path / "run.mcap"
    if kind == "symlink":
        log.symlink_to(target)
    elif kind == "dangling":
        log.symlink_to(tmp_path / "nowhere")
    else:
        log.write_bytes(b"old log")
    code, _, err = _main(capsys, "execute", PLANS / "scenario2.mcap", "--sim", "--fast", "--log", log)
    assert code == 2
    (line,) = err.strip().splitlines()
    assert "--log" in line and str(log) in line and ("symbolic link" in line or "exists" in line)
    assert target.read_bytes() == b"precious" and not (tmp_path / "nowhere").exists()
    assert kind != "file" or log.read_bytes() == b"old log"


def test_the_run_log_writer_refuses_a_link_planted_after_the_checks(tmp_path) -> None:
    from crhil.errors import RecordFileError
    from crhil.records.run_log import RunLogWriter

    target = tmp_path / "victim"
    target.write_bytes(b"precious")
    (tmp_path / "run.mcap").symlink_to(target)
    with pytest.raises(RecordFileError, match="never replaces a file or follows a symbolic link"):
        RunLogWriter(tmp_path / "run.mcap", metadata={}, version="test")
    assert target.read_bytes() == b"precious"


def test_a_plot_onto_a_symlink_is_refused(tmp_path, capsys) -> None:
    target = tmp_path / "victim.png"
    target.write_bytes(b"precious")
    (tmp_path / "fig.png").symlink_to(target)
    code, _, err = _main(capsys, "plot", PLANS / "scenario2.mcap", "-o", tmp_path / "fig.png")
    assert code == 2 and "-o" in err and "symbolic link" in err
    assert target.read_bytes() == b"precious"


@pytest.mark.parametrize("mode", [0o777, 0o775, 0o757])
def test_a_cache_others_can_write_is_refused_in_one_line(tmp_path, capsys, monkeypatch, mode) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    os.chmod(cache, mode)
    monkeypatch.setenv("CRHIL_CACHE_DIR", str(cache))
    code, _, err = _main(capsys, "statics", PLANS / "scenario2.toml", "--tau", "0", "0", "0.08")
    assert code == 2
    (line,) = err.strip().splitlines()
    assert str(cache) in line and "writable by others" in line
    assert list(cache.iterdir()) == []


def test_a_missing_cache_is_made_private(tmp_path, capsys, monkeypatch) -> None:
    cache = tmp_path / "new" / "cache"
    monkeypatch.setenv("CRHIL_CACHE_DIR", str(cache))
    old = os.umask(0o002)
    try:
        from crhil.io_paths import check_cache_dir

        check_cache_dir(cache)
    finally:
        os.umask(old)
    assert cache.stat().st_mode & 0o077 == 0
