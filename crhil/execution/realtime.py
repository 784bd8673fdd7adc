"""Host timing hygiene for a control loop on the wall clock.

``prepare_realtime`` (``realtime`` as a context manager) sets up the calling
thread, the control cycle's, and undoes it after:

- ``SCHED_FIFO`` at ``REALTIME_PRIORITY``, below the kernel's threaded
  interrupt handlers (50 on PREEMPT_RT), so the CAN interrupt still
  preempts the cycle. Threads started later inherit it, and the run's
  workers (the run log's writer, the supervisor) step one below
  (``worker_thread``): above every ordinary process (they hold the
  interpreter lock the cycle waits for), below the cycle.
- ``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault in the cycle. Only
  when the memory-lock limit cannot bite (``CAP_IPC_LOCK`` or an unlimited
  ``RLIMIT_MEMLOCK``): under a finite limit ``MCL_FUTURE`` would make a
  later allocation fail instead of a page fault.
- CPU affinity (``--cpu N``), optional.
- No deep CPU idle state: ``/dev/cpu_dma_latency`` held open with 0
  written (the kernel's PM QoS request, what cyclictest does), so a core
  that idles between cycles wakes in microseconds, not in the hundreds a
  halted virtual CPU (cpuidle ``haltpoll``) or a C-state takes. Closing
  the file, at the end, withdraws the request. It needs write access to
  the device (root, or a udev rule for the operator).
- The interpreter's switch interval, ``SWITCH_INTERVAL_S`` for the run:
  how long the cycle can wait for the interpreter lock that the run log's
  writer or the supervisor holds (Python's default, 5 ms, is 2.5 periods).
- The garbage collector: ``gc.freeze()`` at the start of every
  ``FixedRateLoop.run`` (after the model, the drives and the log are set
  up), so a full collection, which walks every object of the process,
  walks only what the run made since. Measured: a full collection after
  the model is loaded took 99 and 115 ms, and 0.004 ms once frozen.

Each one that is not permitted (no privilege, no Linux) becomes a one-line
notice and the run goes on. None of it is for a simulated clock: those runs
must not depend on the machine (and tests run them in parallel).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import resource
import struct
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from crhil.errors import ConfigError

REALTIME_PRIORITY = 20
"""SCHED_FIFO priority of the control cycle (1..99; threaded IRQs run at 50)."""
WORKER_PRIORITY = REALTIME_PRIORITY - 1
"""SCHED_FIFO priority of the run's worker threads (the run log's writer, the supervisor): above every
ordinary process, so none preempts them while they hold the interpreter lock the cycle needs, and
below the cycle, so a cycle that wakes preempts them on its core at once (at one priority, FIFO
threads do not preempt each other: on two cores a busy writer and a busy supervisor would hold the
cycle off until one of them blocked)."""

EMULATOR_PRIORITY = WORKER_PRIORITY - 1
"""SCHED_FIFO priority of the emulator process a real-time run spawns (``crhil execute --sim``).

The drives are another machine's: on this one they must not hold a core the
cycle wants. At the cycle's own priority (what the child inherits) two of
the emulator's threads, one in a compiled plant solve and one answering the
control channel, can hold both cores, and FIFO threads of one priority do
not preempt each other: the cycle waits until one blocks. One below the
workers, they still run before every ordinary process."""

SWITCH_INTERVAL_S = 1e-4
"""The interpreter's switch interval during a real-time run [s]."""
CPU_DMA_LATENCY_PATH = "/dev/cpu_dma_latency"
"""The PM QoS device: while a file holds 0 written to it, no CPU enters an idle state with any exit latency."""

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_CAP_IPC_LOCK = 14


@dataclass
class _Applied:
    """What ``prepare_realtime`` changed, to undo it."""

    scheduler: tuple[int, int] | None = None  # the previous (policy, priority)
    locked: bool = False
    affinity: set[int] | None = None
    gc_frozen: bool = False
    latency_fd: int | None = None  # holds the PM QoS request while open
    switch_interval_s: float | None = None  # the previous one
    notices: list[str] = field(default_factory=list)


_applied: _Applied | None = None


def allowed_cpus() -> set[int]:
    """The CPUs this process may run on."""
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return set(range(os.cpu_count() or 1))


def check_cpu(cpu: int | None, flag: str = "--cpu") -> None:
    """Refuse a CPU this process may not run on (one line naming ``flag``)."""
    if cpu is None:
        return
    cpus = allowed_cpus()
    if cpu not in cpus:
        raise ConfigError(f"{flag} {cpu}: not one of this process's CPUs ({_ranges(cpus)})")


def _ranges(cpus: set[int]) -> str:
    out, items = [], sorted(cpus)
    i = 0
    while i < len(items):
        j = i
        while j + 1 < len(items) and items[j + 1] == items[j] + 1:
            j += 1
        out.append(str(items[i]) if i == j else f"{items[i]}-{items[j]}")
        i = j + 1
    return ",".join(out)


def _libc() -> Any:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def _has_capability(bit: int) -> bool:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> bit & 1)
    except OSError:
        pass
    return False


def _lock_memory(applied: _Applied) -> None:
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and not _has_capability(_CAP_IPC_LOCK):
        applied.notices.append(
            f"memory not locked: RLIMIT_MEMLOCK is {soft // 1024} KiB (set memlock unlimited in "
            "limits.conf, or give the interpreter CAP_IPC_LOCK)")
        return
    libc = _libc()
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        applied.notices.append(f"memory not locked: mlockall failed: {os.strerror(err)}")
        return
    applied.locked = True


def _hold_off_idle_states(applied: _Applied) -> None:
    try:
        fd = os.open(CPU_DMA_LATENCY_PATH, os.O_WRONLY)
    except OSError as exc:
        applied.notices.append(
            f"CPU idle states not held off: {CPU_DMA_LATENCY_PATH}: {os.strerror(exc.errno or 0) or exc} "
            "(write access to it: root, or a udev rule for the operator)")
        return
    try:
        os.write(fd, struct.pack("i", 0))
    except OSError as exc:
        os.close(fd)
        applied.notices.append(f"CPU idle states not held off: writing {CPU_DMA_LATENCY_PATH} failed: "
                               f"{os.strerror(exc.errno or 0) or exc}")
        return
    applied.latency_fd = fd
    applied.notices.append("CPU idle states held off (PM QoS cpu_dma_latency 0 us)")


def _set_fifo(applied: _Applied) -> None:
    try:
        previous = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
    except AttributeError:
        applied.notices.append("real-time scheduling unavailable on this platform: SCHED_OTHER")
        return
    except OSError as exc:
        applied.notices.append(
            f"real-time scheduling not permitted ({os.strerror(exc.errno or 0) or exc}): the cycle runs "
            "SCHED_OTHER (limits.conf rtprio, or setcap cap_sys_nice+ep on the interpreter)")
        return
    applied.scheduler = previous


def prepare_realtime(cpu: int | None) -> list[str]:
    """Make the calling thread real-time where permitted; one-line notices for the rest.

    Parameters
    ----------
    cpu
        Pin the calling thread (and threads it starts later) to this CPU;
        None leaves the affinity alone. Checked with ``check_cpu``.

    Returns
    -------
    list[str]
        One line per setting: what was applied, or why not.
    """
    global _applied
    check_cpu(cpu)
    if _applied is not None:
        restore_realtime()
    applied = _Applied()
    _set_fifo(applied)
    if applied.scheduler is not None:
        applied.notices.append(f"real-time scheduling: SCHED_FIFO priority {REALTIME_PRIORITY}")
    _lock_memory(applied)
    if applied.locked:
        applied.notices.append("memory locked (mlockall)")
    if cpu is not None:
        try:
            previous = allowed_cpus()
            os.sched_setaffinity(0, {cpu})
            applied.affinity = previous
            applied.notices.append(f"pinned to CPU {cpu}")
        except OSError as exc:
            applied.notices.append(f"not pinned to CPU {cpu}: {exc.strerror or exc}")
    _hold_off_idle_states(applied)
    applied.switch_interval_s = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    _applied = applied
    return list(applied.notices)


def worker_thread() -> None:
    """Called first thing by a worker thread of a real-time run: ``WORKER_PRIORITY`` (it inherited the cycle's)."""
    applied = _applied
    if applied is None or applied.scheduler is None:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(WORKER_PRIORITY))
    except OSError:
        pass  # it keeps the cycle's priority: as before, only without the preemption


def emulator_priority() -> int | None:
    """``EMULATOR_PRIORITY`` while this run has real-time scheduling, else None (the child keeps what it inherits)."""
    applied = _applied
    return EMULATOR_PRIORITY if applied is not None and applied.scheduler is not None else None


def set_process_fifo_priority(priority: int) -> str:
    """Put every thread of this process (and those started later) at ``SCHED_FIFO`` ``priority``; a one-line notice.

    Every thread, not only the caller: numpy's BLAS pool started at import.
    """
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        threads = [0]
    try:
        for tid in threads:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            except ProcessLookupError:
                pass  # the thread ended meanwhile
    except (AttributeError, OSError) as exc:
        return f"not real-time scheduled (SCHED_FIFO {priority}): {getattr(exc, 'strerror', None) or exc}"
    return f"real-time scheduling: SCHED_FIFO priority {priority}"


def before_loop() -> None:
    """Called by ``FixedRateLoop.run`` before its first cycle: freeze the heap (real-time only)."""
    if _applied is not None:
        gc.freeze()
        _applied.gc_frozen = True


def restore_realtime() -> None:
    """Undo what ``prepare_realtime`` did (scheduler, memory lock, affinity, idle states, switch interval, frozen heap)."""
    global _applied
    applied, _applied = _applied, None
    if applied is None:
        return
    if applied.scheduler is not None:
        policy, priority = applied.scheduler
        try:
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        except OSError:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if applied.locked:
        _libc().munlockall()
    if applied.affinity is not None:
        try:
            os.sched_setaffinity(0, applied.affinity)
        except OSError:
            pass
    if applied.gc_frozen:
        gc.unfreeze()
    if applied.latency_fd is not None:
        os.close(applied.latency_fd)
    if applied.switch_interval_s is not None:
        sys.setswitchinterval(applied.switch_interval_s)


def active() -> bool:
    """Whether ``prepare_realtime`` is in effect."""
    return _applied is not None


@contextmanager
def realtime(cpu: int | None, *, enabled: bool = True) -> Iterator[list[str]]:
    """``prepare_realtime(cpu)`` while inside (when ``enabled``), undone after; yields the notices."""
    if not enabled:
        yield []
        return
    notices = prepare_realtime(cpu)
    try:
        yield notices
    finally:
        restore_realtime()
