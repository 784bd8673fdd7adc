"""The run log of ``crhil execute``: an MCAP file written as the run goes.

Records are written unchunked, off the control cycle by a writer thread
that flushes the file after every cycle's batch, so a process that is
killed still leaves every record but the last few milliseconds' (what was
still queued; see ``RunLogWriter``); ``read_run_log`` reads such a file with
the streaming reader (the indexed reader sees a file without footer as
empty). ``close`` writes the MCAP summary section and footer.

Topics: JSON messages, each with the JSON schema ``crhil.records.topics``
gives it: ``/can/frames``, ``/setpoints``, ``/feedback``, ``/estimate``,
``/events``, ``/loop/timing``, ``/truth`` (simulated runs); and Foxglove's own messages, protobuf with the
SDK's schemas (``crhil.records.foxglove``): ``/backbone``
(``foxglove.SceneUpdate``) and ``/log`` (``foxglove.Log``, one per event;
``read_run_log`` keeps these as bytes). Every run that started ends with an
``end`` event (``reason``, ``exit_code``: the same as the process's) and
then a ``summary`` event. Metadata records ``crhil`` (version, schema
version) and ``config`` (the resolved robot, problem, plan and run
configuration as JSON strings).
"""

from __future__ import annotations

import json
import queue
import threading
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from crhil.errors import RecordFileError
from crhil.io_paths import create_exclusive
from crhil.records import foxglove
from crhil.records.topics import RUN_LOG

# 2: /estimate spells lambda "lambda" (1 wrote "lam"); every JSON topic forbids keys its schema lacks.
RUN_LOG_SCHEMA_VERSION = 2
PROFILE = "crhil-run"

BACKBONE_TOPIC = "/backbone"
LOG_TOPIC = "/log"


class RunLogWriter:
    """Writes one run log; use as a context manager.

    The calls (``write``, ``frame``, ``event``, ``backbone``, ``flush``) only
    queue their record and return: a writer thread encodes it (JSON,
    protobuf), writes it, feeds the sinks, and flushes the file after every
    batch (each ``flush``, once per control cycle). So the control cycle pays
    for a queue put, not for encoding and a system call. What a kill loses
    is what was still queued: the records of the last cycle or two, a few
    milliseconds (``sync`` waits until everything queued is in the file).
    Records are written in call order with their sequence numbers, so a run
    on a simulated clock writes the same bytes every time. An error on the
    writer thread (a record that cannot be encoded, a failed write, a sink
    that raised) is raised as a ``RecordFileError`` by the next call (or by
    ``close``), once; the records after it are still written, so a safe
    end can still log its ramp and its ``end`` event. ``close`` drains the
    queue, writes the summary section and footer, and ends the thread.

    The queue is unbounded: a disk that stalls costs memory, never a cycle.
    The writer thread keeps the scheduling of the thread that made the log
    (``SCHED_FIFO`` in a real-time run, one priority below the cycle through
    ``thread_setup``): it holds the interpreter lock the
    cycle needs while it encodes, and at normal priority any other process
    could preempt it there and stall the cycle behind it (measured: 500 Hz
    emulated runs on a loaded machine overran 11-13 % with the writer at
    normal priority, 5-9 % without).

    Parameters
    ----------
    path
        Output file (parent directories are created).
    metadata
        JSON-serialisable configuration, stored as the ``config`` metadata record.
    version
        crhil version string.
    thread_setup
        Called first thing on the writer thread (a real-time run sets its priority there).
    """

    def __init__(self, path: str | Path, *, metadata: dict[str, Any], version: str,
                 thread_setup: Callable[[], None] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file: IO[bytes] = create_exclusive(self.path)
        except FileExistsError:
            raise RecordFileError(f"{self.path}: exists; a run log never replaces a file or follows a symbolic "
                                  "link (name a new one)") from None
        except OSError as exc:
            raise RecordFileError(f"{self.path}: cannot write run log: {exc.strerror or exc}") from None
        self._writer = Writer(
            self._file, use_chunking=False, compression=CompressionType.NONE,
        )
        self._writer.start(profile=PROFILE, library=f"crhil {version}")
        self._channels: dict[str, int] = {}
        self._sinks: list[Any] = []
        self.counts: dict[str, int] = defaultdict(int)
        for json_topic in RUN_LOG:
            schema = json_topic.schema()
            sid = self._writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            self._channels[json_topic.name] = self._writer.register_channel(json_topic.name, "json", sid)
        for topic, name in ((BACKBONE_TOPIC, foxglove.SCENE_UPDATE_SCHEMA_NAME), (LOG_TOPIC, foxglove.LOG_SCHEMA_NAME)):
            _, encoding, data = foxglove.official_schema(name)
            sid = self._writer.register_schema(name, encoding, data)
            self._channels[topic] = self._writer.register_channel(topic, foxglove.ENCODING, sid)
        self._writer.add_metadata(
            "crhil", {"version": version, "run_log_schema_version": str(RUN_LOG_SCHEMA_VERSION)}
        )
        self._writer.add_metadata("config", {k: json.dumps(v) for k, v in metadata.items()})
        self._file.flush()
        self._sequence = 0  # the writer thread's
        self._closed = False
        # The caller's side: counts and the cycle's frames, under one lock (the
        # cycle and a worker may both record).
        self._lock = threading.Lock()
        self._frames: list[tuple[int, str, int, bool, int, bytes]] = []
        # Records wait in ``_batch`` (one list per cycle) until ``flush`` queues
        # them: one queue put, one wake-up of the writer per cycle.
        self._batch: list[tuple[Any, ...]] = []
        self._queue: queue.SimpleQueue[list[tuple[Any, ...]] | None] = queue.SimpleQueue()
        self._error: RecordFileError | None = None
        self._error_raised = False
        self._thread_setup = thread_setup
        self._thread = threading.Thread(target=self._drain, name="crhil-run-log", daemon=True)
        self._thread.start()

    def add_sink(self, sink: Any) -> None:
        """Tee every later record into ``sink.publish(topic, t_ns, payload)``.

        ``payload`` is the JSON message (a dict, not to be modified) or, on
        ``/backbone``, the encoded ``foxglove.SceneUpdate``. A sink is called
        from the writer thread, after the record is written, and must only
        store and return (``LiveView``).
        """
        self._sinks.append(sink)

    # -- the caller's side: queue and return ----------------------------------------
    def _check(self) -> None:
        if self._error is not None and not self._error_raised:
            self._error_raised = True
            raise self._error

    def write(self, topic: str, t_ns: int, payload: dict[str, Any]) -> None:
        """Append one JSON message on ``topic`` at log time ``t_ns``.

        ``payload`` belongs to the log from here on: it is encoded later, on
        the writer thread, and must not be modified.
        """
        self._check()
        with self._lock:
            if self._closed:
                return
            self.counts[topic] += 1
            self._batch.append(("json", topic, int(t_ns), payload))

    def frame(self, t_ns: int, direction: str, msg: Any) -> None:
        """Record one CAN frame (a ``can.Message``) sent (``tx``) or received (``rx``).

        Frames are buffered and written as one record per ``flush`` (per
        control cycle): one MCAP record per frame costs more than the cycle
        budget allows. ``frames_logged`` counts frames, not records.
        """
        self._check()
        record = (int(t_ns), direction, int(msg.arbitration_id), bool(msg.is_extended_id), int(msg.dlc),
                  bytes(msg.data))
        with self._lock:
            if not self._closed:
                self._frames.append(record)

    def event(self, t_ns: int, kind: str, message: str, **extra: Any) -> None:
        """Record an event on ``/events`` (JSON, with ``extra``) and as a ``foxglove.Log`` line on ``/log``."""
        self._check()
        with self._lock:
            if self._closed:
                return
            self.counts["/events"] += 1
            self.counts[LOG_TOPIC] += 1
            self._batch.append(("event", int(t_ns), kind, message, {"kind": kind, "message": message, **extra}))

    def backbone(self, t_ns: int, entities: list[Any]) -> None:
        """Record a ``foxglove.SceneUpdate`` of ``entities`` (``foxglove.backbone_entity``) on ``/backbone``."""
        self._check()
        with self._lock:
            if self._closed:
                return
            self.counts[BACKBONE_TOPIC] += 1
            self._batch.append(("backbone", int(t_ns), list(entities)))

    def _hand_over(self, *last: tuple[Any, ...]) -> None:
        """Queue the batch (the cycle's frames last, as one record), then ``last``; under the lock."""
        batch, self._batch = self._batch, []
        if self._frames:
            frames, self._frames = self._frames, []
            self.counts["/can/frames"] += len(frames)
            batch.append(("frames", frames))
        batch.extend(last)
        self._queue.put(batch)

    def flush(self) -> None:
        """End the cycle's batch: its frames become one record, and the writer flushes the file after it."""
        self._check()
        with self._lock:
            if self._closed:
                return
            self._hand_over(("flush",))

    def sync(self) -> None:
        """Flush, and wait until everything queued so far is written and flushed to the file."""
        self.flush()
        done = threading.Event()
        with self._lock:
            if self._closed:
                return
            self._queue.put([("sync", done)])
        while not done.wait(0.1):
            if not self._thread.is_alive():
                break
        self._check()

    def close(self) -> None:
        """Write what is queued, the summary section and the footer; then an unreported error is raised."""
        with self._lock:
            if self._closed:
                return
            self._hand_over()
            self._closed = True
            self._queue.put(None)
        self._thread.join()
        self._check()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread -----------------------------------------------------------
    def _drain(self) -> None:
        if self._thread_setup is not None:
            self._guarded("setting up the writer thread", self._thread_setup)
        get, get_nowait = self._queue.get, self._queue.get_nowait
        try:
            while True:
                batch = get()
                dirty = False
                waiting: list[threading.Event] = []
                while True:  # everything queued so far, then one flush
                    if batch is None:
                        self._finish()
                        for done in waiting:
                            done.set()
                        return
                    for item in batch:
                        kind = item[0]
                        if kind == "flush":
                            dirty = True
                        elif kind == "sync":
                            waiting.append(item[1])
                        else:
                            self._record(item)
                    try:
                        batch = get_nowait()
                    except queue.Empty:
                        break
                if dirty or waiting:
                    self._guarded("flushing", self._file.flush)
                for done in waiting:
                    done.set()
        finally:
            # Whatever happened, nobody stays blocked in ``sync``.
            while True:
                try:
                    left = get_nowait()
                except queue.Empty:
                    break
                for item in left or ():
                    if item[0] == "sync":
                        item[1].set()

    def _finish(self) -> None:
        try:
            self._guarded("writing the footer", self._writer.finish)
        finally:
            self._guarded("closing", self._file.close)

    def _guarded(self, what: str, call: Callable[[], Any]) -> None:
        try:
            call()
        except Exception as exc:  # noqa: BLE001 — reported to the caller, never lost
            self._fail(f"{what}: {type(exc).__name__}: {exc}")

    def _fail(self, why: str) -> None:
        if self._error is None:
            self._error = RecordFileError(f"{self.path}: run log: {why}")

    def _record(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        # (topic, t_ns, encode) in order, and what the sinks get.
        if kind == "json":
            _, topic, t_ns, payload = item
            parts = [(topic, lambda: json.dumps(payload).encode())]
            shown: tuple[str, Any] | None = (topic, payload)
        elif kind == "frames":
            frames = item[1]
            # The batch's time: its first frame's (a frame at 0 takes the next one's).
            t_ns = next((f[0] for f in frames if f[0]), 0)
            parts = [("/can/frames", lambda: _encode_frames(frames))]
            shown = None
        elif kind == "event":
            _, t_ns, event_kind, message, payload = item
            parts = [("/events", lambda: json.dumps(payload).encode()),
                     (LOG_TOPIC, lambda: foxglove.log_message(t_ns, event_kind, message))]
            shown = ("/events", payload)
        else:  # backbone
            _, t_ns, entities = item
            parts = [(BACKBONE_TOPIC, lambda: foxglove.scene_update(entities))]
            shown = (BACKBONE_TOPIC, None)  # the sinks get the encoded scene
        written: dict[str, bytes] = {}
        for k, (topic, encode) in enumerate(parts):
            try:
                written[topic] = encode()
                self._add(topic, t_ns, written[topic])
            except Exception as exc:  # noqa: BLE001 — reported to the caller, never lost
                self._fail(f"cannot write a {topic} record at {t_ns} ns: {type(exc).__name__}: {exc}")
                with self._lock:  # the counts say what the file holds
                    for lost, _ in parts[k:]:
                        self.counts[lost] -= len(item[1]) if kind == "frames" else 1
                return
        if shown is not None:
            topic, payload = shown
            if payload is None:
                payload = written[topic]
            for sink in self._sinks:
                try:
                    sink.publish(topic, t_ns, payload)
                except Exception as exc:  # noqa: BLE001 — reported to the caller, never lost
                    self._fail(f"sink {type(sink).__name__} failed on {shown[0]}: {type(exc).__name__}: {exc}")

    def _add(self, topic: str, t_ns: int, data: bytes) -> None:
        self._sequence += 1
        self._writer.add_message(self._channels[topic], t_ns, data, t_ns, self._sequence)


def _encode_frames(frames: list[tuple[int, str, int, bool, int, bytes]]) -> bytes:
    """One ``/can/frames`` message (JSON) from (t_ns, direction, id, extended, dlc, data) tuples."""
    return ('{"frames":[' + ",".join(
        f'{{"t_ns":{t},"direction":"{d}","arbitration_id":{a},'
        f'"is_extended_id":{"true" if x else "false"},"dlc":{n},"data":"{b.hex()}"}}'
        for t, d, a, x, n, b in frames) + "]}").encode()


@dataclass
class RunLog:
    """What a run log holds: metadata and messages by topic, in order (JSON decoded; Foxglove protobuf as bytes)."""

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: dict[str, list[tuple[int, Any]]] = field(default_factory=lambda: defaultdict(list))
    complete: bool = False

    def config(self) -> dict[str, Any]:
        return {k: json.loads(v) for k, v in self.metadata.get("config", {}).items()}

    def payloads(self, topic: str) -> list[Any]:
        return [p for _, p in self.messages.get(topic, [])]

    def end(self) -> dict[str, Any] | None:
        """The run's ``end`` event (``reason``, ``exit_code``, ``message``), or None if it never ended."""
        ends = [e for e in self.payloads("/events") if e.get("kind") == "end"]
        return ends[-1] if ends else None

    def frames(self) -> list[dict[str, Any]]:
        """Every logged CAN frame, in order."""
        return [f for batch in self.payloads("/can/frames") for f in batch["frames"]]


def read_run_log(path: str | Path) -> RunLog:
    """Read a run log, complete or cut short; a foreign file is a RecordFileError."""
    p = Path(path)
    log = RunLog()
    topics: dict[int, str] = {}
    binary: set[int] = set()  # channels whose messages are kept as bytes (Foxglove protobuf)
    try:
        with p.open("rb") as fh:
            for record in StreamReader(fh, skip_magic=False).records:
                if isinstance(record, Metadata):
                    log.metadata[record.name] = dict(record.metadata)
                elif type(record).__name__ == "Channel":
                    topics[record.id] = record.topic  # type: ignore[attr-defined]
                    if record.message_encoding != "json":  # type: ignore[attr-defined]
                        binary.add(record.id)  # type: ignore[attr-defined]
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id, "?")
                    payload = bytes(record.data) if record.channel_id in binary else json.loads(record.data)
                    log.messages[topic].append((record.log_time, payload))
                elif type(record).__name__ == "Footer":
                    log.complete = True
    except FileNotFoundError:
        raise RecordFileError(f"{p}: no such file") from None
    except (McapError, ValueError, EOFError, OSError) as exc:
        # A cut-off tail is expected after a crash: keep what was read.
        if not log.metadata:
            raise RecordFileError(f"{p}: not a crhil run log ({exc})") from None
    except Exception as exc:  # noqa: BLE001 — the mcap reader raises assorted errors on junk
        if not log.metadata:
            raise RecordFileError(f"{p}: not a crhil run log ({type(exc).__name__})") from None
    if "crhil" not in log.metadata:
        raise RecordFileError(f"{p}: not a crhil run log (no crhil metadata)")
    return log
