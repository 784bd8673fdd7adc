"""The live view: a Foxglove WebSocket server that shows a run as it goes.

``LiveView`` is a recorder sink: the run log tees its records into
``publish`` (``RunLogWriter.add_sink``), which only stores them (the latest
value per topic; events queued, up to ``EVENT_BACKLOG`` between two publishes)
and returns; it never calls the model (one compiled backend per layout is
shared with the executor and the emulator). A background
thread publishes what is new at display rate (``rate_hz``, default 25 Hz)
through ``foxglove.start_server``, so the control cycle never waits on a
client, an encoder or the network. The server listens on loopback only.

Channels (Foxglove's own messages where Foxglove has one):

| topic | schema | what |
|---|---|---|
| ``/scene/estimate`` | ``foxglove.SceneUpdate`` | the estimated backbone (blue) |
| ``/scene/plan`` | ``foxglove.SceneUpdate`` | the planned backbone at the current setpoint (red) |
| ``/scene/truth`` | ``foxglove.SceneUpdate`` | the emulator's true tip (green sphere; simulated runs) |
| ``/scene/world`` | ``foxglove.SceneUpdate`` | obstacles, their fields and the plan's tip path (resent each second) |
| ``/log`` | ``foxglove.Log`` | every event |
| ``/setpoints``, ``/feedback`` | crhil's JSON | tensions and length, setpoint and measured |
| ``/estimate/lambda`` | ``crhil.LiveLambda`` | lambda, its standard deviation and the +-2 sigma band |
| ``/estimate/nis`` | ``crhil.LiveNis`` | each sensor group's NIS with its 95 % chi^2 bounds |
| ``/status`` | ``crhil.LiveStatus`` | the current chart, the last event, the run time |

``crhil/records/crhil-layout.json`` is a Foxglove layout with a 3D panel on
the scene topics and plots of the rest.
"""

from __future__ import annotations

import json
import threading
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from crhil.errors import ConfigError
from crhil.records import foxglove as fx
from crhil.records.topics import lambda_of

LAYOUT_PATH = Path(__file__).with_name("crhil-layout.json")
DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = 25.0
WORLD_PERIOD_S = 1.0  # the static scene is resent so a client that joins late sees it
NIS_BOUND_PROBABILITY = 0.95
TRUTH_TIP_DIAMETER_M = 0.004
EVENT_BACKLOG = 1000  # events kept for the publisher; older ones are dropped only past this
# Tendon tension [N] and length [m] on one scale when locating a setpoint on the plan.
TAU_SCALE = np.array([1.0, 1.0, 1e3])

_COLORS = {"/scene/estimate": (0.1, 0.4, 1.0, 1.0), "/scene/plan": (0.9, 0.1, 0.1, 0.8),
           "/scene/truth": (0.1, 0.7, 0.2, 0.9)}


def _chi2_bounds(dof: int) -> tuple[float, float]:
    from scipy.stats import chi2

    lo, hi = chi2.ppf([(1 - NIS_BOUND_PROBABILITY) / 2, (1 + NIS_BOUND_PROBABILITY) / 2], dof)
    return float(lo), float(hi)


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` fed as a run-log sink.

    Parameters
    ----------
    plan
        The ``ExecutionPlan`` being run (its world, path and robot).
    port
        TCP port; 0 picks a free one (read ``port`` after construction).
    host
        Listening address; loopback unless the operator says otherwise.
    rate_hz
        Display rate of the publisher thread.
    """

    def __init__(self, plan: Any, *, port: int = DEFAULT_PORT, host: str = "127.0.0.1",
                 rate_hz: float = DEFAULT_RATE_HZ) -> None:
        import foxglove
        from foxglove.channels import LogChannel

        from crhil.model import StaticsModel
        from crhil.records.topics import FEEDBACK, LIVE, SETPOINTS

        if not 0 <= int(port) <= 65535:
            raise ConfigError(f"--live {port}: a port is an integer in [0, 65535]")
        self.plan = plan
        self.period_s = 1.0 / float(rate_hz)
        # The publisher thread never calls the model: models of one layout share
        # one compiled backend and its buffers with the executor and the
        # emulator. The plan's backbones are computed here, before the run.
        model = StaticsModel(plan.robot, plan.world, n_steps=plan.n_steps)
        self._plan_backbones = np.array([model.shape(lam, tau).positions_m
                                         for lam, tau in zip(plan.lams, plan.taus, strict=True)])
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="crhil", host=host, port=int(port), context=self._context)
        except Exception as exc:  # noqa: BLE001 — the SDK raises its own error types for a busy port
            raise ConfigError(f"--live {port}: cannot listen on {host}:{port}: {exc}") from None
        ctx = self._context
        # Scenes go out as encoded bytes (the estimate arrives encoded from the run log).
        scene_schema = fx.fm.SceneUpdate.get_schema()
        self._scenes = {t: foxglove.Channel(t, schema=scene_schema, message_encoding=fx.ENCODING, context=ctx)
                        for t in ("/scene/estimate", "/scene/plan", "/scene/truth", "/scene/world")}
        self._log_channel = LogChannel("/log", context=ctx)
        self._json: dict[str, Any] = {}
        for t in (SETPOINTS, FEEDBACK, *LIVE):
            schema = t.schema()
            self._json[t.name] = foxglove.Channel(
                t.name, message_encoding="json", context=ctx,
                schema=foxglove.Schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()))
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[int, Any]] = {}
        self._events: deque[tuple[int, dict[str, Any]]] = deque(maxlen=EVENT_BACKLOG)
        self._chart = -1
        self._last_event = ""
        self._t0_ns: int | None = None
        self._bounds: dict[int, tuple[float, float]] = {}
        self._world = fx.obstacle_entities([ob.as_dict() for ob in plan.world.obstacles]) + [
            fx.backbone_entity(np.asarray(plan.tips), t_ns=0, entity_id="plan_tip_path",
                               rgba=(0.9, 0.1, 0.1, 0.5), thickness_m=0.0008)]
        self._world_sent_ns = -(10**18)
        self.published: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="crhil-live", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self._server.port)

    layout_path = LAYOUT_PATH

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    # -- the sink: called from the control cycle, stores and returns ------------------
    def publish(self, topic: str, t_ns: int, payload: Any) -> None:
        """Take one record of the run log (a JSON dict, or Foxglove bytes)."""
        if topic == "/events":
            with self._lock:
                self._events.append((int(t_ns), payload))
        elif topic in ("/setpoints", "/feedback", "/estimate", "/truth", "/backbone"):
            with self._lock:
                self._latest[topic] = (int(t_ns), payload)

    # -- the publisher thread -----------------------------------------------------
    def _run(self) -> None:
        import logging

        log = logging.getLogger(__name__)
        while not self._stop.wait(self.period_s):
            try:
                self._publish_once()
            except Exception:  # noqa: BLE001 — the display must never end the run
                log.exception("live view: publishing failed")
        try:
            self._publish_once()
        except Exception:  # noqa: BLE001
            log.exception("live view: publishing failed")

    def _count(self, topic: str) -> None:
        self.published[topic] = self.published.get(topic, 0) + 1

    def _publish_once(self) -> None:
        import time

        with self._lock:
            latest, self._latest = self._latest, {}
            events = list(self._events)
            self._events.clear()
        for t_ns, e in events:
            if self._t0_ns is None:
                self._t0_ns = t_ns
            kind = str(e.get("kind", ""))
            if kind == "chart" and isinstance(e.get("chart"), int):
                self._chart = int(e["chart"])
            elif kind == "left_chart":
                self._chart = -1
            self._last_event = kind
            self._log_channel.log(fx.log_entry(t_ns, kind, str(e.get("message", ""))), log_time=t_ns)
            self._count("/log")
        now_ns = max([t for t, _ in latest.values()] + [t for t, _ in events] + [0])
        wall_ns = time.monotonic_ns()  # display pacing only; nothing in the run depends on it
        if wall_ns - self._world_sent_ns >= WORLD_PERIOD_S * 1e9:
            self._world_sent_ns = wall_ns
            self._scenes["/scene/world"].log(fx.scene_update(self._world), log_time=now_ns)
            self._count("/scene/world")
        for topic in ("/setpoints", "/feedback"):
            if topic in latest:
                t_ns, p = latest[topic]
                self._json[topic].log(p, log_time=t_ns)
                self._count(topic)
        if "/setpoints" in latest:
            t_ns, p = latest["/setpoints"]
            entity = fx.backbone_entity(self._planned(np.asarray(p["tau"], dtype=float)), t_ns=t_ns,
                                        entity_id="plan", rgba=_COLORS["/scene/plan"])
            self._scenes["/scene/plan"].log(fx.scene_update([entity]), log_time=t_ns)
            self._count("/scene/plan")
        if "/truth" in latest:
            t_ns, p = latest["/truth"]
            entity = fx.sphere_entity(np.asarray(p["tip_position_m"], dtype=float), t_ns=t_ns, entity_id="truth_tip",
                                      diameter_m=TRUTH_TIP_DIAMETER_M, rgba=_COLORS["/scene/truth"])
            self._scenes["/scene/truth"].log(fx.scene_update([entity]), log_time=t_ns)
            self._count("/scene/truth")
        if "/backbone" in latest:
            t_ns, data = latest["/backbone"]
            # Already an encoded foxglove.SceneUpdate (the run log's); forwarded as it is.
            self._scenes["/scene/estimate"].log(data, log_time=t_ns)
            self._count("/scene/estimate")
        if "/estimate" in latest:
            t_ns, p = latest["/estimate"]
            self._estimate(t_ns, p)
        if self._t0_ns is not None and now_ns:
            self._json["/status"].log({"chart": self._chart, "event": self._last_event,
                                       "t_s": (now_ns - self._t0_ns) / 1e9}, log_time=now_ns)
            self._count("/status")

    def _planned(self, tau: np.ndarray) -> np.ndarray:
        """The plan's backbone (N+1, 3) [m] at ``tau``: projected on the path, between two waypoints' shapes."""
        taus, shapes = np.asarray(self.plan.taus, dtype=float), self._plan_backbones
        if len(taus) == 1:
            return shapes[0]
        a, b = taus[:-1] * TAU_SCALE, taus[1:] * TAU_SCALE
        d = b - a
        s = np.clip(np.einsum("ij,ij->i", (tau * TAU_SCALE) - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-30),
                    0.0, 1.0)
        k = int(np.argmin(np.linalg.norm(a + s[:, None] * d - tau * TAU_SCALE, axis=1)))
        return (1.0 - s[k]) * shapes[k] + s[k] * shapes[k + 1]

    def _estimate(self, t_ns: int, p: dict[str, Any]) -> None:
        lam, std = lambda_of(p), p.get("std")
        if lam is not None and std is not None:
            lam_a, std_a = np.asarray(lam, dtype=float), np.asarray(std, dtype=float)
            self._json["/estimate/lambda"].log({
                "lambda": lam_a.tolist(), "std": std_a[:6].tolist(),
                "lower_2sigma": (lam_a - 2 * std_a[:6]).tolist(), "upper_2sigma": (lam_a + 2 * std_a[:6]).tolist(),
                "tau": p.get("tau"), "tau_std": std_a[6:].tolist(),
            }, log_time=t_ns)
            self._count("/estimate/lambda")
        nis: dict[str, Any] = {}
        for g in p.get("groups", []):
            if g.get("nis") is None:
                continue
            dof = int(g.get("dof") or 1)
            if dof not in self._bounds:
                self._bounds[dof] = _chi2_bounds(dof)
            lo, hi = self._bounds[dof]
            nis[str(g["name"])] = {"nis": float(g["nis"]), "dof": dof, "lower": lo, "upper": hi}
        if nis:
            self._json["/estimate/nis"].log(nis, log_time=t_ns)
            self._count("/estimate/nis")

    def close(self) -> None:
        """Publish what is left, stop the thread and the server."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


NIS_GROUPS = ("tension", "excursion", "length", "constraint")


def build_layout() -> str:
    """The Foxglove layout (JSON) shipped as ``crhil-layout.json``: a 3D panel, the log, and plots.

    Built with the SDK's ``foxglove.layouts``; the test suite checks that the
    shipped file is what this function builds.
    """
    import foxglove.layouts as fl

    Series = list[tuple[str, str, str | None]]

    def plot(title: str, series: Series, y_label: str) -> Any:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label, line_style=style)  # type: ignore[arg-type]
                   for v, label, style in series],
            y_axis_label=y_label, show_legend=True, legend_display="left", time_window_mode="sliding",
            following_view_width=15.0))

    tension: Series = [(f"/setpoints.tensions_n[{i}]", f"T{i + 1} setpoint", "dashed") for i in range(4)] + [
        (f"/feedback.tensions_n[{i}]", f"T{i + 1} measured", None) for i in range(4)]
    length: Series = [("/setpoints.elongation_m", "setpoint", "dashed"), ("/feedback.elongation_m", "measured", None)]

    def lam(indices: range, names: tuple[str, ...]) -> list[tuple[str, str, str | None]]:
        out: list[tuple[str, str, str | None]] = []
        for i, name in zip(indices, names, strict=True):
            out += [(f"/estimate/lambda.lambda[{i}]", name, None),
                    (f"/estimate/lambda.lower_2sigma[{i}]", f"{name} -2 sigma", "dotted"),
                    (f"/estimate/lambda.upper_2sigma[{i}]", f"{name} +2 sigma", "dotted")]
        return out

    nis: list[tuple[str, str, str | None]] = []
    for g in NIS_GROUPS:
        nis += [(f"/estimate/nis.{g}.nis", f"NIS {g}", None), (f"/estimate/nis.{g}.upper", f"{g} chi^2 97.5%", "dotted")]
    scene_topics = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
                    for t in ("/scene/world", "/scene/plan", "/scene/estimate", "/scene/truth")}
    three_d = fl.ThreeDeePanel(title="crhil: estimate (blue), plan (red), true tip (green), obstacles", config=fl.ThreeDeeConfig(
        follow_tf=fx.FRAME_ID, topics=scene_topics,  # type: ignore[arg-type]
        # The base frame's axes are drawn a metre long by default: hidden, they would cover the backbone.
        transforms={f"frame:{fx.FRAME_ID}": fl.BaseRendererLayerSettingsTransform(visible=False)},
        layers={"grid": fl.BaseRendererGridLayerSettings(instance_id="grid", frame_id=fx.FRAME_ID, size=0.2,
                                                         divisions=10)},
        camera_state=fl.ThreeDeeCameraState(distance=0.35, phi=70.0, target_offset=(0.0, 0.0, 0.05), perspective=True,
                                          near=0.005, far=10.0)))
    log_panel = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/log", show_name=True))
    left = fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=3, content=three_d),
                                                        fl.SplitItem(proportion=1, content=log_panel)])
    plots = [
        plot("tensions: setpoint vs measured", tension, "N"),
        plot("length: setpoint vs measured", length, "m"),
        plot("lambda moments +-2 sigma", lam(range(0, 3), ("m_x", "m_y", "m_z")), "N m"),
        plot("lambda forces +-2 sigma", lam(range(3, 6), ("n_x", "n_y", "n_z")), "N"),
        plot("NIS and chi^2 bounds", nis, "NIS"),
        plot("current chart (-1: none)", [("/status.chart", "chart", None)], "chart id"),
    ]
    right = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=p) for p in plots])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=left), fl.SplitItem(proportion=2, content=right)]))
    return json.dumps(json.loads(layout.to_json()), indent=1) + "\n"
