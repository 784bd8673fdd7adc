"""Bad files through the commands: the file and the key as the user wrote it, one line, exit 2.

A calibration's identified stiffness, an implausible load-cell offset, and
an empty problem file (which every command refuses, as ``crhil plan``
always did).
"""

from __future__ import annotations

import re
from dataclasses import replace

import pytest

from calibration import exact_calibration, write_calibration
from crhil.model import RobotParameters
from firmware_interface import RigParameters
from tests.conftest import PLANS

NOMINAL = RobotParameters()
RIG = RigParameters(robot=replace(NOMINAL, youngs_modulus_pa=40e9), load_cell_offset_n=(0.3, -0.25, 0.12, -0.4))


def _main(capsys, *args: object) -> tuple[int, str]:
    from crhil.cli import main

    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def _one_line(code: int, err: str, *needles: str) -> str:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("edit,needles", [
    (lambda t: t.replace("bending_stiffness_n_m2 = ", "bending_stiffness_n_m2 = -1.0 #", 1),
     ["stiffness.bending_stiffness_n_m2 must be positive, got -1.0"]),
    (lambda t: t.replace("offset_n = [0.3", "offset_n = [60.0", 1),
     ["tare.offset_n[0] = 60 N is not a plausible load-cell offset", "at most 7 N"]),
    (lambda t: re.sub(r"\ngain = \[[^,]+", "\ngain = [-1.0", t, count=1), ["gain.gain must be positive"]),
], ids=["stiffness", "offset", "gain"])
def test_a_calibration_value_names_the_file_and_the_key_written(tmp_path, capsys, edit, needles) -> None:
    cal = write_calibration(exact_calibration(RIG, NOMINAL), tmp_path / "cal.toml")
    text = cal.read_text()
    cal.write_text(edit(text))
    assert cal.read_text() != text
    code, err = _main(capsys, "execute", PLANS / "scenario2.mcap", "--sim", "--fast", "--calibration", cal,
                      "--log", tmp_path / "run.mcap")
    line = _one_line(code, err, str(cal), *needles)
    assert "youngs_modulus_pa" not in line
    assert not (tmp_path / "run.mcap").exists()


@pytest.mark.parametrize("command", [
    ["statics", "{empty}", "--tau", "0", "0", "0.08"],
    ["plan", "{empty}", "-o", "{tmp}/p.mcap"],
    ["execute", str(PLANS / "scenario2.mcap"), "--sim", "--fast", "--world", "{empty}", "--log", "{tmp}/r.mcap"],
    ["sim", "--interface", "virtual", "--channel", "empty-world", "--world", "{empty}", "--duration", "0.1"],
    ["calibrate", "tare", "--sim", "--fast", "--world", "{empty}", "-o", "{tmp}/cal.toml"],
    ["demo", "--problem", "{empty}", "--fast", "--out", "{tmp}/demo"],
], ids=lambda c: c[0])
def test_an_empty_problem_file_is_refused_by_every_command(tmp_path, capsys, command) -> None:
    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing yet\n\n")
    args = [a.format(empty=empty, tmp=tmp_path) for a in command]
    code, err = _main(capsys, *args)
    _one_line(code, err, str(empty), "the problem file is empty")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.toml"]
