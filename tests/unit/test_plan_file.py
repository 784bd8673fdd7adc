"""Plan files round-trip; truncated, corrupted, foreign and non-MCAP files fail in one line."""

from __future__ import annotations

import numpy as np
import pytest

from crhil.errors import PlanFileError
from crhil.model import StaticsModel
from crhil.planning import atlas as at
from crhil.planning import default_config, plan
from crhil.records.plan_file import TOPIC_BACKBONE, read_plan, write_plan


@pytest.fixture(scope="module")
def result_and_problem(scenario2):
    model = StaticsModel(scenario2.robot, scenario2.world, n_steps=scenario2.n_steps)
    result = plan(model, scenario2.start, [scenario2.goal], default_config(max_nodes=80, stop_at_first_path=True),
                  rng=np.random.default_rng(0), seed=0)
    assert result.success
    backbones = [model.shape(w.lam, w.tau).positions_m for w in result.path]
    return result, scenario2, backbones


@pytest.fixture()
def plan_path(tmp_path, result_and_problem):
    result, problem, backbones = result_and_problem
    path = tmp_path / "p.mcap"
    write_plan(path, result, robot=problem.robot.fingerprint(), problem=problem.as_dict(), backbones_m=backbones)
    return path


def test_round_trip(plan_path, result_and_problem):
    result, problem, _ = result_and_problem
    p = read_plan(plan_path)
    assert p.success and p.status == "exact" and p.seed == 0 and p.planner_name == "atlas-birrt-star"
    assert p.metadata.plan_schema_version == 1
    assert p.robot == problem.robot.fingerprint()
    assert p.problem["name"] == "scenario2" and p.planner["max_nodes"] == 80
    np.testing.assert_allclose(p.metric, result.config["metric"])
    assert p.cost_mm == pytest.approx(result.cost_mm)
    assert len(p.waypoints) == len(result.path) and len(p.tree) == len(result.tree)
    for a, b in zip(p.waypoints, result.path, strict=True):
        np.testing.assert_array_equal(a.lam, b.lam)
        np.testing.assert_array_equal(a.tau, b.tau)
        assert (a.chart_id, a.node_id) == (b.chart_id, b.node_id)
    assert {c.chart_id for c in p.charts} == set(result.path_chart_ids())
    # The stored charts answer membership for the path as the planner's atlas did.
    metric = at.Metric.of(p.metric)
    for w in p.waypoints:
        assert at.contains(p.chart(w.chart_id), w.x, metric)
    assert p.stats["nodes"] == result.stats.nodes


def test_backbones_are_foxglove_scene_updates(plan_path, result_and_problem):
    from mcap.reader import make_reader

    from crhil.records.foxglove import decode

    with plan_path.open("rb") as fh:
        reader = make_reader(fh)
        scenes = [(s.name, decode(s.name, s.data, m.data))
                  for s, c, m in reader.iter_messages(topics=[TOPIC_BACKBONE])]
    assert scenes and all(name == "foxglove.SceneUpdate" for name, _ in scenes)
    line = scenes[0][1]["entities"][0]["lines"][0]
    _, _, backbones = result_and_problem
    assert line.get("type", "LINE_STRIP") == "LINE_STRIP" and len(line["points"]) == len(backbones[0])


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.95])
def test_truncated_file_fails_cleanly(plan_path, tmp_path, keep):
    data = plan_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(PlanFileError, match="truncated") as err:
        read_plan(cut)
    assert "\n" not in str(err.value)


def test_non_mcap_and_missing_files_fail_cleanly(tmp_path):
    junk = tmp_path / "plan.mcap"
    junk.write_text("[start]\ntau = [1, 2, 3]\n")
    with pytest.raises(PlanFileError, match="not an MCAP file"):
        read_plan(junk)
    with pytest.raises(PlanFileError, match="no such file"):
        read_plan(tmp_path / "absent.mcap")


def test_corrupted_middle_fails_cleanly(plan_path, tmp_path):
    data = bytearray(plan_path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(PlanFileError):
        read_plan(bad)


def test_foreign_mcap_is_refused(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    with pytest.raises(PlanFileError, match="not a crhil plan"):
        read_plan(path)


def test_inconsistent_path_is_refused(tmp_path, result_and_problem):
    from dataclasses import replace

    result, problem, _ = result_and_problem
    inner = [i for i, w in enumerate(result.path) if w.node_id > 0][:-1]
    assert inner, "the test plan needs a node between start and goal"
    k = inner[0]
    skipped = replace(result, path=result.path[:k] + result.path[k + 1:])
    path = tmp_path / "bad.mcap"
    write_plan(path, skipped, robot=problem.robot.fingerprint(), problem=problem.as_dict())
    with pytest.raises(PlanFileError, match="does not follow"):
        read_plan(path)


def test_importing_planning_leaves_io_out():
    import subprocess
    import sys

    code = "import sys, crhil.planning\nprint(','.join(m for m in ('can', 'mcap') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
