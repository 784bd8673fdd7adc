"""The optional tip tracker and its lab-written bridge: ``TipPosition`` readings on the drives' bus.

Every ``1 / rate_hz`` on the firmware tick it reads the plant's true tip
position, adds the registration's constant offset and white Gaussian noise,
and sends one frame (``NOT_VISIBLE`` when the tip is outside the tracker's
volume). Its noise and its frame-loss draws come from generators of its
own, seeded from the rig's seed: adding a tracker leaves the load cells'
and the link's random streams, and so the drives' frames, unchanged.
"""

from __future__ import annotations

import can
import numpy as np

from firmware_interface.protocol import TIP_POSITION_MESSAGE, Codec, TrackerStatus
from firmware_interface.rig import TipTrackerRig

# Mixed into the rig's seed for the tracker's streams (its frame id: a label, not a physical number).
TRACKER_STREAM = 0x190


class TipTracker:
    """One tracker: when a reading is due, and the frame that carries it.

    Parameters
    ----------
    rig
        The tracker's rate, noise, registration offset and visible volume.
    codec
        The protocol (its ``TipPosition`` layout and range).
    seed
        The rig's seed; the tracker's streams are ``[seed, TRACKER_STREAM]``
        (noise) and ``[seed, TRACKER_STREAM, 1]`` (frame loss).
    now_ns
        Power-up time: the first reading is due then.
    """

    def __init__(self, rig: TipTrackerRig, codec: Codec, seed: int, now_ns: int) -> None:
        self.rig = rig
        self.counter = 0
        self.noise_rng = np.random.default_rng([seed, TRACKER_STREAM])
        self.loss_rng = np.random.default_rng([seed, TRACKER_STREAM, 1])
        """The link's loss draws for this tracker's frames (not the drives' generator)."""
        self._layout = codec.layout(TIP_POSITION_MESSAGE)
        self._low_m, self._high_m = codec.signal_range(TIP_POSITION_MESSAGE, "X")
        self._offset_m = np.asarray(rig.registration_offset_m, dtype=float)
        self._period_ns = round(1e9 / rig.rate_hz)
        self._next_ns = now_ns

    def due(self, t_ns: int) -> bool:
        """Whether a reading is due at tick ``t_ns`` (then the next one is scheduled)."""
        if t_ns < self._next_ns:
            return False
        # From the schedule, not from the tick: the mean rate is ``rate_hz`` even when the period is no
        # whole number of ticks.
        self._next_ns = max(self._next_ns + self._period_ns, t_ns + 1)
        return True

    def reading(self, tip_position_m: np.ndarray) -> can.Message:
        """The ``TipPosition`` frame for the true tip (3,) [m]; advances the counter.

        The noise is drawn whether or not the tip is visible, so the
        readings that follow a ``NOT_VISIBLE`` one do not depend on it.
        """
        true_m = np.asarray(tip_position_m, dtype=float)
        noise_m = self.noise_rng.normal(0.0, 1.0, 3) * self.rig.noise_std_m
        radius = self.rig.visible_radius_m
        visible = bool(np.all(np.isfinite(true_m))) and (radius is None or float(np.linalg.norm(true_m)) <= radius)
        if visible:
            # Saturated to what the frame carries, as a bridge would.
            x, y, z = (min(max(v, self._low_m), self._high_m) for v in (true_m + self._offset_m + noise_m).tolist())
            status = TrackerStatus.OK
        else:
            x = y = z = 0.0  # meaningless under NOT_VISIBLE
            status = TrackerStatus.NOT_VISIBLE
        data = self._layout.pack(x, y, z, int(status), self.counter)
        self.counter = (self.counter + 1) % 16
        return can.Message(arbitration_id=self._layout.frame_id, is_extended_id=False, data=data)
