"""Pre-flight: before the drives are enabled, every waypoint must be a place the robot can rest.

A plan written in the paper's rank mode (or for another world) can pass
through saddles of the energy: the rank test cannot see them, and a real rod
does not stay on one. The check re-solves each waypoint in the configured
world from its recorded lambda (one or two Newton iterations) and asks the
one validity check for a verdict; it costs about 0.4 ms per waypoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crhil.errors import LimitError
from crhil.model import StaticsModel
from crhil.model.stability import Check, StabilityMode, Verdict


@dataclass(frozen=True, slots=True)
class WaypointVerdict:
    """The first waypoint that fails the check, or ``index`` -1 when all pass."""

    index: int
    verdict: Verdict
    tau: tuple[float, float, float] | None = None

    @property
    def ok(self) -> bool:
        return self.index < 0

    def describe(self) -> str:
        """``waypoint 3 of 17 at tau (3.00 N, 0.00 N, 80.0 mm) is unstable: Morse index 1 (...)``."""
        if self.ok or self.tau is None:
            return "every waypoint is a minimum of the energy"
        t1, t2, length = self.tau
        return (f"waypoint {self.index} at tau ({t1:.2f} N, {t2:.2f} N, {length * 1e3:.1f} mm) is "
                f"{self.verdict.reason}")


def check_waypoints(model: StaticsModel, lams: np.ndarray, taus: np.ndarray,
                    check: Check | None = None) -> WaypointVerdict:
    """The first of the waypoints (K, 6) lambda, (K, 3) tau that ``check`` refuses.

    ``check`` defaults to the energy check (converged, full rank,
    collision-free, Morse index 0). A waypoint outside the robot's limits
    raises LimitError naming it.
    """
    check = Check(StabilityMode.ENERGY) if check is None else check
    for k, (lam, tau) in enumerate(zip(np.asarray(lams, float), np.asarray(taus, float), strict=True)):
        try:
            eq = model.solve(tau, lam)
        except LimitError as exc:
            raise LimitError(f"waypoint {k}: {exc}") from None
        if eq.converged and float(np.linalg.norm(eq.lam - lam)) > 1e-6 * max(1.0, float(np.linalg.norm(lam))):
            # Newton from the recorded lambda landed elsewhere: the waypoint is
            # not an equilibrium of this world.
            return WaypointVerdict(k, Verdict(False, "not an equilibrium of the configured world"),
                                   tuple(tau.tolist()))  # type: ignore[arg-type]
        verdict = check(model, eq)
        if not verdict.ok:
            return WaypointVerdict(k, verdict, tuple(tau.tolist()))  # type: ignore[arg-type]
    return WaypointVerdict(-1, Verdict(True, ""))
