"""Run logs: written incrementally, readable after a crash, foreign files refused."""

from __future__ import annotations

import subprocess
import sys

import can
import pytest

from crhil.errors import RecordFileError
from crhil.records.run_log import RunLogWriter, read_run_log


def test_round_trip(tmp_path) -> None:
    path = tmp_path / "run.mcap"
    with RunLogWriter(path, metadata={"robot": {"a": 1}}, version="test") as log:
        log.frame(10, "tx", can.Message(arbitration_id=0x101, data=b"\x01\x02", is_extended_id=False))
        log.frame(11, "rx", can.Message(arbitration_id=0x180, data=b"\xff", is_extended_id=False))
        log.event(20, "start", "go")
        log.write("/setpoints", 30, {"t_s": 0.0, "tau": [1, 2, 3]})
    run = read_run_log(path)
    assert run.complete
    assert run.config() == {"robot": {"a": 1}}
    frames = run.frames()
    assert len(frames) == 2 and log.counts["/can/frames"] == 2
    assert frames[0]["data"] == "0102" and frames[0]["arbitration_id"] == 0x101
    assert frames[1]["direction"] == "rx" and frames[1]["t_ns"] == 11
    assert run.payloads("/events")[0]["kind"] == "start"


def test_a_killed_writer_leaves_a_readable_log(tmp_path) -> None:
    path = tmp_path / "killed.mcap"
    code = f"""
import os
from crhil.records.run_log import RunLogWriter
log = RunLogWriter({str(path)!r}, metadata={{}}, version="test")
for i in range(50):
    log.event(i, "tick", str(i))
    log.flush()
os._exit(9)  # no close(), no footer: as if killed
"""
    subprocess.run([sys.executable, "-c", code], check=False)
    run = read_run_log(path)
    assert not run.complete
    assert len(run.payloads("/events")) == 50


def test_foreign_and_missing_files_fail_cleanly(tmp_path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(RecordFileError, match="not a crhil run log"):
        read_run_log(junk)
    with pytest.raises(RecordFileError, match="no such file"):
        read_run_log(tmp_path / "missing.mcap")
