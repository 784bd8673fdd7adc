"""Every payload a simulated run logs matches the JSON schema its topic declares in ``crhil.records.topics``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from crhil.records.run_log import read_run_log
from crhil.records.topics import ESTIMATE, RUN_LOG, TOPICS, TRUTH

PLANS = Path(__file__).resolve().parents[2] / "plans"

_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}
_KEYWORDS = {"title", "description", "type", "properties", "required", "additionalProperties", "items", "enum"}


def violations(schema: dict[str, Any], value: Any, where: str = "$") -> list[str]:
    """What in ``value`` breaks ``schema`` (the subset of JSON Schema the topics use)."""
    unknown = set(schema) - _KEYWORDS
    if unknown:
        return [f"{where}: the validator does not know {sorted(unknown)}"]
    if "enum" in schema and value not in schema["enum"]:
        return [f"{where}: {value!r} not in {schema['enum']}"]
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_TYPES[t](value) for t in types):
            return [f"{where}: {value!r} is not {' or '.join(types)}"]
    found = []
    if isinstance(value, dict):
        properties = schema.get("properties", {})
        found += [f"{where}: {key!r} missing" for key in schema.get("required", []) if key not in value]
        extra = schema.get("additionalProperties", True)
        for key, item in value.items():
            if key in properties:
                found += violations(properties[key], item, f"{where}.{key}")
            elif extra is False:
                found.append(f"{where}: {key!r} is not in the schema")
            elif isinstance(extra, dict):
                found += violations(extra, item, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            found += violations(schema["items"], item, f"{where}[{i}]")
    return found


def test_the_validator_finds_what_breaks_a_schema() -> None:
    schema = ESTIMATE.schema()
    assert violations(schema, {"cycle": 1}) != []
    assert any("'lam' is not in the schema" in v for v in violations(schema, {"lam": [1.0]}))
    assert violations({"type": "integer"}, True) == ["$: True is not integer"]
    assert violations({"type": ["number", "null"]}, None) == []


def test_every_topic_names_its_schema_title_and_the_names_are_unique() -> None:
    titles = [t.schema()["title"] for t in TOPICS.values()]
    assert len(set(titles)) == len(titles)
    json.dumps([t.schema() for t in TOPICS.values()])


@pytest.mark.slow
def test_every_payload_of_a_simulated_run_matches_its_topic_schema(tmp_path, capsys) -> None:
    from crhil.cli import main

    log_path = tmp_path / "run.mcap"
    # With a tip tracker on the rig and in the robot file, so that its topic has payloads too.
    rig, robot = tmp_path / "rig.toml", tmp_path / "robot.toml"
    rig.write_text("[tip_tracker]\nrate_hz = 40.0\nnoise_std_m = 0.0002\n")
    robot.write_text("[tip_tracker]\nnoise_std_m = 0.0002\nregistration_std_m = 0.0005\nrate_hz = 40.0\n")
    code = main(["execute", str(PLANS / "scenario2.mcap"), "--sim", "--fast", "--rig", str(rig), "--robot", str(robot),
                 "--log", str(log_path), "--json"])
    capsys.readouterr()
    assert code == 0
    log = read_run_log(log_path)
    for topic in RUN_LOG:
        payloads = log.payloads(topic.name)
        assert payloads, f"the run logged nothing on {topic.name}"
        schema = topic.schema()
        for k, payload in enumerate(payloads):
            assert violations(schema, payload) == [], (topic.name, k)
    # The one spelling of lambda.
    assert "lambda" in log.payloads(ESTIMATE.name)[0] and "lambda" in log.payloads(TRUTH.name)[0]
