"""The default planner (two-tree AtlasRRT*) through ``crhil plan``: reach, reversible edges, registry, paper settings."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from crhil.planning.registry import DEFAULT_PLANNER, REGISTRY
from tests.conftest import PLANS

# Seed 0 finds its first path at 71 nodes on bar and 11 on passage (the
# one-tree AtlasRRT* plans passage in 0 of 5 seeds at 300 nodes); the runs
# go on past it, so the path's goal-tree part has been rewired.
BUDGET = {"bar": 120, "passage": 60}


@pytest.fixture(scope="module", params=sorted(BUDGET))
def planned(request, tmp_path_factory, run_crhil):
    name = request.param
    out = tmp_path_factory.mktemp(name) / f"{name}.mcap"
    proc = run_crhil("plan", PLANS / f"{name}.toml", "-o", out, "--seed", "0",
                     "--max-nodes", str(BUDGET[name]), "--json")
    return name, proc, out


def test_the_default_planner_finds_a_path_through_the_cli(planned):
    from crhil.records.plan_file import read_plan

    name, proc, out = planned
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["success"] is True and d["planner"] == DEFAULT_PLANNER == "atlas-birrt-star"
    assert d["stability"] == "energy" and d["nodes"] == BUDGET[name] and d["cost_mm"] > 0
    plan = read_plan(out)
    assert plan.planner_name == DEFAULT_PLANNER and len(plan.waypoints) == d["waypoints"]
    # Both trees are in the file, and the path crosses from one to the other at its link.
    assert {n.tree_id for n in plan.tree} == {0, 1} and len(plan.links) == 1
    a, b = plan.links[0]
    ids = [w.node_id for w in plan.waypoints if w.node_id >= 0]
    assert ids[0] == 0 and (a, b) in set(zip(ids, ids[1:], strict=False))
    assert plan.tree[ids[-1]].tree_id == 1 and plan.tree[ids[-1]].parent_id == -1  # ends at the goal root


def test_goal_tree_edges_walked_backwards_are_valid_edges(planned):
    """Every goal-tree edge of the path, continued child to parent, is a valid edge arriving at the parent."""
    from crhil.config import load_problem
    from crhil.execution.preflight import check_waypoints
    from crhil.model import StaticsModel, branches
    from crhil.planning import config_from_mapping
    from crhil.planning.atlas import Metric
    from crhil.planning.continuation import ContinuationSettings, State, continue_edge
    from crhil.records.plan_file import read_plan

    name, proc, out = planned
    assert proc.returncode == 0, proc.stderr
    plan = read_plan(out)
    problem = load_problem(PLANS / f"{name}.toml")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    # The executor's pre-flight: every waypoint, reversed goal-tree edges included, is a minimum.
    assert check_waypoints(model, np.array([w.lam for w in plan.waypoints]),
                           np.array([w.tau for w in plan.waypoints])).ok
    config = config_from_mapping(problem.planner)
    metric = Metric.of(config.metric)
    # Three halvings, not the planner's one: where a tendon goes slack (bar
    # seed 0's node 115, tau1 = -0.17 N at the 25 mm length limit) the
    # tangent at the slack end is one-sided, and predicts the other end to
    # 9.9 in M over a distance of 6.9 (from the other end: 0.3). The
    # forward edge passed in one step; walked back it needs a shorter first
    # step, and then arrives.
    settings = ContinuationSettings(step=config.continuation_step, max_halvings=3,
                                    sweep_halvings=config.sweep_halvings, max_iterations=config.max_iterations,
                                    check=config.check)
    ids = [w.node_id for w in plan.waypoints if w.node_id >= 0]
    backwards = [(u, v) for u, v in zip(ids, ids[1:], strict=False) if plan.tree[u].parent_id == v]
    assert backwards and all(plan.tree[u].tree_id == 1 for u, _ in backwards)
    for u, v in backwards:
        child, parent = plan.tree[u], plan.tree[v]
        start = State.of(model.solve(child.tau, child.lam), model)
        slope = branches.tangent_at(model, start.lam, start.tau) @ (parent.tau - child.tau)
        edge = continue_edge(model, start, parent.tau, slope, metric, settings, lam_target=parent.lam)
        assert edge.valid, (u, v, edge.reason)
        # One branch both ways: the same sign of det F_lambda at every point.
        assert {s.det_sign for s in edge.states} == {start.det_sign}


def test_a_path_that_walks_a_goal_tree_edge_forwards_is_refused(planned, tmp_path):
    """The file checks the direction: a goal-tree node relabelled as a start-tree node breaks the path."""
    from crhil.errors import PlanFileError
    from crhil.planning.result import PlanResult, PlanStats, PlanStatus, Waypoint
    from crhil.records.plan_file import read_plan, write_plan

    _, proc, out = planned
    assert proc.returncode == 0, proc.stderr
    plan = read_plan(out)
    stats = PlanStats(**{**plan.stats, "time_s": 0.0, "time_to_first_path_s": None})
    result = PlanResult(PlanStatus.EXACT, plan.planner_name, plan.seed, plan.waypoints, plan.cost_mm,
                        plan.charts, plan.tree, stats, config=plan.planner, links=plan.links)
    good = tmp_path / "good.mcap"
    write_plan(good, result, robot=plan.robot, problem=plan.problem)
    assert read_plan(good).links == plan.links
    # Without the link the two trees are not joined.
    unlinked = tmp_path / "unlinked.mcap"
    write_plan(unlinked, replace(result, links=()), robot=plan.robot, problem=plan.problem)
    with pytest.raises(PlanFileError, match="does not follow"):
        read_plan(unlinked)
    # The path reversed: it would walk the start tree backwards and end at the start.
    rev = tmp_path / "reversed.mcap"
    flipped: tuple[Waypoint, ...] = tuple(reversed(plan.waypoints))
    write_plan(rev, replace(result, path=flipped), robot=plan.robot, problem=plan.problem)
    with pytest.raises(PlanFileError, match="must start at the tree root"):
        read_plan(rev)
    # A goal-tree node filed under the start tree: its parent is then in the other tree.
    nodes = list(plan.tree)
    k = next(i for i, n in enumerate(nodes) if n.tree_id == 1 and n.parent_id >= 0)
    nodes[k] = replace(nodes[k], tree_id=0)
    mixed = tmp_path / "mixed.mcap"
    write_plan(mixed, replace(result, tree=tuple(nodes)), robot=plan.robot, problem=plan.problem)
    with pytest.raises(PlanFileError, match="in the other tree"):
        read_plan(mixed)


def test_the_registry_gives_the_cli_its_planner_choices(run_crhil, tmp_path):
    help_text = run_crhil("plan", "--help").stdout
    for name, spec in REGISTRY.items():
        assert name in help_text and spec.summary.split(":")[0] in " ".join(help_text.split())
    bad = run_crhil("plan", PLANS / "scenario2.toml", "-o", tmp_path / "x.mcap", "--planner", "rrt-connect")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    line = bad.stderr.strip().splitlines()[-1]
    assert "--planner" in line and all(repr(name) in line for name in REGISTRY)
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("planner", ["atlas-rrt-star", "rrt-star-lambda-tau"])
def test_paper_settings_change_the_settings_recorded_in_the_plan_file(run_crhil, tmp_path, planner):
    from crhil.planning.settings import PAPER
    from crhil.records.plan_file import read_plan

    recorded = {}
    for flag in ((), ("--paper-settings",)):
        out = tmp_path / f"{planner}{''.join(flag)}.mcap"
        proc = run_crhil("plan", PLANS / "excursion.toml", "-o", out, "--planner", planner, "--max-nodes", "12",
                         "--seed", "1", "--json", *flag)
        assert proc.returncode in (0, 1), proc.stderr
        assert json.loads(proc.stdout)["paper_settings"] is bool(flag)
        recorded[bool(flag)] = read_plan(out).planner
    ours, paper = recorded[False], recorded[True]
    for key, value in PAPER[planner].items():
        assert paper[key] == value
    if planner == "atlas-rrt-star":
        # The paper's R, epsilon, beta and delta beta R step over the whole tension range.
        assert (paper["chart_radius"], paper["chart_epsilon"], paper["exploration"]) == (10.0, 5.0, 5.0)
        assert paper["extension"] == 0.0 and paper["tension_box"] == "limits" and paper["tension_margin_n"] is None
        assert (ours["chart_radius"], ours["extension"], ours["tension_box"]) == (6.0, 8.0, "limits")
    else:
        assert paper["extension"] == ours["extension"] == 20.0
    # Flags still win over the paper's values.
    assert paper["max_nodes"] == 12 and paper["planner"] == planner
