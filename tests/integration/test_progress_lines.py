"""Progress lines of `crhil plan` and `crhil bench planners`: on a TTY only, never with --json."""

from __future__ import annotations

import os
import pty
import re
import subprocess

import pytest

from tests.conftest import PLANS, _crhil_command


def _run(args: list[str], *, tty: bool) -> tuple[int, str, str]:
    """Run crhil with stderr on a pseudo-terminal (``tty``) or a pipe; (exit code, stdout, stderr)."""
    if not tty:
        p = subprocess.run([*_crhil_command(), *args], capture_output=True, text=True, timeout=900)
        return p.returncode, p.stdout, p.stderr
    master, slave = pty.openpty()
    proc = subprocess.Popen([*_crhil_command(), *args], stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    out = proc.stdout.read().decode()
    proc.wait(timeout=900)
    return proc.returncode, out, b"".join(chunks).decode(errors="replace")


LINE = re.compile(r"\ratlas-birrt-star: (\d+) nodes, (\d+) charts, (no path yet|best [\d.]+ mm), ([\d.]+) s")


def test_plan_shows_a_progress_line_on_a_tty(tmp_path) -> None:
    code, _, err = _run(["plan", str(PLANS / "scenario2.toml"), "-o", str(tmp_path / "p.mcap"),
                         "--max-nodes", "150"], tty=True)
    assert code == 0, err
    lines = LINE.findall(err)
    # One at the start, one every 0.2 s, and the last where planning ended
    # (however fast the machine plans): the whole 150 nodes and the path.
    assert len(lines) >= 2, err
    nodes = [int(n) for n, *_ in lines]
    assert nodes == sorted(nodes) and nodes[-1] == 150
    assert lines[-1][2].startswith("best ")
    assert all(int(c) >= 1 for _, c, _, _ in lines)
    elapsed = [float(t) for *_, t in lines]
    assert elapsed == sorted(elapsed)


@pytest.mark.parametrize("args, tty", [(["--json"], True), ([], False)])
def test_plan_is_silent_with_json_or_off_a_tty(tmp_path, args, tty) -> None:
    code, out, err = _run(["plan", str(PLANS / "scenario2.toml"), "-o", str(tmp_path / "p.mcap"),
                           "--max-nodes", "150", *args], tty=tty)
    assert code == 0, err
    assert "nodes," not in err and "\r" not in err


def test_bench_planners_shows_one_line_per_row_on_a_tty() -> None:
    args = ["bench", "planners", "--seeds", "1", "--no-ompl", "--problems", "scenario2",
            "--planners", "atlas-birrt-star,atlas-rrt-star"]
    code, out, err = _run(args, tty=True)
    assert code == 0, err
    rows = re.findall(r"\r(scenario2) ([a-z-]+) ([a-z]+) ([a-z]+): (\d)/1 paths", err)
    # The suite (energy, ours), then Table I (rank: the paper's settings, ours) -- each run once.
    assert [r[:4] for r in rows] == [
        ("scenario2", "atlas-birrt-star", "energy", "ours"), ("scenario2", "atlas-rrt-star", "energy", "ours"),
        ("scenario2", "atlas-rrt-star", "rank", "paper"), ("scenario2", "atlas-rrt-star", "rank", "ours"),
        ("scenario2", "atlas-birrt-star", "rank", "paper"), ("scenario2", "atlas-birrt-star", "rank", "ours")]
    assert re.search(r"\rscenario2 atlas-rrt-star rank ours seed 1/1: \d+ nodes", err)
    code, out, err = _run([*args, "--json"], tty=True)
    assert code == 0 and "\r" not in err
