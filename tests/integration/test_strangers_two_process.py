"""Another local process against a real-time ``crhil execute --sim`` (the emulator in its own process).

What a hostile neighbour on the same machine can find: the emulator's
multicast group on its command line, its control port in
``/proc/net/tcp``. Through the control channel it gets nothing (every
request needs the token the host handed its child through stdin); its
forged setpoints on the bus stop the run (exit 3, ``foreign_frame``). A
host killed with SIGKILL leaves no emulator and no temporary folder.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

from crhil.records.run_log import read_run_log
from firmware_interface.bus import open_bus
from firmware_interface.protocol import Codec
from tests.conftest import PLANS, _crhil_command, signal_while_executing
from tests.integration.test_safe_end import assert_safe_end

SCENARIO2 = PLANS / "scenario2.mcap"


def children(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def cmdline(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")


def listening_ports(pid: int) -> list[int]:
    """Loopback TCP ports ``pid`` listens on, as any local process can find them."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        parts = line.split()
        if parts[3] == "0A" and parts[9] in inodes:
            ports.append(int(parts[1].split(":")[1], 16))
    return ports


def ask(port: int, request: dict) -> dict:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as conn, conn.makefile("rwb") as stream:
        stream.write(json.dumps(request).encode() + b"\n")
        stream.flush()
        line = stream.readline()
    return json.loads(line) if line else {"ok": False, "error": "closed"}


def _emulator_of(proc: subprocess.Popen) -> int:
    for _ in range(100):
        kids = [k for k in children(proc.pid) if "sim" in cmdline(k)]
        if kids:
            return kids[0]
        time.sleep(0.05)
    raise AssertionError("no emulator process")


def test_a_neighbour_gets_nothing_from_the_control_channel_and_its_forged_frames_stop_the_run(tmp_path) -> None:
    log_path = tmp_path / "run.mcap"
    proc = subprocess.Popen([*_crhil_command(), "execute", str(SCENARIO2), "--sim", "--log", str(log_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    answers = []
    try:
        seen = []
        assert proc.stderr is not None
        for line in proc.stderr:
            seen.append(line)
            if line.lstrip().startswith("execute ["):
                break
        emulator = _emulator_of(proc)
        argv = cmdline(emulator)
        # Nothing of the rig or the token on the command line, and no file for them.
        assert "--setup-stdin" in argv and not any("crhil-sim-" in a for a in argv)
        channel = argv[argv.index("--channel") + 1]
        (port,) = listening_ports(emulator)
        for request in ({"op": "silence", "args": ["tendon0"]}, {"op": "stop", "args": []},
                        {"op": "set_delay", "args": [5.0], "token": "0" * 64},
                        {"op": "hang_reference_mass", "args": [0, 3.0], "token": ""},
                        {"op": "truth", "args": []}):
            answers.append(ask(port, request))
        bus = open_bus("udp_multicast", channel)
        try:
            forged = Codec().encode("TensionSetpoint", {"Tension0": 60.0, "Tension1": 0.0, "Tension2": 0.0,
                                                         "Tension3": 0.0, "Counter": 0})
            for _ in range(300):
                bus.send(forged)
                time.sleep(0.001)
        finally:
            bus.shutdown()
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert all(a == {"ok": False, "error": "unauthorized"} for a in answers), answers
    assert proc.returncode == 3, err
    assert "foreign_frame" in err.strip().splitlines()[-1]
    log = read_run_log(log_path)
    assert_safe_end(log, 3)
    s = log.payloads("/events")[-1]["summary"]
    assert s["reason"] == "foreign_frame" and "0x100 (TensionSetpoint)" in s["message"], s["message"]
    kinds = [e["kind"] for e in log.payloads("/events")]
    assert "foreign_frame" in kinds and "silence" not in str(s.get("faults_injected"))


def test_a_killed_host_takes_its_emulator_down_and_leaves_no_folder(tmp_path) -> None:
    proc = subprocess.Popen([*_crhil_command(), "execute", str(SCENARIO2), "--sim", "--log",
                             str(tmp_path / "run.mcap")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        signal_while_executing(proc, signal.SIGCONT)  # harmless: only to wait for motion
        emulator = _emulator_of(proc)
        argv = cmdline(emulator)
        # Any file handed to the emulator by name (a setup in a temporary folder) must be gone after the kill.
        handed = [Path(a) for a in argv if a.startswith("/") and "crhil-sim-" in a]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        for _ in range(200):
            if not Path(f"/proc/{emulator}").exists() or "Z" in Path(f"/proc/{emulator}/stat").read_text().split()[2]:
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the emulator outlived its host by 10 s")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not [p for p in handed if p.parent.exists()], handed
    assert "--setup-stdin" in argv
