"""Real-time hygiene: applied where permitted, a one-line notice where not, undone after.

The system calls are monkeypatched: tests run in parallel on a shared
machine and must not make themselves SCHED_FIFO or lock their memory.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import os
import resource
import struct
import sys

import pytest

from crhil.clock import SimulatedClock
from crhil.errors import ConfigError
from crhil.execution import realtime
from crhil.execution.loop import FixedRateLoop
from tests.conftest import PLANS


class _Libc:
    def __init__(self, result: int, err: int = 0) -> None:
        self.result, self.err = result, err
        self.calls: list[str] = []

    def mlockall(self, flags: int) -> int:
        self.calls.append(f"mlockall {flags}")
        ctypes.set_errno(self.err)
        return self.result

    def munlockall(self) -> int:
        self.calls.append("munlockall")
        return 0


@pytest.fixture()
def system(monkeypatch, tmp_path):
    """Records every scheduler, affinity and memory-lock call instead of making it.

    The PM QoS device is a plain file here (``state["qos"]``): what a run wrote to it.
    """
    calls: list[tuple] = []
    state = {"policy": os.SCHED_OTHER, "cpus": {0, 1}}

    def setscheduler(pid, policy, param):
        calls.append(("sched", policy, param.sched_priority))
        state["policy"] = policy

    monkeypatch.setattr(os, "sched_setscheduler", setscheduler)
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: state["policy"])
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(0))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(state["cpus"]))

    def setaffinity(pid, cpus):
        calls.append(("affinity", set(cpus)))
        state["cpus"] = set(cpus)

    monkeypatch.setattr(os, "sched_setaffinity", setaffinity)
    monkeypatch.setattr(resource, "getrlimit", lambda which: (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    libc = _Libc(0)
    monkeypatch.setattr(realtime, "_libc", lambda: libc)
    state["qos"] = tmp_path / "cpu_dma_latency"
    state["qos"].write_bytes(b"")
    monkeypatch.setattr(realtime, "CPU_DMA_LATENCY_PATH", str(state["qos"]))
    yield calls, libc, state
    realtime.restore_realtime()


def test_where_permitted_the_cycle_is_fifo_locked_and_pinned_and_all_is_undone(system) -> None:
    calls, libc, state = system
    switch = sys.getswitchinterval()
    open_fds = set(os.listdir("/proc/self/fd"))
    notices = realtime.prepare_realtime(1)
    assert notices == [f"real-time scheduling: SCHED_FIFO priority {realtime.REALTIME_PRIORITY}",
                       "memory locked (mlockall)", "pinned to CPU 1",
                       "CPU idle states held off (PM QoS cpu_dma_latency 0 us)"]
    # The PM QoS request (0 us, a native int) is held while the run goes on.
    assert state["qos"].read_bytes() == struct.pack("i", 0)
    assert len(set(os.listdir("/proc/self/fd")) - open_fds) == 1
    assert sys.getswitchinterval() == pytest.approx(realtime.SWITCH_INTERVAL_S)
    assert calls == [("sched", os.SCHED_FIFO, realtime.REALTIME_PRIORITY), ("affinity", {1})]
    assert libc.calls == ["mlockall 3"]  # MCL_CURRENT | MCL_FUTURE
    # The loop freezes the heap before its first cycle.
    FixedRateLoop(SimulatedClock(), 100.0).run(lambda tick: tick.cycle < 2)
    assert gc.get_freeze_count() > 0
    realtime.restore_realtime()
    assert calls[-2:] == [("sched", os.SCHED_OTHER, 0), ("affinity", {0, 1})]
    assert libc.calls[-1] == "munlockall" and state["policy"] == os.SCHED_OTHER
    assert gc.get_freeze_count() == 0 and not realtime.active()
    # The request is withdrawn (its file closed), the switch interval back.
    assert set(os.listdir("/proc/self/fd")) == open_fds
    assert sys.getswitchinterval() == pytest.approx(switch)


def test_where_not_permitted_each_setting_is_one_line_and_the_run_goes_on(system, monkeypatch) -> None:
    calls, libc, _ = system

    def refused(pid, policy, param):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    libc.result, libc.err = -1, errno.EPERM
    monkeypatch.setattr(realtime, "CPU_DMA_LATENCY_PATH", str(system[2]["qos"].parent / "absent" / "qos"))
    notices = realtime.prepare_realtime(None)
    assert len(notices) == 3 and all("\n" not in n for n in notices)
    assert notices[0].startswith("real-time scheduling not permitted (Operation not permitted)")
    assert "cap_sys_nice" in notices[0]
    assert notices[1] == "memory not locked: mlockall failed: Operation not permitted"
    assert notices[2].startswith("CPU idle states not held off: ") and "udev" in notices[2]
    assert realtime.active()
    realtime.restore_realtime()  # nothing to undo but the frozen heap
    assert "munlockall" not in libc.calls and not realtime.active()


def test_under_a_finite_memlock_limit_memory_is_not_locked(system, monkeypatch) -> None:
    _, libc, _ = system
    monkeypatch.setattr(resource, "getrlimit", lambda which: (8 << 20, 8 << 20))
    monkeypatch.setattr(realtime, "_has_capability", lambda bit: False)
    notices = realtime.prepare_realtime(None)
    assert "memory not locked: RLIMIT_MEMLOCK is 8192 KiB" in notices[1] and libc.calls == []
    # With CAP_IPC_LOCK the limit does not apply.
    monkeypatch.setattr(realtime, "_has_capability", lambda bit: bit == 14)
    assert "memory locked (mlockall)" in realtime.prepare_realtime(None)


def test_a_cpu_outside_the_process_mask_is_refused(system) -> None:
    with pytest.raises(ConfigError, match=r"^--cpu 7: not one of this process's CPUs \(0-1\)$"):
        realtime.prepare_realtime(7)
    with pytest.raises(ConfigError, match="--cpu -1"):
        realtime.check_cpu(-1)
    assert not realtime.active()


def test_off_the_real_clock_nothing_is_touched(system) -> None:
    calls, libc, _ = system
    with realtime.realtime(0, enabled=False) as notices:
        FixedRateLoop(SimulatedClock(), 100.0).run(lambda tick: tick.cycle < 2)
    assert notices == [] and calls == [] and libc.calls == [] and gc.get_freeze_count() == 0


@pytest.mark.parametrize("args, message", [
    (["--sim", "--cpu", "4096"], "crhil: error: --cpu 4096: not one of this process's CPUs"),
    (["--sim", "--fast", "--cpu", "0"], "crhil: error: --cpu needs the real clock: not with --fast"),
])
def test_execute_refuses_a_bad_cpu_in_one_line(capsys, tmp_path, args, message) -> None:
    from crhil.cli import main

    code = main(["execute", str(PLANS / "scenario2.mcap"), *args, "--log", str(tmp_path / "run.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(message)
    assert not (tmp_path / "run.mcap").exists()


def test_a_session_on_the_real_clock_applies_the_settings_and_undoes_them(system, capsys, tmp_path) -> None:
    from crhil.execution.executor import StopRequest
    from crhil.execution.plan_view import ExecutionPlan
    from crhil.execution.session import SessionOptions, run_session
    from crhil.model import RobotParameters

    calls, libc, state = system
    stop = StopRequest()
    stop.request()  # before anything is enabled: the run ends at once, nothing moves
    plan_path = PLANS / "scenario2.mcap"
    summary, _ = run_session(ExecutionPlan.from_plan_file(plan_path), RobotParameters(),
                             SessionOptions(sim=True, cpu=1, log_path=tmp_path / "run.mcap", estimator=False),
                             plan_path=plan_path, stop_event=stop)
    assert summary.reason.value == "interrupted"
    err = capsys.readouterr().err.splitlines()
    assert "crhil: pinned to CPU 1" in err and "crhil: memory locked (mlockall)" in err
    assert calls[0] == ("sched", os.SCHED_FIFO, realtime.REALTIME_PRIORITY) and ("affinity", {1}) in calls
    # The run log's writer stepped below the cycle.
    assert ("sched", os.SCHED_FIFO, realtime.WORKER_PRIORITY) in calls
    # Undone when the session ends.
    assert state["policy"] == os.SCHED_OTHER and state["cpus"] == {0, 1} and libc.calls[-1] == "munlockall"
    assert not realtime.active()


def test_the_runs_worker_threads_step_one_priority_below_the_cycle(system) -> None:
    import threading

    calls, _, _ = system
    realtime.worker_thread()  # not a real-time run: nothing
    assert calls == []
    realtime.prepare_realtime(None)
    worker = threading.Thread(target=realtime.worker_thread)
    worker.start()
    worker.join()
    assert calls[-1] == ("sched", os.SCHED_FIFO, realtime.WORKER_PRIORITY)
    assert realtime.WORKER_PRIORITY < realtime.REALTIME_PRIORITY


def test_the_log_writer_runs_its_thread_setup_on_its_thread(system, tmp_path) -> None:
    from crhil.records.run_log import RunLogWriter

    calls, _, _ = system
    realtime.prepare_realtime(None)
    with RunLogWriter(tmp_path / "run.mcap", metadata={}, version="test",
                      thread_setup=realtime.worker_thread) as log:
        log.sync()
    assert ("sched", os.SCHED_FIFO, realtime.WORKER_PRIORITY) in calls
