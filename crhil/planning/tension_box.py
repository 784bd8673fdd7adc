"""Where the atlas planners may send the tensions: a box inside the robot's actuation limits.

Three kinds (``PlannerConfig.tension_box``):

- ``"grow"`` (the default): the box starts as the tensions the start and
  the goals span, and a face moves out to a target the tree aimed beyond
  it and could not reach: an extension whose target the face cut and that
  then failed (or landed on a node the tree already had) widens the box to
  include the target it was aiming at, cut to the robot's limits. So the
  box ends where the robot's limits end, and grows only where the tree is
  stuck against it. Paths between contact branches at one tau stay close
  to it and are found before it grows much; a path that needs an excursion
  (tens of newtons of out-of-plane tension round a bar's end) gets it from
  the extensions that fail without it.
- ``"limits"``: the robot's whole tension range (the paper's).
- ``"margin"``: the ends' span widened by ``tension_margin_n`` on each side,
  fixed (a user's explicit choice for a problem whose answer is known to
  lie near its ends).

The length always keeps the robot's whole range: the length range is
small (25-100 mm), and retracting is how many paths get past a solid.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from crhil.model import RobotParameters

TENSION_BOXES = ("grow", "limits", "margin")


class TensionBox:
    """The box ``lo``, ``hi`` (3,) [N, N, m] the steering clips to, and how it grows.

    Parameters
    ----------
    robot
        The actuation limits (the box never leaves them).
    kind
        One of ``TENSION_BOXES``.
    ends
        (k, 3) [N, N, m] the start's and goals' tau.
    margin_n
        ``"margin"``'s widening [N].
    """

    def __init__(self, robot: RobotParameters, kind: str, ends: Sequence[np.ndarray] | np.ndarray,
                 margin_n: float | None = None) -> None:
        self.kind = kind
        self.limit_lo = robot.tau_lower.copy()
        self.limit_hi = robot.tau_upper.copy()
        self.lo = self.limit_lo.copy()
        self.hi = self.limit_hi.copy()
        self.widenings = 0
        if kind == "limits":
            return
        taus = np.asarray(ends, dtype=float).reshape(-1, 3)
        pad = float(margin_n or 0.0) if kind == "margin" else 0.0
        self.lo[:2] = np.maximum(self.limit_lo[:2], taus[:, :2].min(axis=0) - pad)
        self.hi[:2] = np.minimum(self.limit_hi[:2], taus[:, :2].max(axis=0) + pad)

    @property
    def grows(self) -> bool:
        return self.kind == "grow"

    def clip(self, tau: np.ndarray) -> np.ndarray:
        """``tau`` (3,) cut to the box (``np.clip``'s arithmetic without its dispatch)."""
        return np.minimum(np.maximum(tau, self.lo), self.hi)

    def cut(self, wanted: np.ndarray, clipped: np.ndarray) -> bool:
        """Whether the box cut a tension of the target ``wanted`` (3,) to ``clipped``."""
        return bool(wanted[0] != clipped[0] or wanted[1] != clipped[1])

    def failed(self, wanted: np.ndarray | None) -> None:
        """An extension towards ``wanted`` (3,), cut by the box, failed: a growing box takes the target in."""
        if wanted is None or not self.grows:
            return
        lo = np.maximum(np.minimum(self.lo[:2], wanted[:2]), self.limit_lo[:2])
        hi = np.minimum(np.maximum(self.hi[:2], wanted[:2]), self.limit_hi[:2])
        if (lo != self.lo[:2]).any() or (hi != self.hi[:2]).any():
            self.lo[:2], self.hi[:2] = lo, hi
            self.widenings += 1


__all__ = ["TENSION_BOXES", "TensionBox"]
