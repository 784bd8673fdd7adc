"""The OMPL peer's set-up: its bounds hold the problem's ends, its tension box is crhil's, and it plans branches."""

from __future__ import annotations

import numpy as np
import pytest


def _ends(name: str):
    from crhil.bench.statics import bundled_problem
    from crhil.model import StaticsModel
    from crhil.planning import config_from_mapping

    problem = bundled_problem(name)
    config = config_from_mapping(problem.planner, name)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    start = model.solve(np.array(problem.start.tau), problem.start.lambda_guess)
    goal = model.solve(np.array(problem.goal.tau), problem.goal.lambda_guess)
    return model, config, start, goal


@pytest.mark.parametrize("name", ["branches", "excursion"])
def test_ompl_bounds_hold_the_start_and_goal_and_use_crhils_tension_box(name):
    """branches' flanks twist the rod beyond the free-space lambda box; OMPL refused both ends as out of bounds."""
    from crhil.bench.ompl_peer import ambient_box
    from crhil.planning.atlas_rrt_star import AtlasExtender
    from crhil.planning.baselines import lambda_box
    from crhil.planning.continuation import State
    from crhil.planning.rrt_star import Counters

    model, config, start, goal = _ends(name)
    lo, hi = ambient_box(model, config, [start.x, goal.x])
    for end in (start, goal):
        assert np.all(lo <= end.x) and np.all(end.x <= hi)  # OMPL's bounds are inclusive
    if name == "branches":  # the case that was refused: outside the free-space box, inside OMPL's
        free_lo, free_hi = lambda_box(model, np.asarray(config.lambda_margin))
        assert not (free_lo[2] <= start.lam[2] <= free_hi[2])
    # The tensions are bounded as crhil's atlas planners bound them (the length keeps its whole range).
    a, b = State.of(start, model), State.of(goal, model)
    extender = AtlasExtender(model, a, config, Counters())
    extender.bound([a, b])
    np.testing.assert_array_equal(lo[6:], extender.lo)
    np.testing.assert_array_equal(hi[6:], extender.hi)


def test_ompl_box_is_the_robots_range_or_a_users_margin_box():
    """The default (crhil's whole-limits box): the robot's range; a user's margin box: the ends +- margin."""
    import dataclasses

    from crhil.bench.ompl_peer import ambient_box

    model, config, start, goal = _ends("branches")
    assert config.tension_box == "limits"
    lo, hi = ambient_box(model, config, [start.x, goal.x])
    np.testing.assert_array_equal(lo[6:], model.robot.tau_lower)
    np.testing.assert_array_equal(hi[6:], model.robot.tau_upper)
    boxed = dataclasses.replace(config, tension_box="margin", tension_margin_n=8.0)
    lo, hi = ambient_box(model, boxed, [start.x, goal.x])
    np.testing.assert_array_equal(lo[6:], [12.0, -8.0, model.robot.min_length_m])  # branches' ends: (20 N, 0)
    np.testing.assert_array_equal(hi[6:], [28.0, 8.0, model.robot.max_length_m])


def test_best_ompl_row_has_more_successes_then_less_cpu_and_faces_the_default():
    from crhil.bench.planners import _ompl_better, vs_ompl

    def row(planner, successes, first_cpu, first_s, **kw):
        return {"problem": "bar", "planner": planner, "successes": successes, "runs": 4,
                "first_cpu_s_median": first_cpu, "time_to_first_path_s_median": first_s, **kw}

    fast_rare, slow_sure = row("ompl-atlas-a", 1, 0.1, 0.2), row("ompl-atlas-b", 3, 2.0, 4.0, ompl_best=True)
    assert _ompl_better(slow_sure, fast_rare) and not _ompl_better(fast_rare, slow_sure)
    assert _ompl_better(row("c", 3, 1.0, 1.0), slow_sure)
    assert _ompl_better(row("d", 3, 9.0, 9.0), row("e", 3, None, None))
    ours = row("atlas-birrt-star", 4, 0.5, 1.0, default=True)
    [v] = vs_ompl([ours, fast_rare, slow_sure])
    assert (v["ours"], v["ompl"], v["ours_successes"], v["ompl_successes"]) == ("atlas-birrt-star", "ompl-atlas-b", 4, 3)
    assert v["cpu_ratio"] == pytest.approx(4.0) and v["wall_ratio"] == pytest.approx(4.0)


def test_bench_refuses_no_ompl_with_ompl_only_in_one_line(run_crhil):
    out = run_crhil("bench", "planners", "--no-ompl", "--ompl-only", "--problems", "scenario2", timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--ompl-only" in lines[0] and "Traceback" not in out.stderr


def test_ompl_peer_plans_on_branches_past_its_start():
    """Through the bench's own subprocess runner: OMPL now checks states on branches (it stopped at once before)."""
    pytest.importorskip("ompl")
    from crhil.bench.planners import _ompl_run

    # With a fixed seed OMPL draws the same samples on any machine; only how far it gets in a
    # given CPU time varies. Seed 0 reaches the goal after about 30 nodes (measured 0.6-1 s of CPU
    # on a loaded 2-core machine; seeds 1 and 2 find no path in 20 s), so a 10 s limit leaves it
    # a path with room to spare, and the bench's edge check runs on it.
    result = _ompl_run("branches", 0, 10.0, "RRTConnect", "energy")
    assert "error" not in result, result
    assert result["validity_checks"] > 10 and result["nodes"] >= 2 and result["charts"] > 2
    assert result["success"] and result["cpu_s"] < 10.0
    assert result["edges"] >= 1 and result["edges_valid"] == result["edges"]


def test_parallel_ompl_runs_land_in_their_own_rows(monkeypatch):
    """--jobs: runs finish out of order; each row summarises its own planner's seeds, the better one flagged."""
    import time

    from crhil.bench import planners as bench

    def fake(problem, seed, limit, planner, stability):
        time.sleep(0.01 * ((seed * 7 + len(planner)) % 3))  # finish out of submission order
        ok = planner == "PRM" or seed == 0
        cpu = {"PRM": 1.0, "KPIECE1": 0.1}[planner] + seed
        return {"success": ok, "time_s": 2 * cpu, "cpu_s": cpu, "nodes": 10 + seed, "cost_mm": 50.0,
                "path_valid": ok and seed != 1, "planner": planner, "seed": seed, "stability": stability}

    monkeypatch.setattr(bench, "_ompl_run", fake)
    rows = bench._ompl_rows(("bar", "scenario1"), ("KPIECE1", "PRM"), 4, 5.0, 3, False)
    assert [(r["problem"], r["planner"]) for r in rows] == [
        (p, n) for p in ("bar", "scenario1") for n in ("ompl-atlas-kpiece1", "ompl-atlas-prm")]
    for r in rows:
        assert r["stability"] == ("rank" if r["problem"] == "scenario1" else "energy")
        if r["planner"] == "ompl-atlas-prm":  # seeds 0-3 all plan: CPU 1, 2, 3, 4
            assert (r["successes"], r["first_cpu_s_median"], r["paths_valid"], r["ompl_best"]) == (4, 2.5, 3, True)
        else:  # only seed 0 plans, faster: fewer successes lose
            assert (r["successes"], r["first_cpu_s_median"], r["paths_valid"], r["ompl_best"]) == (1, 0.1, 1, False)
