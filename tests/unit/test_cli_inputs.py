"""Bad input through the ``crhil`` entry point: one line naming the flag or key, exit 2, inputs untouched.

Most cases call ``crhil.cli.main`` in-process (the console script's
function) so a traceback would surface as an uncaught exception; the cases
that could hang (a FIFO) run the console script in a subprocess with a
timeout.
"""

from __future__ import annotations

import json
import os
import shutil
import stat

import pytest

from crhil.cli import main
from tests.conftest import PLANS

TAU = ("--tau", "3", "0", "0.08")


@pytest.fixture
def crhil(capsys):
    """``crhil(*args) -> (exit code, stdout, stderr)`` through ``crhil.cli.main``."""

    def run(*args: object) -> tuple[int, str, str]:
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:  # argparse usage errors and --help
            code = exc.code if isinstance(exc.code, int) else 2
        out, err = capsys.readouterr()
        return code, out, err

    return run


def one_line(result: tuple[int, str, str], *needles: str) -> str:
    code, _, err = result
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def problem(tmp_path):
    path = tmp_path / "p.toml"
    shutil.copy(PLANS / "scenario2.toml", path)  # its start and goal are minima: it plans
    return path


@pytest.fixture
def plan_file(tmp_path):
    path = tmp_path / "plan.mcap"
    shutil.copy(PLANS / "scenario1.mcap", path)
    return path


def _toml(tmp_path, text: str, name: str = "bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------ outputs


def test_execute_log_equal_to_the_plan_is_refused_and_the_plan_kept(crhil, plan_file):
    before = plan_file.read_bytes()
    one_line(crhil("execute", plan_file, "--sim", "--fast", "--log", plan_file), "--log", "is also an input")
    assert plan_file.read_bytes() == before


def test_execute_log_through_a_symlink_or_another_spelling_is_refused(crhil, plan_file, tmp_path):
    link = tmp_path / "link.mcap"
    link.symlink_to(plan_file)
    before = plan_file.read_bytes()
    one_line(crhil("execute", plan_file, "--sim", "--fast", "--log", link), "--log", "is also an input")
    other = tmp_path / "sub" / ".." / "plan.mcap"
    (tmp_path / "sub").mkdir()
    one_line(crhil("execute", plan_file, "--sim", "--fast", "--log", other), "--log", "is also an input")
    assert plan_file.read_bytes() == before


def test_execute_log_may_not_overwrite_the_rig_file(crhil, plan_file, tmp_path):
    rig = _toml(tmp_path, "[rig]\nseed = 1\n", "rig.toml")
    one_line(crhil("execute", plan_file, "--sim", "--fast", "--rig", rig, "--log", rig), "--log", "rig.toml")
    assert rig.read_text() == "[rig]\nseed = 1\n"


def test_plan_output_equal_to_the_problem_is_refused_and_the_problem_kept(crhil, problem):
    before = problem.read_bytes()
    one_line(crhil("plan", problem, "-o", problem, "--max-nodes", 2), "-o", "is also an input")
    assert problem.read_bytes() == before


def test_hard_link_to_the_input_is_refused(crhil, problem, tmp_path):
    link = tmp_path / "hard.toml"
    os.link(problem, link)
    one_line(crhil("plan", problem, "-o", link, "--max-nodes", 2), "-o", "is also an input")


@pytest.mark.parametrize("command", ["plan", "plot", "calibrate"])
def test_output_naming_a_directory_is_refused(crhil, command, problem, plan_file, tmp_path):
    folder = tmp_path / "out.png"
    folder.mkdir()
    args = {"plan": ("plan", problem, "--max-nodes", 2), "plot": ("plot", plan_file),
            "calibrate": ("calibrate", "tare", "--sim", "--fast")}[command]
    one_line(crhil(*args, "-o", folder), "-o", "is a directory")
    assert folder.is_dir() and not any(folder.iterdir())


@pytest.mark.parametrize("target", ["/proc/x", "/proc/crhil/plan.mcap", "/sys/crhil.mcap"])
def test_output_where_no_file_can_be_made_is_refused(crhil, problem, target):
    one_line(crhil("plan", problem, "-o", target, "--max-nodes", 2), "-o", target)


def test_output_in_a_missing_folder_is_refused(crhil, problem, tmp_path):
    one_line(crhil("plan", problem, "-o", tmp_path / "nope" / "p.mcap", "--max-nodes", 2), "-o", "does not exist")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders; /proc covers it")
def test_output_in_a_read_only_folder_is_refused(crhil, problem, tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        one_line(crhil("plan", problem, "-o", folder / "p.mcap", "--max-nodes", 2), "-o", "cannot write")
    finally:
        folder.chmod(stat.S_IRWXU)


def test_output_that_is_a_fifo_is_refused(crhil, problem, tmp_path):
    fifo = tmp_path / "out.mcap"
    os.mkfifo(fifo)
    one_line(crhil("plan", problem, "-o", fifo, "--max-nodes", 2), "-o", "not a regular file")


def test_refused_output_runs_nothing(crhil, problem, tmp_path):
    # The planner would write the tree; nothing at all may appear.
    one_line(crhil("plan", problem, "-o", tmp_path, "--max-nodes", 2), "-o")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.toml"]


def test_plan_file_is_written_whole_and_leaves_no_temporary(crhil, problem, tmp_path):
    out = tmp_path / "p.mcap"
    code, _, err = crhil("plan", problem, "-o", out, "--max-nodes", 2)
    assert code in (0, 1), err
    assert out.read_bytes().startswith(b"\x89MCAP")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.mcap", "p.toml"]


def test_an_existing_output_is_refused_never_replaced(crhil, problem, tmp_path):
    out = tmp_path / "p.mcap"
    out.write_bytes(b"old contents")
    one_line(crhil("plan", problem, "-o", out, "--max-nodes", 2), "-o", "exists; crhil never replaces a file")
    assert out.read_bytes() == b"old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.mcap", "p.toml"]


def test_failed_plan_writes_nothing(crhil, tmp_path):
    # An unstable start: refused after the model is built, before anything is written.
    problem = _toml(tmp_path, "[start]\ntau = [3, 0, 0.08]\nlambda_guess = [50, -50, 20, 4000, -4000, 10000]\n"
                              "[goal]\ntau = [3, 0, 0.09]\n", "p.toml")
    out = tmp_path / "p.mcap"
    code, _, err = crhil("plan", problem, "-o", out, "--max-nodes", 2)
    assert code == 2, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.toml"]


def test_plot_writes_the_figure_atomically(crhil, plan_file, tmp_path):
    out = tmp_path / "fig.png"
    code, _, err = crhil("plot", plan_file, "-o", out, "--max-samples", 5)
    assert code == 0, err
    assert out.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png", "plan.mcap"]
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_calibrate_output_may_not_be_its_starting_calibration(crhil, tmp_path):
    from calibration.file import Calibration, write_calibration
    from crhil.model import RobotParameters

    cal = write_calibration(Calibration.nominal(RobotParameters()), tmp_path / "cal.toml")
    before = cal.read_text()
    one_line(crhil("calibrate", "tare", "--sim", "--fast", "--calibration", cal, "-o", cal), "-o", "is also an input")
    assert cal.read_text() == before


# ------------------------------------------------- numbers that were tracebacks


@pytest.mark.parametrize(("text", "key"), [
    ("[robot]\nbackbone_radius_m = 1e200\n", "robot.backbone_radius_m"),
    ("[robot]\nyoungs_modulus_pa = 1e300\n", "robot.youngs_modulus_pa"),
    ("[robot]\nmax_tension_n = 1e-30\n", "robot.max_tension_n"),
    (f"[robot]\ntendon_offset_m = {10**400}\n", "robot.tendon_offset_m"),
    ("[world]\ntip_wrench_world = [1e308, 0, 0, 0, 0, 0]\n", "world.tip_wrench_world[0]"),
    ('[[obstacle]]\nshape = "sphere"\ncenter_m = [1e200, 0, 0.06]\nradius_m = 0.008\nfield_radius_m = 0.025\n'
     "stiffness_n_per_m2 = 2e4\n", "obstacle[0].center_m[0]"),
    ('[[obstacle]]\nshape = "sphere"\ncenter_m = [0, 0, 0.06]\nradius_m = 0.008\nfield_radius_m = 1e100\n'
     "stiffness_n_per_m2 = 2e4\n", "obstacle[0].field_radius_m"),
    ("[planner]\nmax_nodes = 1000000000\n", "planner.max_nodes"),
    ("[planner]\nmax_nodes = 9223372036854775807\n", "planner.max_nodes"),
    ("[planner]\nchart_radius = 1e300\n", "planner.chart_radius"),
    ("schema_version = 2\n", "schema_version"),
    ('schema_version = "1"\n', "schema_version"),
    ("description = 7\n", "description"),
])
def test_out_of_range_problem_values_are_one_line(crhil, tmp_path, text, key):
    path = _toml(tmp_path, text)
    one_line(crhil("statics", path, *TAU), str(path), key)


def test_a_known_schema_version_and_a_description_are_accepted(crhil, tmp_path):
    path = _toml(tmp_path, 'schema_version = 1\ndescription = "free space"\n')
    code, out, err = crhil("statics", path, *TAU, "--json")
    assert code == 0, err
    assert json.loads(out)["converged"] is True


def test_too_many_obstacles_are_refused_before_compiling(crhil, tmp_path):
    sphere = ('[[obstacle]]\nshape = "sphere"\ncenter_m = [0.05, 0, 0.06]\nradius_m = 0.001\n'
              "field_radius_m = 0.002\nstiffness_n_per_m2 = 1.0\n")
    path = _toml(tmp_path, sphere * 200)
    one_line(crhil("statics", path, *TAU), str(path), "200 obstacles", "at most 16")


@pytest.mark.parametrize(("args", "flag"), [
    (("--max-nodes", "9223372036854775807"), "--max-nodes"),
    (("--max-nodes", "1000000000"), "--max-nodes"),
    (("--max-nodes", "1"), "--max-nodes"),
    (("--seed", "-1"), "--seed"),
    (("--seed", str(2**64)), "--seed"),
    (("--time-limit", "nan"), "--time-limit"),
    (("--time-limit", "-3"), "--time-limit"),
])
def test_plan_flags_out_of_range_are_one_line(crhil, problem, tmp_path, args, flag):
    one_line(crhil("plan", problem, "-o", tmp_path / "p.mcap", *args), f"argument {flag}")
    assert not (tmp_path / "p.mcap").exists()


@pytest.mark.parametrize("args", [
    ("planners", "--seeds", "0"), ("planners", "--seeds", "-3"), ("statics", "--samples", "0"),
    ("statics", "--seed", "-1"), ("loop", "--duration", "inf"), ("bus", "--bitrate", "-1"),
    ("bus", "--rate", "nan"),
])
def test_bench_flags_out_of_range_are_one_line(crhil, args):
    one_line(crhil("bench", *args, "--no-ompl"), "argument " + args[1])


def test_demo_seed_minus_one_is_one_line(crhil, tmp_path):
    one_line(crhil("demo", "--seed", "-1", "--out", tmp_path), "argument --seed")


@pytest.mark.parametrize(("text", "key"), [
    ("seed = -1", "rig.seed"),
    (f"seed = {2**64}", "rig.seed"),
    ("tick_rate_hz = 1e9", "rig.tick_rate_hz"),  # ran for minutes per simulated second
    (f"load_cell_noise_n = {10**400}", "rig.load_cell_noise_n"),  # OverflowError
    ("n_steps = 100000000", "rig.n_steps"),
])
def test_rig_values_out_of_range_are_one_line(crhil, plan_file, tmp_path, text, key):
    rig = _toml(tmp_path, f"[rig]\n{text}\n", "rig.toml")
    one_line(crhil("execute", plan_file, "--sim", "--fast", "--rig", rig, "--log", tmp_path / "run.mcap"),
             str(rig), key)
    assert not (tmp_path / "run.mcap").exists()


def test_calibration_with_a_huge_integer_is_one_line(crhil, plan_file, tmp_path):
    import re

    cal = tmp_path / "cal.toml"
    code, _, err = crhil("calibrate", "tare", "--sim", "--fast", "-o", cal)
    assert code == 0, err
    text, count = re.subn(r"(?m)^(offset_n = )\[[^\]]*\]", lambda m: m.group(1) + f"[{10**400}, 0.0, 0.0, 0.0]",
                          cal.read_text(), count=1)
    assert count == 1, cal.read_text()
    cal.write_text(text)
    one_line(crhil("execute", plan_file, "--sim", "--fast", "--calibration", cal, "--log", tmp_path / "run.mcap"),
             str(cal))
    assert not (tmp_path / "run.mcap").exists()


# ------------------------------------------------------ numbers on the command line


def test_statics_json_output_pastes_back_as_guess(crhil):
    tau = ("--tau", "-12", "0", "0.085")
    code, out, err = crhil("statics", PLANS / "scenario2.toml", *tau, "--json")
    assert code == 0, err
    first = json.loads(out)
    lam = first["lambda"]
    # The solution has components like -3.0e-17, which argparse took for options.
    assert any("e-" in repr(v) and v < 0 for v in lam), lam
    code, out, err = crhil("statics", PLANS / "scenario2.toml", *tau, "--guess", *map(repr, lam), "--json")
    assert code == 0, err
    again = json.loads(out)
    assert again["converged"] and again["iterations"] <= 1
    assert again["lambda"] == pytest.approx(lam, abs=1e-9)


def test_negative_numbers_in_exponent_notation_are_numbers(crhil):
    code, out, err = crhil("statics", PLANS / "scenario1.toml", "--tau", "3e0", "-0.0e-3", "8e-2",
                           "--guess", "-3.2e-22", "-3.4E-2", "-1e-30", "-1.3e+0", "-0e0", "-3.2", "--json")
    assert code == 0, err
    assert json.loads(out)["converged"] is True


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "NaN", "-Infinity", "1e999"])
def test_non_finite_guess_and_tau_are_refused(crhil, value):
    one_line(crhil("statics", PLANS / "scenario1.toml", *TAU, "--guess", value, 0, 0, 0, 0, 0), "--guess")
    one_line(crhil("statics", PLANS / "scenario1.toml", "--tau", value, 0, 0.08), "--tau")


def test_guess_out_of_range_is_refused(crhil):
    one_line(crhil("statics", PLANS / "scenario1.toml", *TAU, "--guess", "1e7", 0, 0, 0, 0, 0), "--guess", "1e+06")


def _strict(text: str):
    def refuse(token: str):
        raise AssertionError(f"non-JSON token {token} in {text}")

    return json.loads(text, parse_constant=refuse)


def test_json_output_is_strict_with_a_reason_for_each_null(crhil):
    # This guess diverges at once: the tip and the residual are NaN and Inf.
    code, out, err = crhil("statics", PLANS / "scenario1.toml", *TAU, "--guess", 1000, 1000, 0, 0, 0, 0, "--json")
    assert code == 0, err
    assert "NaN" not in out and "Infinity" not in out
    result = _strict(out)
    assert result["converged"] is False and result["status"] == "non_finite"
    assert result["tip_position_m"] == [None, None, None]
    assert result["residual_n"] is None
    assert result["non_finite"] == {"tip_position_m[0]": "nan", "tip_position_m[1]": "nan",
                                    "tip_position_m[2]": "nan", "residual_n": "inf"}


def test_strict_json_keeps_a_status_and_cleans_nested_values():
    import numpy as np

    from crhil.commands import strict_json

    text = strict_json({"status": "ok", "loop": {"p99": float("inf")}, "v": np.array([1.0, np.nan]),
                        "n": np.float64("-inf"), "k": 3})
    assert _strict(text) == {"status": "ok", "loop": {"p99": None}, "v": [1.0, None], "n": None, "k": 3,
                             "non_finite": {"loop.p99": "inf", "v[1]": "nan", "n": "-inf"}}
    assert _strict(strict_json({"a": 1.5})) == {"a": 1.5}


# ------------------------------------------------------------ unchecked or silent


def test_fifo_as_problem_file_is_refused_not_read(run_crhil, tmp_path):
    fifo = tmp_path / "p.toml"
    os.mkfifo(fifo)
    out = run_crhil("statics", fifo, *TAU, timeout=120)
    one_line((out.returncode, out.stdout, out.stderr), str(fifo), "not a regular file")


def test_fifo_as_plan_file_is_refused_not_read(run_crhil, tmp_path):
    fifo = tmp_path / "plan.mcap"
    os.mkfifo(fifo)
    for args in (("execute", fifo, "--sim", "--fast"), ("plot", fifo, "-o", tmp_path / "f.png")):
        out = run_crhil(*args, timeout=120)
        one_line((out.returncode, out.stdout, out.stderr), str(fifo), "not a regular file")


@pytest.mark.parametrize("bus", [("--bitrate", "-1"), ("--interface", "nonexistent"), ("--channel", "can0")])
def test_sim_refuses_bus_options_instead_of_ignoring_them(crhil, plan_file, tmp_path, bus):
    log = tmp_path / "run.mcap"
    one_line(crhil("execute", plan_file, "--sim", "--fast", *bus, "--log", log), bus[0], "--sim")
    assert not log.exists()
    one_line(crhil("calibrate", "tare", "--sim", "--fast", *bus, "-o", tmp_path / "cal.toml"), bus[0], "--sim")
    assert not (tmp_path / "cal.toml").exists()


# ------------------------------------------------------------ the path helper


def test_atomic_write_leaves_nothing_when_the_writer_fails(tmp_path):
    from crhil.io_paths import atomic_write

    out = tmp_path / "out.bin"
    with pytest.raises(RuntimeError), atomic_write(out, "-o") as fh:
        fh.write(b"half a fi")
        raise RuntimeError("crash mid-write")
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_never_replaces_a_file_or_follows_a_link_planted_meanwhile(tmp_path):
    from crhil.errors import ConfigError
    from crhil.io_paths import atomic_write

    target = tmp_path / "target"
    target.write_bytes(b"precious")
    for name, plant in (("file.bin", lambda p: p.write_bytes(b"old")), ("link.bin", lambda p: p.symlink_to(target)),
                        ("dangling.bin", lambda p: p.symlink_to(tmp_path / "nowhere"))):
        out = tmp_path / name
        with pytest.raises(ConfigError, match=r"^-o .*(exists|symbolic link)"), atomic_write(out, "-o") as fh:
            plant(out)  # after the checks, before the file is published
            fh.write(b"new")
    assert target.read_bytes() == b"precious" and (tmp_path / "file.bin").read_bytes() == b"old"
    assert not (tmp_path / "nowhere").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling.bin", "file.bin", "link.bin", "target"]


def test_atomic_write_error_names_the_flag(tmp_path):
    from crhil.errors import ConfigError
    from crhil.io_paths import atomic_write_text

    with pytest.raises(ConfigError, match=r"^-o .*nope.*cannot write"):
        atomic_write_text(tmp_path / "nope" / "x.toml", "a = 1\n", "-o")
