"""Where the atlas planners may steer the tensions: a box inside the robot's actuation limits.

Two kinds (``PlannerConfig.tension_box``):

- ``"limits"`` (the default, and the paper's): the robot's whole tension
  range, +-``max_tension_n``. A problem gives no promise that its answer
  lies near its ends: ``swing`` and ``wall`` need 25-30 N of out-of-plane
  tension between two ends at 0 N, ``excursion`` 22 N or more between ends
  at 0 and 10 N.
- ``"margin"``: the ends' tensions widened by ``tension_margin_n`` on each
  side, cut to the limits: a user's explicit choice for a problem whose
  answer is known to lie near its ends.

The length keeps the robot's whole range either way.

A box grown from the ends' tensions where extensions cut by it failed (the
face moved out to the target the tree aimed at) was measured against these
and lost: with the paper's charts it needed 2-3x the time of the whole
limits on bar, swing and wall and planned wall in 19 of 20 seeds
(plans/README.md, "The sampler's box").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from crhil.model import RobotParameters

TENSION_BOXES = ("limits", "margin")


class TensionBox:
    """The box ``lo``, ``hi`` (3,) [N, N, m] the steering clips its targets to.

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
        self.lo = robot.tau_lower.copy()
        self.hi = robot.tau_upper.copy()
        if kind == "margin":
            taus = np.asarray(ends, dtype=float).reshape(-1, 3)
            pad = float(margin_n or 0.0)
            self.lo[:2] = np.maximum(self.lo[:2], taus[:, :2].min(axis=0) - pad)
            self.hi[:2] = np.minimum(self.hi[:2], taus[:, :2].max(axis=0) + pad)

    def clip(self, tau: np.ndarray) -> np.ndarray:
        """``tau`` (3,) cut to the box (``np.clip``'s arithmetic without its dispatch)."""
        return np.minimum(np.maximum(tau, self.lo), self.hi)


__all__ = ["TENSION_BOXES", "TensionBox"]
