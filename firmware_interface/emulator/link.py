"""The emulator's side of the bus: frames in and out, with the link's injected loss and delay.

Both directions lose each frame with probability ``drop_rate`` and hold the
rest for ``delay_ns`` before they are handled (received) or put on the bus
(sent). Frames due at the same time keep their order.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math

import can
import numpy as np

from crhil.errors import ConfigError

log = logging.getLogger(__name__)


class Link:
    """Loss, delay and frame counts between the drives and their bus (the caller owns the bus).

    Parameters
    ----------
    rng
        The emulator's generator (shared with the load cells, so a seed fixes the run).
        A frame sent with an ``rng`` of its own (the tip tracker's) draws its loss from that one.
    """

    def __init__(self, bus: can.BusABC, rng: np.random.Generator, *, drop_rate: float = 0.0,
                 delay_ns: int = 0) -> None:
        self.bus = bus
        self.drop_rate = drop_rate
        self.delay_ns = delay_ns
        self._rng = rng
        self._seq = itertools.count()
        self._rx_queue: list[tuple[int, int, can.Message]] = []
        self._tx_queue: list[tuple[int, int, can.Message]] = []
        self.frames_received = 0
        self.frames_sent = 0
        self.dropped_received = 0
        self.dropped_sent = 0

    def set_drop_rate(self, probability: float) -> None:
        if not 0.0 <= probability <= 1.0:
            raise ConfigError(f"drop rate must be in [0, 1], got {probability}")
        self.drop_rate = probability

    def set_delay(self, delay_s: float) -> None:
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ConfigError(f"delay must be a non-negative number of seconds, got {delay_s}")
        self.delay_ns = round(delay_s * 1e9)

    def _lost(self, rng: np.random.Generator | None = None) -> bool:
        return bool(self.drop_rate) and (rng or self._rng).random() < self.drop_rate

    def receive(self, t_ns: int) -> list[can.Message]:
        """Read everything waiting on the bus; the frames that are due at ``t_ns``, in order."""
        while True:
            try:
                frame = self.bus.recv(timeout=0.0)
            except can.CanError as exc:
                log.warning("emulator receive failed: %s", exc)
                break
            if frame is None:
                break
            self.frames_received += 1
            if self._lost():
                self.dropped_received += 1
                continue
            heapq.heappush(self._rx_queue, (t_ns + self.delay_ns, next(self._seq), frame))
        due = []
        while self._rx_queue and self._rx_queue[0][0] <= t_ns:
            due.append(heapq.heappop(self._rx_queue)[2])
        return due

    def send(self, frame: can.Message, now_ns: int, *, rng: np.random.Generator | None = None) -> None:
        """Queue a frame to go on the bus after the delay (unless it is lost; ``rng`` draws that, if given)."""
        if self._lost(rng):
            self.dropped_sent += 1
            return
        heapq.heappush(self._tx_queue, (now_ns + self.delay_ns, next(self._seq), frame))

    def flush(self, t_ns: int) -> None:
        """Put every frame due at ``t_ns`` on the bus."""
        while self._tx_queue and self._tx_queue[0][0] <= t_ns:
            frame = heapq.heappop(self._tx_queue)[2]
            try:
                self.bus.send(frame)
            except can.CanError as exc:
                log.warning("emulator send failed: %s", exc)
                continue
            self.frames_sent += 1
