"""Run logs: written incrementally, readable after a crash, foreign files refused."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading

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
log.sync()  # the writer thread has written and flushed all of it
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


def test_sigkill_mid_run_leaves_every_record_up_to_the_cut_in_order(tmp_path) -> None:
    # The writer keeps going while the kill lands: whatever the writer thread
    # was doing, the file reads back as a gapless prefix of what was queued,
    # at least everything before the last sync.
    path = tmp_path / "sigkilled.mcap"
    code = f"""
import time
import can
from crhil.records.run_log import RunLogWriter
log = RunLogWriter({str(path)!r}, metadata={{}}, version="test")
msg = can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False)
for i in range(1_000_000):
    log.frame(i, "tx", msg)
    log.event(i, "tick", str(i))
    log.flush()
    if i == 200:
        log.sync()
        print("synced", flush=True)
    time.sleep(0.0002)
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "synced"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    run = read_run_log(path)
    assert not run.complete
    ticks = [e["message"] for e in run.payloads("/events")]
    assert len(ticks) >= 201 and ticks == [str(i) for i in range(len(ticks))]
    frames = run.frames()
    assert len(frames) >= 201 and [f["t_ns"] for f in frames] == list(range(len(frames)))


class _Recorder:
    def __init__(self) -> None:
        self.seen: list[tuple[str, object]] = []
        self.threads: set[str] = set()

    def publish(self, topic, t_ns, payload) -> None:
        self.seen.append((topic, payload))
        self.threads.add(threading.current_thread().name)


def test_the_writer_thread_encodes_writes_and_feeds_the_sinks_in_call_order(tmp_path) -> None:
    sink = _Recorder()
    with RunLogWriter(tmp_path / "run.mcap", metadata={}, version="test") as log:
        log.add_sink(sink)
        for i in range(100):
            log.write("/setpoints", i, {"t_s": i * 1e-3, "tau": [float(i), 0.0, 0.05]})
            log.frame(i, "tx", can.Message(arbitration_id=0x100 + i % 4, data=b"\x01", is_extended_id=False))
            log.flush()
        log.event(100, "end", "done", reason="completed")
        counts = dict(log.counts)
    run = read_run_log(tmp_path / "run.mcap")
    assert run.complete
    assert [p["tau"][0] for p in run.payloads("/setpoints")] == [float(i) for i in range(100)]
    assert counts["/setpoints"] == 100 and counts["/can/frames"] == 100 == len(run.frames())
    assert counts["/events"] == counts["/log"] == 1 == len(run.payloads("/log"))
    assert [t for t, _ in sink.seen] == ["/setpoints"] * 100 + ["/events"]
    assert sink.threads == {"crhil-run-log"}  # never the caller's thread


def test_a_record_that_cannot_be_encoded_is_raised_by_the_next_call_once(tmp_path) -> None:
    path = tmp_path / "run.mcap"
    log = RunLogWriter(path, metadata={}, version="test")
    log.write("/feedback", 1, {"tensions_n": [object()]})  # not JSON: fails on the writer thread
    with pytest.raises(RecordFileError, match=r"run\.mcap: run log: cannot write a /feedback record at 1 ns"):
        log.sync()
    # Reported once: the safe end can still log its ramp and end event.
    log.event(2, "end", "stopped", reason="bad_input")
    log.close()
    run = read_run_log(path)
    assert run.complete and run.payloads("/feedback") == [] and run.end()["reason"] == "bad_input"
    assert log.counts["/feedback"] == 0 and log.counts["/events"] == 1


def test_an_error_never_reported_is_raised_by_close(tmp_path) -> None:
    log = RunLogWriter(tmp_path / "run.mcap", metadata={}, version="test")
    log.write("/setpoints", 1, {"tau": {1, 2}})  # a set: not JSON
    with pytest.raises(RecordFileError, match="/setpoints"):
        log.close()
    assert read_run_log(tmp_path / "run.mcap").complete
