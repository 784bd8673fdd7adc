"""`crhil execute --live`: a Foxglove WebSocket client watches a --fast run.

The client is a plain ``websockets`` client speaking the SDK's protocol
(subprotocol ``foxglove.sdk.v1``): it reads the advertised channels and
their schemas, subscribes, and decodes the scenes with the schema it was
sent.
"""

from __future__ import annotations

import asyncio
import base64
import json
import queue
import re
import struct
import subprocess
import threading

import numpy as np
import pytest
import websockets
from foxglove import messages as fm

from crhil.execution.plan_view import ExecutionPlan
from crhil.records import foxglove as fx
from crhil.records.live import LAYOUT_PATH, LiveView, build_layout
from tests.conftest import PLANS, _crhil_command

SCENES = ("/scene/world", "/scene/plan", "/scene/estimate", "/scene/truth")
JSON_TOPICS = {"/setpoints": "crhil.Setpoint", "/feedback": "crhil.Feedback", "/estimate/lambda": "crhil.LiveLambda",
               "/estimate/nis": "crhil.LiveNis", "/status": "crhil.LiveStatus"}
MESSAGE_DATA = 0x01  # server -> client binary opcode


def _stderr_lines(proc) -> queue.Queue:
    lines: queue.Queue = queue.Queue()

    def pump() -> None:
        for line in proc.stderr:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return lines


def _port(lines: queue.Queue) -> int:
    while True:
        line = lines.get(timeout=120)
        assert line is not None, "the run ended before announcing the live view"
        m = re.match(r"live view: ws://127\.0\.0\.1:(\d+) ", line)
        if m:
            return int(m.group(1))


async def _watch(port: int, wanted: set[str]) -> tuple[dict[str, dict], dict[str, list[bytes]]]:
    """Advertised channels by topic, and the payloads received per topic, until every wanted topic sent one."""
    channels: dict[str, dict] = {}
    received: dict[str, list[bytes]] = {}
    by_subscription: dict[int, str] = {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        while not wanted <= {t for t, v in received.items() if v}:
            msg = await asyncio.wait_for(ws.recv(), 60)
            if isinstance(msg, str):
                op = json.loads(msg)
                if op["op"] == "advertise":
                    subs = []
                    for c in op["channels"]:
                        channels[c["topic"]] = c
                        sid = len(by_subscription) + 1
                        by_subscription[sid] = c["topic"]
                        subs.append({"id": sid, "channelId": c["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif msg[0] == MESSAGE_DATA:
                (sid,) = struct.unpack_from("<I", msg, 1)
                received.setdefault(by_subscription[sid], []).append(bytes(msg[13:]))
    return channels, received


def test_a_websocket_client_watches_a_fast_run(tmp_path) -> None:
    plan = ExecutionPlan.from_plan_file(PLANS / "bar.mcap")
    proc = subprocess.Popen([*_crhil_command(), "execute", str(PLANS / "bar.mcap"), "--sim", "--fast",
                             "--json", "--live", "0", "--log", str(tmp_path / "run.mcap")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = _port(_stderr_lines(proc))
        channels, received = asyncio.run(_watch(port, {*SCENES, "/log", *JSON_TOPICS}))
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert json.loads(out)["completed"]

    # Advertised: Foxglove's own schemas for scenes and log lines, crhil's JSON schemas for the plots.
    for topic in SCENES:
        c = channels[topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("protobuf", "foxglove.SceneUpdate", "protobuf")
        assert base64.b64decode(c["schema"]) == bytes(fm.SceneUpdate.get_schema().data)
    assert (channels["/log"]["schemaName"], channels["/log"]["encoding"]) == ("foxglove.Log", "protobuf")
    for topic, title in JSON_TOPICS.items():
        c = channels[topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("json", title, "jsonschema")
        assert json.loads(c["schema"])["title"] == title

    # Scenes decode with the schema the client was sent.
    def scene(topic: str, data: bytes) -> dict:
        return fx.decode("foxglove.SceneUpdate", base64.b64decode(channels[topic]["schema"]), data)

    world = scene("/scene/world", received["/scene/world"][0])
    ids = [e["id"] for e in world["entities"]]
    assert ids == [f"obstacle{k}" for k in range(len(plan.world.obstacles))] + ["plan_tip_path"]
    from crhil.model.statics import default_steps

    n_steps = plan.n_steps or default_steps(plan.world)
    for topic in ("/scene/plan", "/scene/estimate"):
        for data in received[topic]:
            (entity,) = scene(topic, data)["entities"]
            pts = np.array([[p.get(k, 0.0) for k in "xyz"] for p in entity["lines"][0]["points"]])
            assert pts.shape == (n_steps + 1, 3) and entity["frame_id"] == "base"
            # Every backbone starts at the base and is as long as the robot can be (an extensible backbone).
            np.testing.assert_allclose(pts[0], 0.0, atol=1e-12)
            length_m = np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))
            assert plan.robot.min_length_m - 1e-3 < length_m < plan.robot.max_length_m + 1e-3
    for data in received["/scene/truth"]:
        (entity,) = scene("/scene/truth", data)["entities"]
        (sphere,) = entity["spheres"]
        tip = np.array([sphere["pose"]["position"].get(k, 0.0) for k in "xyz"])
        assert entity["id"] == "truth_tip" and 0.0 < np.linalg.norm(tip) < plan.robot.max_length_m + 1e-3
    nis = json.loads(received["/estimate/nis"][-1])
    assert all(v["lower"] < v["upper"] and v["dof"] >= 1 for v in nis.values())
    lam = json.loads(received["/estimate/lambda"][-1])
    assert np.all(np.array(lam["upper_2sigma"]) >= np.array(lam["lower_2sigma"]))
    logs = [fx.decode("foxglove.Log", base64.b64decode(channels["/log"]["schema"]), d) for d in received["/log"]]
    assert logs and all(x["message"] for x in logs)


def test_the_older_websocket_subprotocol_is_refused() -> None:
    plan = ExecutionPlan.from_plan_file(PLANS / "bar.mcap")

    async def connect(port: int) -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"]):
            pass

    with LiveView(plan, port=0) as live, pytest.raises(websockets.exceptions.InvalidStatus):
        asyncio.run(connect(live.port))


def test_the_sink_keeps_the_latest_value_and_every_event() -> None:
    plan = ExecutionPlan.from_plan_file(PLANS / "bar.mcap")
    # A publisher period longer than the test: everything goes out once, at close.
    live = LiveView(plan, port=0, rate_hz=1e-3)
    for k in range(1000):
        live.publish("/setpoints", k, {"t_s": k * 1e-3, "tau": [1.0, 0.0, 0.08], "tensions_n": [1.0, 0, 0, 0],
                                       "elongation_m": 0.08})
    for k in range(50):
        live.publish("/events", k, {"kind": "chart", "message": f"estimate entered chart {k}", "chart": k})
    live.publish("/can/frames", 0, {"frames": []})  # not shown live
    live.close()
    assert live.published["/setpoints"] == 1 and live.published["/scene/plan"] == 1
    assert live.published["/log"] == 50
    assert "/can/frames" not in live.published


def test_the_shipped_layout_is_the_one_built_from_the_sdk() -> None:
    assert LAYOUT_PATH.read_text() == build_layout()
    layout = json.loads(LAYOUT_PATH.read_text())
    text = json.dumps(layout)
    for topic in (*SCENES, "/log", *JSON_TOPICS):
        assert topic in text
