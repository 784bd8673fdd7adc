"""Scenes and log lines in plan files and run logs are Foxglove's own messages.

Each is decoded with the schema stored next to it, which must be the
foxglove-sdk's own definition, and read back as what was written.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from foxglove import messages as fm
from google.protobuf.message import DecodeError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from crhil.model import StaticsModel
from crhil.planning import default_config, plan
from crhil.records import foxglove
from crhil.records.plan_file import TOPIC_BACKBONE, TOPIC_OBSTACLES, read_plan, write_plan
from crhil.records.run_log import BACKBONE_TOPIC, LOG_TOPIC, RunLogWriter, read_run_log

SDK = {"foxglove.SceneUpdate": fm.SceneUpdate, "foxglove.Log": fm.Log}


def _stream(path):
    """(topic -> (schema name, encoding, schema data)), [(topic, data)] from a file, complete or not."""
    schemas, channels, out = {}, {}, []
    with path.open("rb") as fh:
        try:
            for r in StreamReader(fh, skip_magic=False).records:
                kind = type(r).__name__
                if kind == "Schema":
                    schemas[r.id] = (r.name, r.encoding, bytes(r.data))
                elif kind == "Channel":
                    channels[r.id] = (r.topic, r.message_encoding, schemas[r.schema_id])
                elif kind == "Message":
                    out.append((channels[r.channel_id][0], bytes(r.data)))
        except Exception:  # noqa: BLE001 — a cut-off tail ends the stream
            pass
    return {t: (e, s) for t, e, s in channels.values()}, out


def _check_official(topic_info, topic, name):
    encoding, (schema_name, schema_encoding, data) = topic_info[topic]
    official = SDK[name].get_schema()
    assert (schema_name, schema_encoding, encoding) == (name, "protobuf", "protobuf")
    assert data == bytes(official.data)


def _write_run_log(path, *, close=True):
    points = np.column_stack([np.zeros(5), np.linspace(0, 1e-3, 5), np.linspace(0, 0.08, 5)])
    log = RunLogWriter(path, metadata={"run": {"sim": True}}, version="test")
    log.event(1_000, "start", "executing p.mcap")
    log.backbone(2_500_000_000, [foxglove.backbone_entity(points, t_ns=2_500_000_000, entity_id="estimate",
                                                          rgba=(0.1, 0.4, 1.0, 1.0))])
    log.event(3_000, "stop", "driver fault", reason="driver_fault")
    log.sync()  # written and flushed by the log's writer thread
    if close:
        log.close()
    return log, points


@pytest.mark.parametrize("complete", [True, False])
def test_run_log_scenes_and_log_lines_decode_with_the_official_schemas(tmp_path, complete):
    path = tmp_path / "run.mcap"
    writer, points = _write_run_log(path, close=complete)
    if not complete:
        # What a kill leaves: the bytes flushed so far, no summary or footer.
        shutil.copy(path, tmp_path / "cut.mcap")
        writer.close()
        path = tmp_path / "cut.mcap"
    info, messages = _stream(path)
    _check_official(info, BACKBONE_TOPIC, "foxglove.SceneUpdate")
    _check_official(info, LOG_TOPIC, "foxglove.Log")
    scenes = [foxglove.decode("foxglove.SceneUpdate", info[BACKBONE_TOPIC][1][2], d)
              for t, d in messages if t == BACKBONE_TOPIC]
    assert len(scenes) == 1
    entity = scenes[0]["entities"][0]
    assert entity["id"] == "estimate" and entity["frame_id"] == "base"
    assert entity["timestamp"] in ("1970-01-01T00:00:02.500Z", {"sec": 2, "nsec": 500_000_000})
    got = np.array([[p.get(k, 0.0) for k in "xyz"] for p in entity["lines"][0]["points"]])
    np.testing.assert_allclose(got, points)
    assert entity["lines"][0]["color"]["b"] == pytest.approx(1.0)
    lines = [foxglove.decode("foxglove.Log", info[LOG_TOPIC][1][2], d) for t, d in messages if t == LOG_TOPIC]
    assert [(x["name"], x["level"], x["message"]) for x in lines] == [
        ("start", "INFO", "executing p.mcap"), ("stop", "ERROR", "driver fault")]
    log = read_run_log(path)
    assert log.complete is complete
    assert [e["kind"] for e in log.payloads("/events")] == ["start", "stop"]
    assert all(isinstance(b, bytes) for b in log.payloads(BACKBONE_TOPIC))


def test_the_old_hand_written_json_scene_is_refused_by_the_official_schema():
    old = json.dumps({"deletions": [], "entities": [{"id": "backbone", "lines": []}]}).encode()
    schema = bytes(fm.SceneUpdate.get_schema().data)
    with pytest.raises(DecodeError):
        foxglove.decode("foxglove.SceneUpdate", schema, old)


def test_plan_file_scenes_are_official_scene_updates(tmp_path, scenario2):
    model = StaticsModel(scenario2.robot, scenario2.world, n_steps=scenario2.n_steps)
    result = plan(model, scenario2.start, [scenario2.goal], default_config(max_nodes=80, stop_at_first_path=True),
                  rng=np.random.default_rng(0), seed=0)
    assert result.success
    backbones = [model.shape(w.lam, w.tau).positions_m for w in result.path]
    path = tmp_path / "p.mcap"
    write_plan(path, result, robot=scenario2.robot.fingerprint(), problem=scenario2.as_dict(), backbones_m=backbones)
    read_plan(path)  # still a valid plan
    with path.open("rb") as fh:
        reader = make_reader(fh)
        found = {}
        for schema, channel, message in reader.iter_messages(topics=[TOPIC_BACKBONE, TOPIC_OBSTACLES]):
            assert schema.data == bytes(fm.SceneUpdate.get_schema().data)
            assert channel.message_encoding == "protobuf"
            found.setdefault(channel.topic, []).append(foxglove.decode(schema.name, schema.data, message.data))
    assert len(found[TOPIC_BACKBONE]) == len(result.path)
    for scene, shape in zip(found[TOPIC_BACKBONE], backbones, strict=True):
        pts = scene["entities"][0]["lines"][0]["points"]
        np.testing.assert_allclose([[p.get(k, 0.0) for k in "xyz"] for p in pts], shape)
    (obstacles,) = found[TOPIC_OBSTACLES]
    assert len(obstacles["entities"]) == len(scenario2.world.obstacles)
    for entity, ob in zip(obstacles["entities"], scenario2.world.obstacles, strict=True):
        diameters = sorted({round(s["size"]["x"], 9) for s in entity["spheres"]})
        assert diameters == sorted({round(2 * ob.radius_m, 9), round(2 * ob.field_radius_m, 9)})
