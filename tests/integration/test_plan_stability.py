"""``crhil plan`` in energy and rank stability, through the console script."""

from __future__ import annotations

import json

import numpy as np

from crhil.config import load_problem
from crhil.model import StaticsModel, stability
from crhil.records.plan_file import read_plan
from tests.conftest import PLANS


def test_scenario1_start_is_refused_in_energy_mode(run_crhil, tmp_path) -> None:
    out = tmp_path / "p.mcap"
    proc = run_crhil("plan", PLANS / "scenario1.toml", "-o", out)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "start is unstable: Morse index 1 (out-of-plane bending)" in lines[0]
    # ... and says where it would roll: the goal's branch (tip x = +18.5 mm), lower in energy.
    assert "it would roll to the minimum with its tip at [18.5, 0.0, 77.4] mm (E 0.0861 J -> 0.0614 J)" in lines[0]
    assert "Traceback" not in proc.stderr and not out.exists()


def test_rank_mode_still_plans_scenario1(run_crhil, tmp_path) -> None:
    # Seeds 1-3 plan scenario 1 in rank mode (seed 0 ends without a path);
    # the outcome depends on the seed only (no time limit).
    out = tmp_path / "p.mcap"
    proc = run_crhil("plan", PLANS / "scenario1.toml", "-o", out, "--stability", "rank", "--seed", 1, "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["success"] and summary["stability"] == "rank"
    plan = read_plan(out)
    assert plan.stability == "rank" and plan.success
    # The paper's test lets the path start on (and leave) the saddle.
    problem = load_problem(PLANS / "scenario1.toml")
    model = StaticsModel(problem.robot, problem.world)
    first = model.solve(plan.waypoints[0].tau, plan.waypoints[0].lam)
    assert stability(model, first).morse_index == 1


def test_default_plan_of_scenario2_has_only_minima(run_crhil, tmp_path) -> None:
    out = tmp_path / "p.mcap"
    proc = run_crhil("plan", PLANS / "scenario2.toml", "-o", out, "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["stability"] == "energy"
    plan = read_plan(out)
    assert plan.stability == "energy" and plan.planner["stability"] == "energy"
    problem = load_problem(PLANS / "scenario2.toml")
    model = StaticsModel(problem.robot, problem.world)
    for k, w in enumerate(plan.waypoints):
        eq = model.solve(w.tau, w.lam)
        assert eq.converged and eq.iterations <= 1, k
        assert stability(model, eq).morse_index == 0, k


def test_old_plan_files_read_as_rank_mode(tmp_path) -> None:
    # A plan file written before the setting existed: its planner settings
    # have no "stability" (rewrite a shipped plan's config record without it).
    from mcap.reader import make_reader
    from mcap.writer import Writer

    old = tmp_path / "old.mcap"
    with (PLANS / "scenario1.mcap").open("rb") as src, old.open("wb") as dst:
        reader = make_reader(src)
        writer = Writer(dst)
        writer.start(profile=reader.get_header().profile, library=reader.get_header().library)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0), dict(channel.metadata))
            data = message.data
            if channel.topic == "/plan/config":
                config = json.loads(data)
                assert config["planner"].pop("stability") == "rank"
                data = json.dumps(config).encode()
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time,
                               message.sequence)
        writer.finish()
    plan = read_plan(old)
    assert "stability" not in plan.planner
    assert plan.stability == "rank"


def test_unknown_stability_is_one_line(run_crhil, tmp_path) -> None:
    problem = tmp_path / "p.toml"
    problem.write_text((PLANS / "scenario2.toml").read_text() + '\n[planner]\nstability = "wobbly"\n')
    proc = run_crhil("plan", problem, "-o", tmp_path / "p.mcap")
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "planner.stability" in proc.stderr and "wobbly" in proc.stderr
    proc = run_crhil("plan", PLANS / "scenario2.toml", "-o", tmp_path / "p.mcap", "--stability", "maybe")
    assert proc.returncode == 2 and "--stability" in proc.stderr
    problem.write_text((PLANS / "scenario2.toml").read_text() + '\n[planner]\nstability = "rank"\nmax_nodes = 20\n')
    proc = run_crhil("plan", problem, "-o", tmp_path / "q.mcap", "--json")
    assert proc.returncode in (0, 1), proc.stderr
    assert json.loads(proc.stdout)["stability"] == "rank" and read_plan(tmp_path / "q.mcap").stability == "rank"
    np.testing.assert_equal(read_plan(tmp_path / "q.mcap").planner["max_nodes"], 20)
