"""The run log of ``crhil execute``: an MCAP file written as the run goes.

Records are written unchunked and the file is flushed every cycle, so a
process that is killed still leaves every record up to its last flush;
``read_run_log`` reads such a file with the streaming reader (the indexed
reader sees a file without footer as empty). ``close`` writes the summary.

Topics: JSON messages, each with a JSON schema: ``/can/frames``,
``/setpoints``, ``/feedback``, ``/estimate``, ``/events``, ``/loop/timing``,
``/truth`` (simulated runs); and Foxglove's own messages, protobuf with the
SDK's schemas (``crhil.records.foxglove``): ``/backbone``
(``foxglove.SceneUpdate``) and ``/log`` (``foxglove.Log``, one per event;
``read_run_log`` keeps these as bytes). Metadata records
``crhil`` (version, schema version) and ``config`` (the resolved robot,
problem, plan and run configuration as JSON strings).
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from crhil.errors import RecordFileError
from crhil.records import foxglove

RUN_LOG_SCHEMA_VERSION = 1
PROFILE = "crhil-run"

TOPICS: dict[str, dict[str, Any]] = {
    "/can/frames": {
        "title": "crhil.CanFrames",
        "description": "the CAN frames of one control cycle, in bus order",
        "type": "object",
        "properties": {
            "frames": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "t_ns": {"type": "integer"},
                        "direction": {"enum": ["tx", "rx"]},
                        "arbitration_id": {"type": "integer"},
                        "is_extended_id": {"type": "boolean"},
                        "dlc": {"type": "integer"},
                        "data": {"type": "string", "description": "payload, hex"},
                    },
                    "required": ["t_ns", "direction", "arbitration_id", "data"],
                },
            },
        },
        "required": ["frames"],
    },
    "/setpoints": {
        "title": "crhil.Setpoint",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            "tau": {"type": "array", "items": {"type": "number"}},
            "tensions_n": {"type": "array", "items": {"type": "number"}},
            "elongation_m": {"type": "number"},
        },
    },
    "/feedback": {
        "title": "crhil.Feedback",
        "type": "object",
        "properties": {
            "tensions_n": {"type": "array", "items": {"type": "number"}},
            "excursions_m": {"type": "array", "items": {"type": "number"}},
            "elongation_m": {"type": "number"},
        },
    },
    "/estimate": {
        "title": "crhil.Estimate",
        "type": "object",
        "properties": {
            "lambda": {"type": "array", "items": {"type": "number"}},
            "tau": {"type": "array", "items": {"type": "number"}},
            "nis": {"type": "object"},
            "chart": {"type": ["integer", "null"]},
        },
    },
    "/truth": {
        "title": "crhil.Truth",
        "description": "the emulator's true state (simulated runs only)",
        "type": "object",
        "properties": {
            "lambda": {"type": "array", "items": {"type": "number"}},
            "tau": {"type": "array", "items": {"type": "number"}},
            "tip_position_m": {"type": "array", "items": {"type": "number"}},
        },
    },
    "/events": {
        "title": "crhil.Event",
        "type": "object",
        "properties": {"kind": {"type": "string"}, "message": {"type": "string"}},
        "required": ["kind", "message"],
    },
    "/loop/timing": {
        "title": "crhil.LoopTiming",
        "type": "object",
        "properties": {
            "cycle": {"type": "integer"},
            "compute_us": {"type": "number"},
            "lateness_us": {"type": "number"},
            "overrun": {"type": "boolean"},
        },
    },
}
BACKBONE_TOPIC = "/backbone"
LOG_TOPIC = "/log"


class RunLogWriter:
    """Writes one run log; use as a context manager.

    Parameters
    ----------
    path
        Output file (parent directories are created).
    metadata
        JSON-serialisable configuration, stored as the ``config`` metadata record.
    version
        crhil version string.
    """

    def __init__(self, path: str | Path, *, metadata: dict[str, Any], version: str) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file: IO[bytes] = self.path.open("wb")
        except OSError as exc:
            raise RecordFileError(f"{self.path}: cannot write run log: {exc}") from None
        self._writer = Writer(
            self._file, use_chunking=False, compression=CompressionType.NONE,
        )
        self._writer.start(profile=PROFILE, library=f"crhil {version}")
        self._channels: dict[str, int] = {}
        self._sinks: list[Any] = []
        self.counts: dict[str, int] = defaultdict(int)
        for topic, schema in TOPICS.items():
            sid = self._writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic, "json", sid)
        for topic, name in ((BACKBONE_TOPIC, foxglove.SCENE_UPDATE_SCHEMA_NAME), (LOG_TOPIC, foxglove.LOG_SCHEMA_NAME)):
            _, encoding, data = foxglove.official_schema(name)
            sid = self._writer.register_schema(name, encoding, data)
            self._channels[topic] = self._writer.register_channel(topic, foxglove.ENCODING, sid)
        self._writer.add_metadata(
            "crhil", {"version": version, "run_log_schema_version": str(RUN_LOG_SCHEMA_VERSION)}
        )
        self._writer.add_metadata("config", {k: json.dumps(v) for k, v in metadata.items()})
        self._sequence = 0
        self._closed = False
        self._frames: list[str] = []
        self._frames_t_ns = 0
        self._file.flush()

    def add_sink(self, sink: Any) -> None:
        """Tee every later record into ``sink.publish(topic, t_ns, payload)``.

        ``payload`` is the JSON message (a dict, not to be modified) or, on
        ``/backbone``, the encoded ``foxglove.SceneUpdate``. A sink is called
        from the control cycle and must only store and return (``LiveView``).
        """
        self._sinks.append(sink)

    def write(self, topic: str, t_ns: int, payload: dict[str, Any]) -> None:
        """Append one JSON message on ``topic`` at log time ``t_ns``."""
        self._raw(topic, t_ns, json.dumps(payload).encode())
        for sink in self._sinks:
            sink.publish(topic, t_ns, payload)

    def _raw(self, topic: str, t_ns: int, data: bytes) -> None:
        if self._closed:
            return
        self._sequence += 1
        self._writer.add_message(self._channels[topic], int(t_ns), data, int(t_ns), self._sequence)
        self.counts[topic] += 1

    def frame(self, t_ns: int, direction: str, msg: Any) -> None:
        """Record one CAN frame (a ``can.Message``) sent (``tx``) or received (``rx``).

        Frames are buffered and written as one record per ``flush`` (per
        control cycle): one MCAP record per frame costs more than the cycle
        budget allows. ``frames_logged`` counts frames, not records.
        """
        self._frames.append(
            f'{{"t_ns":{int(t_ns)},"direction":"{direction}","arbitration_id":{int(msg.arbitration_id)},'
            f'"is_extended_id":{"true" if msg.is_extended_id else "false"},"dlc":{int(msg.dlc)},'
            f'"data":"{bytes(msg.data).hex()}"}}'
        )
        if not self._frames_t_ns:
            self._frames_t_ns = int(t_ns)

    def _write_frames(self) -> None:
        if self._frames and not self._closed:
            data = ('{"frames":[' + ",".join(self._frames) + "]}").encode()
            self._sequence += 1
            self._writer.add_message(self._channels["/can/frames"], self._frames_t_ns, data,
                                     self._frames_t_ns, self._sequence)
            self.counts["/can/frames"] += len(self._frames)
        self._frames.clear()
        self._frames_t_ns = 0

    def event(self, t_ns: int, kind: str, message: str, **extra: Any) -> None:
        """Record an event on ``/events`` (JSON, with ``extra``) and as a ``foxglove.Log`` line on ``/log``."""
        self.write("/events", t_ns, {"kind": kind, "message": message, **extra})
        self._raw(LOG_TOPIC, t_ns, foxglove.log_message(t_ns, kind, message))

    def backbone(self, t_ns: int, entities: list[Any]) -> None:
        """Record a ``foxglove.SceneUpdate`` of ``entities`` (``foxglove.backbone_entity``) on ``/backbone``."""
        data = foxglove.scene_update(entities)
        self._raw(BACKBONE_TOPIC, t_ns, data)
        for sink in self._sinks:
            sink.publish(BACKBONE_TOPIC, t_ns, data)

    def flush(self) -> None:
        """Write buffered frames and push everything to the file (call once per cycle)."""
        if not self._closed:
            self._write_frames()
            self._file.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._write_frames()
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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
