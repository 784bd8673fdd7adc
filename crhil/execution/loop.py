"""A fixed-rate, deadline-based loop on an injected clock.

Cycle k is due at ``t0 + k * period``. The loop sleeps until the deadline,
runs the step, and counts an overrun when the step ends after the next
deadline; missed slots are skipped rather than run in a burst, so a stall
(Python pauses for tens of ms now and then) never makes the loop race to
catch up. Compute time is measured on the wall (``perf_counter_ns``) even on
a simulated clock, so ``--fast`` runs still report honest per-cycle costs;
beside it, with ``cpu_time`` (the executor asks for it on a simulated
clock), the thread's CPU time (``thread_time_ns``): the cycle's own work,
without the time the scheduler gave other processes or other threads held
the interpreter lock (on a shared machine the wall figure's tail is mostly
those; a real-time run at ``SCHED_FIFO`` is not preempted by them, and
the two system calls, 5 us each on a virtual machine, are not worth it
there). Work that is not the cycle's - recording a simulation's ground
truth, say - goes in ``after``: it runs before the next deadline (an
overrun still counts it) but outside the measured compute.

The period is what a drive sees: the time from one step's start to the
next's, on the loop's clock. Its jitter (how far it strays from the nominal
period) and its worst value include the slots an overrun skipped; the gap
between two ``run`` calls (one phase to the next) is not a period.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from crhil.clock import Clock
from crhil.execution import realtime


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Timing of a finished loop.

    Attributes
    ----------
    cycles
        Steps run.
    overruns
        Steps that ended after the next deadline (on the loop's clock).
    skipped_slots
        Deadlines dropped after overruns.
    compute_us_p50, compute_us_p99, compute_us_max
        Wall time per step [us].
    compute_cpu_us_p50, compute_cpu_us_p99
        The step's thread CPU time [us]: its own work, without preemption or
        waits for the interpreter lock (None: not measured).
    lateness_us_p99
        How late steps started after their deadline (loop clock) [us].
    period_jitter_us_p99
        99th percentile of |start-to-start period - nominal period| (loop clock) [us].
    worst_period_us
        Longest start-to-start period (loop clock) [us]; 0 with fewer than two steps.
    rate_hz
        The nominal control rate [Hz].
    """

    cycles: int
    overruns: int
    skipped_slots: int
    compute_us_p50: float
    compute_us_p99: float
    compute_us_max: float
    lateness_us_p99: float
    period_jitter_us_p99: float = 0.0
    worst_period_us: float = 0.0
    rate_hz: float = 0.0
    compute_cpu_us_p50: float | None = None
    compute_cpu_us_p99: float | None = None

    @property
    def overrun_rate(self) -> float:
        return self.overruns / self.cycles if self.cycles else 0.0

    def as_dict(self) -> dict[str, float | int | None]:
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "overrun_rate": self.overrun_rate,
            "skipped_slots": self.skipped_slots,
            "cycle_us_p50": self.compute_us_p50,
            "cycle_us_p99": self.compute_us_p99,
            "cycle_us_max": self.compute_us_max,
            "cycle_cpu_us_p50": self.compute_cpu_us_p50,
            "cycle_cpu_us_p99": self.compute_cpu_us_p99,
            "lateness_us_p99": self.lateness_us_p99,
            "period_jitter_us_p99": self.period_jitter_us_p99,
            "worst_period_us": self.worst_period_us,
            "control_rate_hz": self.rate_hz,
        }


@dataclass(frozen=True, slots=True)
class Tick:
    """What a step learns about its cycle."""

    cycle: int
    deadline_ns: int
    now_ns: int


class FixedRateLoop:
    """Runs ``step(tick) -> bool`` at ``rate_hz`` until it returns False.

    Parameters
    ----------
    clock
        Time source (wall clock on the rig, simulated in tests).
    rate_hz
        Control rate.
    on_timing
        Optional callback ``(tick, compute_us, overrun)`` after every step.
    cpu_time
        Also measure each step's thread CPU time.
    """

    def __init__(
        self,
        clock: Clock,
        rate_hz: float,
        *,
        on_timing: Callable[[Tick, float, bool], None] | None = None,
        cpu_time: bool = False,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be positive")
        self.clock = clock
        self.rate_hz = float(rate_hz)
        self.period_ns = int(round(1e9 / rate_hz))
        self._on_timing = on_timing
        self._cpu_time = cpu_time
        self._compute_us: list[float] = []
        self._compute_cpu_us: list[float] = []
        self._lateness_us: list[float] = []
        self._periods_ns: list[int] = []
        self.overruns = 0
        self.skipped_slots = 0

    def run(self, step: Callable[[Tick], bool], *, max_cycles: int | None = None,
            after: Callable[[Tick], None] | None = None) -> LoopStats:
        """Run ``step`` once per period until it returns False (or ``max_cycles``).

        ``after(tick)``, if given, runs after each step, outside its measured
        compute but before the overrun check (on the wall clock it still
        delays the next cycle).
        """
        period = self.period_ns
        cpu_us = self._compute_cpu_us
        thread_time_ns = time.thread_time_ns if self._cpu_time else None
        realtime.before_loop()
        deadline = self.clock.now_ns()
        cycle = 0
        last_start: int | None = None
        while max_cycles is None or cycle < max_cycles:
            self.clock.sleep_until(deadline)
            now = self.clock.now_ns()
            self._lateness_us.append((now - deadline) / 1e3)
            if last_start is not None:
                self._periods_ns.append(now - last_start)
            last_start = now
            tick = Tick(cycle, deadline, now)
            c0 = thread_time_ns() if thread_time_ns is not None else 0
            w0 = time.perf_counter_ns()
            keep_going = step(tick)
            compute_us = (time.perf_counter_ns() - w0) / 1e3
            if thread_time_ns is not None:
                cpu_us.append((thread_time_ns() - c0) / 1e3)
            self._compute_us.append(compute_us)
            if after is not None:
                after(tick)
            cycle += 1
            end = self.clock.now_ns()
            next_deadline = deadline + period
            overrun = end > next_deadline
            if overrun:
                self.overruns += 1
                missed = (end - next_deadline) // period + 1
                self.skipped_slots += int(missed)
                next_deadline += int(missed) * period
            if self._on_timing is not None:
                self._on_timing(tick, compute_us, overrun)
            if not keep_going:
                break
            deadline = next_deadline
        return self.stats()

    def stats(self) -> LoopStats:
        c = np.array(self._compute_us) if self._compute_us else np.zeros(1)
        cpu = np.array(self._compute_cpu_us) if self._compute_cpu_us else None
        lat = np.array(self._lateness_us) if self._lateness_us else np.zeros(1)
        periods = np.array(self._periods_ns, dtype=np.int64) if self._periods_ns else np.array([self.period_ns])
        jitter_us = np.abs(periods - self.period_ns) / 1e3
        return LoopStats(
            cycles=len(self._compute_us),
            overruns=self.overruns,
            skipped_slots=self.skipped_slots,
            compute_us_p50=float(np.percentile(c, 50)),
            compute_us_p99=float(np.percentile(c, 99)),
            compute_us_max=float(c.max()),
            lateness_us_p99=float(np.percentile(lat, 99)),
            period_jitter_us_p99=float(np.percentile(jitter_us, 99)),
            worst_period_us=float(periods.max()) / 1e3 if self._periods_ns else 0.0,
            rate_hz=self.rate_hz,
            compute_cpu_us_p50=float(np.percentile(cpu, 50)) if cpu is not None else None,
            compute_cpu_us_p99=float(np.percentile(cpu, 99)) if cpu is not None else None,
        )
