"""A fixed-rate, deadline-based loop on an injected clock.

Cycle k is due at ``t0 + k * period``. The loop sleeps until the deadline,
runs the step, and counts an overrun when the step ends after the next
deadline; missed slots are skipped rather than run in a burst, so a stall
(Python pauses for tens of ms now and then) never makes the loop race to
catch up. Compute time is measured on the wall (``perf_counter_ns``) even on
a simulated clock, so ``--fast`` runs still report honest per-cycle costs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from crhil.clock import Clock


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
    lateness_us_p99
        How late steps started after their deadline (loop clock) [us].
    """

    cycles: int
    overruns: int
    skipped_slots: int
    compute_us_p50: float
    compute_us_p99: float
    compute_us_max: float
    lateness_us_p99: float

    @property
    def overrun_rate(self) -> float:
        return self.overruns / self.cycles if self.cycles else 0.0

    def as_dict(self) -> dict[str, float | int]:
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "overrun_rate": self.overrun_rate,
            "skipped_slots": self.skipped_slots,
            "cycle_us_p50": self.compute_us_p50,
            "cycle_us_p99": self.compute_us_p99,
            "cycle_us_max": self.compute_us_max,
            "lateness_us_p99": self.lateness_us_p99,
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
    """

    def __init__(
        self,
        clock: Clock,
        rate_hz: float,
        *,
        on_timing: Callable[[Tick, float, bool], None] | None = None,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be positive")
        self.clock = clock
        self.period_ns = int(round(1e9 / rate_hz))
        self._on_timing = on_timing
        self._compute_us: list[float] = []
        self._lateness_us: list[float] = []
        self.overruns = 0
        self.skipped_slots = 0

    def run(self, step: Callable[[Tick], bool], *, max_cycles: int | None = None) -> LoopStats:
        period = self.period_ns
        deadline = self.clock.now_ns()
        cycle = 0
        while max_cycles is None or cycle < max_cycles:
            self.clock.sleep_until(deadline)
            now = self.clock.now_ns()
            self._lateness_us.append((now - deadline) / 1e3)
            tick = Tick(cycle, deadline, now)
            w0 = time.perf_counter_ns()
            keep_going = step(tick)
            compute_us = (time.perf_counter_ns() - w0) / 1e3
            self._compute_us.append(compute_us)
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
        lat = np.array(self._lateness_us) if self._lateness_us else np.zeros(1)
        return LoopStats(
            cycles=len(self._compute_us),
            overruns=self.overruns,
            skipped_slots=self.skipped_slots,
            compute_us_p50=float(np.percentile(c, 50)),
            compute_us_p99=float(np.percentile(c, 99)),
            compute_us_max=float(c.max()),
            lateness_us_p99=float(np.percentile(lat, 99)),
        )
