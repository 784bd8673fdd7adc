"""`crhil statics` through the console script, including bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import PLANS


def test_statics_json_reports_the_solution(run_crhil) -> None:
    out = run_crhil("statics", PLANS / "scenario1.toml", "--tau", 3, 0, 0.08,
                    "--guess", 0.0, 0.38, 0.0, 5.6, 0.0, -4.8, "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    for key in ("converged", "lambda", "tip_position_m", "stable", "iterations", "solve_time_s"):
        assert key in result
    assert result["converged"] and result["stable"]
    assert len(result["lambda"]) == 6 and len(result["tip_position_m"]) == 3
    assert result["tip_position_m"][0] == pytest.approx(0.0185, abs=5e-4)


def test_statics_text_output(run_crhil) -> None:
    out = run_crhil("statics", PLANS / "scenario2.toml", "--tau", -12, 0, 0.085)
    assert out.returncode == 0, out.stderr
    assert "converged" in out.stdout and "tip" in out.stdout


def test_non_convergence_is_reported_not_raised(run_crhil) -> None:
    out = run_crhil("statics", PLANS / "scenario1.toml", "--tau", 3, 0, 0.08,
                    "--guess", 50, -50, 20, 4000, -4000, 10000, "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["converged"] is False
    assert "Traceback" not in out.stderr


def _one_line_error(out, *needles: str) -> None:
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_tau_outside_limits_is_one_line(run_crhil) -> None:
    _one_line_error(run_crhil("statics", PLANS / "scenario1.toml", "--tau", 80, 0, 0.08), "tau1", "80")
    _one_line_error(run_crhil("statics", PLANS / "scenario1.toml", "--tau", 3, 0, 0.2), "length")


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ("[[obstacle]\nshape = 1", ["malformed TOML"]),
        ('[[obstacle]]\nshape = "sphere"\ncenter_m = [0,0,0.06]\nradius_m = 0.008\nfield_radius_m = 0.025\n'
         "stiffness_n_per_m2 = 2e4\nstifness = 3\n", ["obstacle[0].stifness", "not a known key"]),
        ('[robot]\nyoungs_modulus = 5e10\n', ["robot.youngs_modulus", "not a known key"]),
        ('[[obstacle]]\nshape = "capsule"\nstart_m = [0,0,0.05]\nend_m = [0,0,0.05]\nradius_m = 0.004\n'
         "field_radius_m = 0.01\nstiffness_n_per_m2 = 2e4\n", ["obstacle[0]", "zero length"]),
        ('[[obstacle]]\nshape = "sphere"\ncenter_m = [0,0,0.06]\nradius_m = 0.03\nfield_radius_m = 0.025\n'
         "stiffness_n_per_m2 = 2e4\n", ["obstacle[0].field_radius_m", "must exceed radius_m"]),
        ('[start]\ntau = [3, 0]\n', ["start.tau", "3 numbers"]),
    ],
)
def test_bad_problem_files_are_one_line_errors(tmp_path, run_crhil, text, needles) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = run_crhil("statics", path, "--tau", 3, 0, 0.08)
    _one_line_error(out, str(path), *needles)


def test_missing_file_is_one_line(tmp_path, run_crhil) -> None:
    _one_line_error(run_crhil("statics", tmp_path / "nope.toml", "--tau", 3, 0, 0.08), "no such file")


def test_bundled_problems_equal_the_plans_folder() -> None:
    from importlib import resources

    for name in ("scenario1", "scenario2"):
        bundled = resources.files("crhil.problems").joinpath(f"{name}.toml").read_text()
        assert bundled == (PLANS / f"{name}.toml").read_text()


def test_vm_fallback_warns_and_agrees(tmp_path, run_crhil) -> None:
    import os

    env = dict(os.environ, CRHIL_NO_COMPILE="1", CRHIL_CACHE_DIR=str(tmp_path))
    vm = run_crhil("statics", PLANS / "scenario1.toml", "--tau", 3, 0, 0.08, "--json", env=env)
    assert vm.returncode == 0, vm.stderr
    assert "CasADi VM" in vm.stderr
    compiled = run_crhil("statics", PLANS / "scenario1.toml", "--tau", 3, 0, 0.08, "--json")
    a, b = json.loads(vm.stdout), json.loads(compiled.stdout)
    assert a["compiled"] is False and b["compiled"] is True
    np.testing.assert_allclose(a["tip_position_m"], b["tip_position_m"], atol=1e-12)
