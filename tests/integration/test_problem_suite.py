"""The bundled problems of our own design: each end a true minimum, each with a path shown to exist.

A path is shown to exist by hand continuation through via points in tau:
every point on it is a converged, full-rank, collision-free equilibrium with
Morse index 0 (``Check()``), reached from its neighbour without a jump in
Lambda(0). Where it is true, the straight line in tau between start and goal
(or, when they share one tau, the direct swings) is shown not to be a path,
so the problem needs its detour.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from crhil.bench.statics import BUNDLED_PROBLEMS, bundled_problem
from crhil.cli import main
from crhil.model import StaticsModel, branches
from crhil.model.stability import Check, stability

PLANS = Path(__file__).resolve().parents[2] / "plans"
# A continuation step whose Lambda(0) moves more than this has jumped branches [N].
JUMP_LAMBDA0 = 0.3
# Largest step between two checked points: tensions [N], length [m].
STEP_TENSION_N = 0.25
STEP_LENGTH_M = 0.0005
CHECK = Check()


@dataclass(frozen=True, slots=True)
class Case:
    """A problem's hand path and the direct routes that fail.

    Attributes
    ----------
    detour
        (K, 3) [N, N, m] via points in tau from the start's tau to the goal's.
    direct
        Routes (each (J, 3) [N, N, m] via points from the start's tau) that
        a planner would try first and that do not reach the goal.
    """

    detour: tuple[tuple[float, float, float], ...]
    direct: tuple[tuple[tuple[float, float, float], ...], ...]


CASES = {
    # Unbend while short, grow through the slot straight, then lean.
    "passage": Case(
        detour=((-25.0, 0.0, 0.030), (0.0, 0.0, 0.030), (0.0, 0.0, 0.090), (3.0, 0.0, 0.090)),
        direct=(((-25.0, 0.0, 0.030), (3.0, 0.0, 0.090)),),
    ),
    # Release leaning to +y past the rail's end, lean to -y, tension again.
    "branches": Case(
        detour=((20.0, 0.0, 0.085), (20.0, 3.0, 0.085), (5.0, 3.0, 0.085), (5.0, -3.0, 0.085),
                (20.0, -3.0, 0.085), (20.0, 0.0, 0.085)),
        direct=(((20.0, 0.0, 0.085), (20.0, -6.0, 0.085), (20.0, 0.0, 0.085)),
                ((20.0, 0.0, 0.085), (5.0, 0.0, 0.085), (20.0, 0.0, 0.085))),
    ),
    # Bend hard while short, grow past the ball, relax onto it.
    "excursion": Case(
        detour=((0.0, 0.0, 0.025), (28.0, 0.0, 0.025), (28.0, 0.0, 0.090), (10.0, 0.0, 0.090)),
        direct=(((0.0, 0.0, 0.025), (10.0, 0.0, 0.090)),
                # the old default tension box's edge: the ends' largest tau1 plus 8 N
                ((0.0, 0.0, 0.025), (18.0, 0.0, 0.025), (18.0, 0.0, 0.090), (10.0, 0.0, 0.090))),
    ),
    # Release, swing out of the bending plane past the short bar's end, bend to +x there, swing back.
    "swing": Case(
        detour=((3.0, 0.0, 0.085), (-3.0, 0.0, 0.085), (-3.0, 25.0, 0.085), (6.0, 25.0, 0.085), (3.0, 0.0, 0.085)),
        direct=(((3.0, 0.0, 0.085), (3.0, 40.0, 0.085), (3.0, 0.0, 0.085)),   # swinging at the start's bend folds
                ((3.0, 0.0, 0.085), (3.0, -40.0, 0.085), (3.0, 0.0, 0.085)),
                # retracting as far as min_length_m allows, then releasing and extending
                ((3.0, 0.0, 0.085), (3.0, 0.0, 0.075), (-3.0, 0.0, 0.075), (-3.0, 0.0, 0.085), (3.0, 0.0, 0.085)),
                # the same swing past the bar's end at |tau2| 20 N: too close to it
                ((3.0, 0.0, 0.085), (-3.0, 0.0, 0.085), (-3.0, 20.0, 0.085), (6.0, 20.0, 0.085), (3.0, 0.0, 0.085))),
    ),
    # The same past the wall's one end, at tau2 = 30 N.
    "wall": Case(
        detour=((3.0, 0.0, 0.085), (-3.0, 0.0, 0.085), (-3.0, 30.0, 0.085), (6.0, 30.0, 0.085), (3.0, 0.0, 0.085)),
        direct=(((3.0, 0.0, 0.085), (3.0, 40.0, 0.085), (3.0, 0.0, 0.085)),
                ((3.0, 0.0, 0.085), (3.0, -40.0, 0.085), (3.0, 0.0, 0.085)),
                ((3.0, 0.0, 0.085), (3.0, 0.0, 0.075), (-3.0, 0.0, 0.075), (-3.0, 0.0, 0.085), (3.0, 0.0, 0.085)),
                ((3.0, 0.0, 0.085), (-3.0, 0.0, 0.085), (-3.0, 25.0, 0.085), (6.0, 25.0, 0.085), (3.0, 0.0, 0.085)),
                # round the far end: the wall reaches beyond the robot's reach
                ((3.0, 0.0, 0.085), (-3.0, 0.0, 0.085), (-3.0, -40.0, 0.085), (6.0, -40.0, 0.085), (3.0, 0.0, 0.085))),
    ),
    # Sixteen objects: sweep the corridor between the four inner balls, from
    # leaning on the -x pair to leaning on the +x pair.
    "cluttered": Case(
        detour=((-8.0, 0.0, 0.090), (8.0, 0.0, 0.090)),
        direct=(),
    ),
}
NAMES = tuple(CASES)


@pytest.fixture(scope="module", params=NAMES)
def suite(request):  # type: ignore[no-untyped-def]
    problem = bundled_problem(request.param)
    return request.param, problem, StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)


def _follow(model: StaticsModel, lam: np.ndarray, via) -> tuple[list, str]:  # type: ignore[no-untyped-def,type-arg]
    """Continue from ``lam`` at via[0] through ``via``; the states and "" or why it stopped."""
    via = np.asarray(via, dtype=float)
    states = [model.solve(via[0], lam)]
    for a, b in zip(via[:-1], via[1:], strict=True):
        d = np.abs(b - a)
        n = max(1, int(np.ceil(max(d[0] / STEP_TENSION_N, d[1] / STEP_TENSION_N, d[2] / STEP_LENGTH_M))))
        leg = branches.follow(model, states[-1], b, CHECK, settings=branches.FollowSettings(
            steps=n, secant=False, max_lambda0_jump=JUMP_LAMBDA0))
        states.extend(leg.states)
        if leg.outcome is not branches.Outcome.REACHED:
            assert leg.last is not None
            return states, f"{leg.outcome.value}: {leg.reason} at tau {np.round(leg.last.tau, 5).tolist()}"
    return states, ""


def _ends(problem, model):  # type: ignore[no-untyped-def]
    return (model.solve(problem.start.tau, problem.start.lambda_guess),
            model.solve(problem.goal.tau, problem.goal.lambda_guess))


def test_the_suite_is_bundled_and_the_copies_are_equal() -> None:
    for name in NAMES:
        assert name in BUNDLED_PROBLEMS
        bundled = resources.files("crhil.problems").joinpath(f"{name}.toml").read_text()
        assert bundled == (PLANS / f"{name}.toml").read_text()


def test_both_ends_are_collision_free_minima(suite) -> None:  # type: ignore[no-untyped-def]
    name, problem, model = suite
    for which, eq in zip(("start", "goal"), _ends(problem, model), strict=True):
        assert eq.converged and eq.rank_stable and eq.collision_free, f"{name} {which}: {eq.status}"
        assert stability(model, eq).morse_index == 0, f"{name} {which}"
        assert CHECK(model, eq).ok
        # The guess is on the branch: the solve barely moves it.
        guess = problem.start.lambda_guess if which == "start" else problem.goal.lambda_guess
        np.testing.assert_allclose(eq.lam, guess, atol=2e-3)


def test_the_ends_through_the_cli(suite, capsys) -> None:  # type: ignore[no-untyped-def]
    name, problem, _ = suite
    for end in (problem.start, problem.goal):
        argv = ["statics", str(PLANS / f"{name}.toml"), "--tau", *map(str, end.tau),
                "--guess", *map(str, end.lambda_guess), "--json"]
        assert main(argv) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["converged"] and out["stable"] and out["collision_free"]
        assert out["clearance_m"] > 3e-4


def test_the_hand_path_exists(suite) -> None:  # type: ignore[no-untyped-def]
    name, problem, model = suite
    detour = np.asarray(CASES[name].detour)
    np.testing.assert_array_equal(detour[0], problem.start.tau)
    np.testing.assert_array_equal(detour[-1], problem.goal.tau)
    start, goal = _ends(problem, model)
    states, why = _follow(model, start.lam, detour)
    assert not why, f"{name}: {why}"
    np.testing.assert_allclose(states[-1].lam, goal.lam, atol=1e-6)


def test_the_direct_routes_are_not_paths(suite) -> None:  # type: ignore[no-untyped-def]
    name, problem, model = suite
    start, goal = _ends(problem, model)
    for route in CASES[name].direct:
        states, why = _follow(model, start.lam, route)
        reached = not why and np.allclose(states[-1].lam, goal.lam, atol=1e-6)
        assert not reached, f"{name}: {route} reaches the goal"
        if not why:  # it went round and came back to where it began
            np.testing.assert_allclose(states[-1].lam, start.lam, atol=1e-6)


def test_passage_holds_tau1_to_a_few_newtons_in_the_slot() -> None:
    problem = bundled_problem("passage")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    centre = model.solve(np.array([0.0, 0.0, 0.060]))
    assert CHECK(model, centre).ok
    for sign in (1.0, -1.0):
        states, why = _follow(model, centre.lam, [(0.0, 0.0, 0.060), (8.0 * sign, 0.0, 0.060)])
        assert "collision" in why
        assert 4.0 < abs(states[-1].tau[0]) < 8.0


def test_branches_are_mirror_flanks_of_the_rail() -> None:
    problem = bundled_problem("branches")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    start, goal = _ends(problem, model)
    np.testing.assert_array_equal(start.tau, goal.tau)
    assert start.tip_position_m[1] > 3e-3 and goal.tip_position_m[1] < -3e-3
    np.testing.assert_allclose(start.tip_position_m * [1, -1, 1], goal.tip_position_m, atol=1e-9)


def test_excursion_needs_tens_of_newtons() -> None:
    problem = bundled_problem("excursion")
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    start, _ = _ends(problem, model)
    # Growing at any bend the default tension box allows (the ends' tau1 in
    # [0, 10] N plus 8 N), and even at 20 N, runs into the ball.
    for t1, t2 in ((6.0, 0.0), (12.0, 0.0), (18.0, 0.0), (18.0, 8.0), (20.0, 0.0)):
        _, why = _follow(model, start.lam, [(0.0, 0.0, 0.025), (t1, t2, 0.025), (t1, t2, 0.090)])
        assert "collision" in why, (t1, t2)
    # The detour lies within the robot's limits, the default planner's tension box.
    peak = max(tau[0] for tau in CASES["excursion"].detour)
    assert peak > max(problem.start.tau[0], problem.goal.tau[0]) + 8.0
    assert peak <= problem.robot.max_tension_n


@pytest.mark.parametrize("name", ["swing", "wall"])
def test_swing_and_wall_are_two_branches_at_one_tau_joined_far_out_of_the_plane(name) -> None:
    problem = bundled_problem(name)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    start, goal = _ends(problem, model)
    np.testing.assert_array_equal(start.tau, goal.tau)
    assert start.tip_position_m[0] < -3e-3 and goal.tip_position_m[0] > 3e-3
    # Retracting is blocked: the bar problem's way (beneath the bar at 62 mm) needs less than min_length_m.
    assert problem.robot.min_length_m == 0.075
    need = max(abs(tau[1]) for tau in CASES[name].detour)
    assert need >= 25.0 and need <= problem.robot.max_tension_n


def test_no_bundled_problem_carries_planner_settings() -> None:
    """A problem is solved with the planner's defaults: none ships a [planner] table (scenario 1's rank
    stability is the bench's choice, ``crhil.bench.planners.SUITE_STABILITY``)."""
    for name in BUNDLED_PROBLEMS:
        assert bundled_problem(name).planner == {}, name
        assert "[planner]" not in (PLANS / f"{name}.toml").read_text(), name


@pytest.mark.parametrize("name", ["swing", "wall", "excursion"])
def test_crhil_plan_solves_the_excursion_problems_with_its_defaults(name, tmp_path, capsys) -> None:
    """Through ``crhil plan``: the default planner finds the path far from the ends' tensions; the old
    default box (the ends' tensions +-8 N, now an explicit user option) cannot hold it."""
    from crhil.records.plan_file import read_plan

    out = tmp_path / f"{name}.mcap"
    assert main(["plan", str(PLANS / f"{name}.toml"), "-o", str(out), "--seed", "0", "--max-nodes", "150",
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["status"] == "exact"
    taus = np.array([w.tau for w in read_plan(out).waypoints])
    ends = np.array([bundled_problem(name).start.tau, bundled_problem(name).goal.tau])
    assert np.abs(taus[:, :2]).max() > np.abs(ends[:, :2]).max() + 8.0
    boxed = tmp_path / f"{name}-margin.toml"
    boxed.write_text((PLANS / f"{name}.toml").read_text()
                     + '\n[planner]\ntension_box = "margin"\ntension_margin_n = 8.0\n')
    assert main(["plan", str(boxed), "-o", str(tmp_path / "boxed.mcap"), "--seed", "0", "--max-nodes", "150",
                 "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["status"] == "no_path"


TRIALS = PLANS / "trials"


@pytest.mark.parametrize("name", ["diagonal", "nook", "post"])
def test_crhil_plan_solves_the_problems_written_after_the_default_was_chosen(name, tmp_path, capsys) -> None:
    """Problems nobody tuned the planner for (``plans/trials``, no [planner] table): ``crhil plan`` with its
    defaults finds a path at seed 0, and it ends on the goal's branch."""
    from crhil.config import load_problem
    from crhil.records.plan_file import read_plan

    problem_file = TRIALS / f"{name}.toml"
    assert "[planner]" not in problem_file.read_text()
    out = tmp_path / f"{name}.mcap"
    assert main(["plan", str(problem_file), "-o", str(out), "--seed", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "exact"
    problem = load_problem(problem_file)
    model = StaticsModel(problem.robot, problem.world, n_steps=problem.n_steps)
    _, goal = _ends(problem, model)
    last = read_plan(out).waypoints[-1]
    np.testing.assert_allclose(last.tau, goal.tau, atol=1e-9)
    np.testing.assert_allclose(last.lam, goal.lam, atol=1e-6)
