"""Injected time: the wall clock on the rig, a simulated clock in tests.

Everything that waits or timestamps takes a ``Clock``. On a
``SimulatedClock`` nothing sleeps: ``sleep_until`` runs, in time order, the
periodic callbacks registered with ``every`` (an emulator's firmware tick,
say) up to the target time, then sets the time. One thread, deterministic.
Code that must act differently on simulated time (schedule its work with
``every`` instead of a thread, say) asks ``Clock.simulated``.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    """Monotonic time in integer nanoseconds."""

    @property
    def simulated(self) -> bool:
        """True when time moves only when told (a ``SimulatedClock``): no thread may wait on it."""
        ...

    def now_ns(self) -> int: ...

    def sleep_until(self, t_ns: int) -> None: ...


class WallClock:
    """``time.monotonic_ns`` with a sleep that wakes a little early and spins.

    ``time.sleep`` alone overshoots by up to a scheduler tick; the final
    ``spin_ns`` are busy-waited so deadlines land within tens of microseconds.
    """

    def __init__(self, *, spin_ns: int = 200_000) -> None:
        self._spin_ns = spin_ns

    @property
    def simulated(self) -> bool:
        return False

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, t_ns: int) -> None:
        remaining = t_ns - time.monotonic_ns()
        if remaining > self._spin_ns:
            time.sleep((remaining - self._spin_ns) * 1e-9)
        while time.monotonic_ns() < t_ns:
            pass


class SimulatedClock:
    """A clock that only moves when told to, running due callbacks on the way.

    Parameters
    ----------
    start_ns
        Initial time.
    """

    def __init__(self, start_ns: int = 0) -> None:
        self._now_ns = start_ns
        self._queue: list[tuple[int, int, int, Callable[[int], None]]] = []
        self._ids = itertools.count()
        self._cancelled: set[int] = set()

    @property
    def simulated(self) -> bool:
        return True

    def now_ns(self) -> int:
        return self._now_ns

    def every(self, period_ns: int, callback: Callable[[int], None], *, first_ns: int | None = None) -> int:
        """Call ``callback(t_ns)`` every ``period_ns`` from ``first_ns`` (default: now + period).

        Returns a handle for ``cancel``.
        """
        if period_ns <= 0:
            raise ValueError("period_ns must be positive")
        handle = next(self._ids)
        start = self._now_ns + period_ns if first_ns is None else first_ns
        heapq.heappush(self._queue, (start, handle, period_ns, callback))
        return handle

    def cancel(self, handle: int) -> None:
        self._cancelled.add(handle)

    def advance(self, dt_ns: int) -> None:
        self.sleep_until(self._now_ns + dt_ns)

    def sleep_until(self, t_ns: int) -> None:
        while self._queue and self._queue[0][0] <= t_ns:
            due, handle, period, callback = heapq.heappop(self._queue)
            if handle in self._cancelled:
                self._cancelled.discard(handle)
                continue
            self._now_ns = max(self._now_ns, due)
            heapq.heappush(self._queue, (due + period, handle, period, callback))
            callback(due)
        self._now_ns = max(self._now_ns, t_ns)
