"""Every JSON topic crhil records or serves, each with the JSON schema of its payload.

A topic is a table of fields. Each field has its schema and, where the
payload is made from one object (the estimator's update, the emulator's
ground truth), how its value is read from that object: ``Topic.payload``
builds the message from the same table that ``Topic.schema`` describes, so
adding a field to such a payload is one line here. The other topics are
written from a cycle's locals (``crhil.execution.control``, the executor);
the schemas forbid fields they do not name, and a test validates every
payload of a simulated run against its topic's schema.

lambda is spelled ``lambda`` in every key, as in the plan file (old run logs
wrote ``lam`` on ``/estimate``; ``LAMBDA_KEYS`` lists both for readers).
Foxglove's own messages (``/backbone``, ``/log``, the live ``/scene/*``)
have the SDK's official schemas (``crhil.records.foxglove``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

# How lambda's key is spelled: today's first, then what older run logs wrote.
LAMBDA_KEYS = ("lambda", "lam")

NUMBER: Mapping[str, Any] = MappingProxyType({"type": "number"})
INTEGER: Mapping[str, Any] = MappingProxyType({"type": "integer"})
BOOLEAN: Mapping[str, Any] = MappingProxyType({"type": "boolean"})
STRING: Mapping[str, Any] = MappingProxyType({"type": "string"})
# A measured or estimated value: a number, or null where it was not finite (strict JSON).
MEASURED: Mapping[str, Any] = MappingProxyType({"type": ["number", "null"]})


def array(items: Mapping[str, Any] = MEASURED, **extra: Any) -> dict[str, Any]:
    return {"type": "array", "items": dict(items), **extra}


NUMBERS = array()
STRINGS = array(STRING)


def floats(values: Any) -> list[float | None]:
    """A JSON-safe list of ``values`` (flattened): non-finite values become null."""
    return [float(v) if np.isfinite(v) else None for v in np.ravel(np.asarray(values, dtype=float))]


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


@dataclass(frozen=True, slots=True)
class Field:
    """One key of a payload: its schema, and how ``Topic.payload`` reads its value from the source object."""

    schema: Mapping[str, Any]
    read: Callable[[Any], Any] | None = None
    description: str = ""


@dataclass(frozen=True, slots=True)
class Topic:
    """A JSON topic: its name, schema title and fields.

    ``required`` lists the keys every payload has (default: all of them);
    ``open`` lets a payload carry keys beyond ``fields`` (an event's extras).
    """

    name: str
    title: str
    fields: Mapping[str, Field]
    description: str = ""
    required: tuple[str, ...] | None = None
    open: bool = False
    extra_schema: Mapping[str, Any] = field(default_factory=dict)

    def schema(self) -> dict[str, Any]:
        """The payload's JSON schema (draft 2020-12 subset: type, properties, required, items, enum)."""
        properties = {}
        for key, f in self.fields.items():
            properties[key] = {**f.schema, **({"description": f.description} if f.description else {})}
        schema: dict[str, Any] = {"title": self.title, "type": "object"}
        if self.description:
            schema["description"] = self.description
        schema["properties"] = properties
        schema["required"] = list(self.fields if self.required is None else self.required)
        if not self.open:
            schema["additionalProperties"] = False
        schema.update(self.extra_schema)
        return schema

    def payload(self, source: Any) -> dict[str, Any]:
        """The message for ``source``, every field read as the table says."""
        out = {}
        for key, f in self.fields.items():
            if f.read is None:
                raise TypeError(f"{self.name}: field {key!r} is written by its caller, not read from an object")
            out[key] = f.read(source)
        return out


# -- the run log ------------------------------------------------------------------------------------------

CAN_FRAMES = Topic("/can/frames", "crhil.CanFrames", {
    "frames": Field(array({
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
    })),
}, description="the CAN frames of one control cycle, in bus order")

SETPOINTS = Topic("/setpoints", "crhil.Setpoint", {
    "t_s": Field(NUMBER, description="trajectory time [s]"),
    "tau": Field(NUMBERS, description="(3,) [N, N, m]"),
    "tensions_n": Field(NUMBERS, description="(4,) tensions sent [N]"),
    "elongation_m": Field(NUMBER, description="backbone length sent [m]"),
})

FEEDBACK = Topic("/feedback", "crhil.Feedback", {
    "tensions_n": Field(NUMBERS, description="(4,) [N], calibrated"),
    "excursions_m": Field(NUMBERS, description="(4,) tendon excursions [m]"),
    "elongation_m": Field(MEASURED, description="backbone length [m]"),
})

TIP_TRACKER = Topic("/tip_tracker", "crhil.TipReading", {
    "position_m": Field(NUMBERS, description="(3,) [m] the tracker's reading in the base frame (null: not visible)"),
    "received_ns": Field(INTEGER, description="host time the reading's frame arrived [ns]"),
    "visible": Field(BOOLEAN, description="the tracker saw the sensor"),
})

GROUP = Topic("", "crhil.EstimateGroup", {
    "name": Field(STRING, lambda g: g.name),
    "status": Field(STRING, lambda g: g.status),
    "nis": Field(MEASURED, lambda g: _finite_or_none(g.nis)),
    "dof": Field(INTEGER, lambda g: g.dof),
    "gate": Field(MEASURED, lambda g: _finite_or_none(g.gate)),
    "innovation": Field(NUMBERS, lambda g: floats(g.innovation)),
    "excluded": Field(STRINGS, lambda g: list(g.excluded)),
})

# From an ``EstimatorUpdate``.
# The world the estimator estimated beside the configuration (``crhil.estimation.joint.WorldEstimate``).
WORLD = Topic("/estimate.world", "crhil.WorldEstimate", {
    "status": Field(STRING, lambda w: w.status, "the last world correction: accepted, inflated, held, "
                    "unexplained, unsolved"),
    "nis": Field(MEASURED, lambda w: _finite_or_none(w.nis), "its excursions' NIS"),
    "theta": Field(NUMBERS, lambda w: floats(w.theta), "per obstacle its offset [m], log stiffness "
                   "and log field-radius scales; the backbone's log stiffness scale; with a tip tracker whose "
                   "registration is uncertain, its offset [m] (order and names in names)"),
    "std": Field(NUMBERS, lambda w: floats(w.std), "theta's one-sigma"),
    "names": Field(STRINGS, lambda w: list(w.names)),
    "excited": Field(STRINGS, lambda w: list(w.excited), "the parameters the readings told more about than "
                     "the prior did"),
    "readable": Field({"type": "object"}, lambda w: w.readable, "theta and sigma in mm and stiffness factors"),
    "inflations": Field(INTEGER, lambda w: w.inflations, "persistent disagreements taken"),
    "held": Field(INTEGER, lambda w: w.held, "single-frame outliers dropped"),
    "reopened": Field(INTEGER, lambda w: w.reopened, "covariance reopened to its prior: readings beyond any "
                      "world the estimate allowed, on the robot's branch"),
    "rejected_refits": Field(INTEGER, lambda w: w.rejected_refits, "batch refits dropped: no world near the "
                             "estimate explained their readings together"),
    "updates": Field(INTEGER, lambda w: w.updates, "world corrections so far"),
})

ESTIMATE = Topic("/estimate", "crhil.Estimate", {
    "cycle": Field(INTEGER, lambda u: u.cycle, "estimator update count"),
    "lambda": Field(NUMBERS, lambda u: floats(u.lam), "(6,) [N m, N]"),
    "tau": Field(NUMBERS, lambda u: floats(u.tau), "(3,) [N, N, m]"),
    "std": Field(NUMBERS, lambda u: floats(u.std), "(9,) one-sigma of (lambda, tau)"),
    "groups": Field(array(GROUP.schema()), lambda u: [GROUP.payload(g) for g in u.groups]),
    "flagged": Field(STRINGS, lambda u: list(u.flagged), "channels flagged stuck"),
    "newly_flagged": Field(STRINGS, lambda u: list(u.newly_flagged)),
    "relocalized": Field(BOOLEAN, lambda u: u.relocalized),
    "predicted_residual": Field(NUMBERS, lambda u: floats(u.predicted_residual)),
    "world": Field({**WORLD.schema(), "type": ["object", "null"]},
                   lambda u: None if getattr(u, "world", None) is None else WORLD.payload(u.world),
                   "the world estimated beside it (null: the configuration only)"),
})

# From the emulator's ``GroundTruth``.
TRUTH = Topic("/truth", "crhil.Truth", {
    "lambda": Field(NUMBERS, lambda t: t.lam.tolist(), "(6,) [N m, N]"),
    "tau": Field(NUMBERS, lambda t: t.tau.tolist(), "(3,) [N, N, m]"),
    "tip_position_m": Field(NUMBERS, lambda t: t.tip_position_m.tolist(), "(3,) [m]"),
    "plant_age_ns": Field(INTEGER, lambda t: int(t.time_ns - t.plant_time_ns),
                          "how long before the record's time lambda, tau and the tip were the plant's "
                          "(its last update) [ns]"),
}, description="the emulator's true state (simulated runs only)")

EVENTS = Topic("/events", "crhil.Event", {
    "kind": Field(STRING),
    "message": Field(STRING),
}, open=True, description="what happened; each kind carries its own further keys")

LOOP_TIMING = Topic("/loop/timing", "crhil.LoopTiming", {
    "cycle": Field(INTEGER),
    "compute_us": Field(NUMBER),
    "lateness_us": Field(NUMBER),
    "overrun": Field(BOOLEAN),
})

RUN_LOG = (CAN_FRAMES, SETPOINTS, FEEDBACK, TIP_TRACKER, ESTIMATE, TRUTH, EVENTS, LOOP_TIMING)

# -- the live view's own topics (``crhil execute --live``) -----------------------------------------------

_PLAIN = array(NUMBER)

LIVE_LAMBDA = Topic("/estimate/lambda", "crhil.LiveLambda", {
    "lambda": Field(_PLAIN), "std": Field(_PLAIN), "lower_2sigma": Field(_PLAIN), "upper_2sigma": Field(_PLAIN),
    "tau": Field(NUMBERS), "tau_std": Field(_PLAIN),
}, description="lambda = (m_x, m_y, m_z [N m], n_x, n_y, n_z [N]) and its uncertainty")

LIVE_NIS = Topic("/estimate/nis", "crhil.LiveNis", {}, open=True, required=(),
                 description="per sensor group: NIS, its degrees of freedom and the 95 % chi^2 bounds",
                 extra_schema={"additionalProperties": {"type": "object", "properties": {
                     "nis": {"type": "number"}, "dof": {"type": "integer"},
                     "lower": {"type": "number"}, "upper": {"type": "number"}}}})

LIVE_STATUS = Topic("/status", "crhil.LiveStatus", {
    "chart": Field(INTEGER, description="current chart, -1 when in none"),
    "event": Field(STRING), "t_s": Field(NUMBER),
}, required=())

LIVE = (LIVE_LAMBDA, LIVE_NIS, LIVE_STATUS)

TOPICS: Mapping[str, Topic] = MappingProxyType({t.name: t for t in (*RUN_LOG, *LIVE)})


def lambda_of(payload: Mapping[str, Any]) -> Any:
    """A payload's lambda under today's key or an older log's (None when it has none)."""
    for key in LAMBDA_KEYS:
        if payload.get(key) is not None:
            return payload[key]
    return None
