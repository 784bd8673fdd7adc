"""What one estimator update returns: the estimate and the evidence behind it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from crhil.model.configuration import Configuration

# Group statuses, in the order a reader of a run log meets them.
ACCEPTED = "accepted"  # every usable channel passed the gate and was fused
PARTIAL = "partial"  # the group failed the gate; fused without the one channel that explains it
REJECTED = "rejected"  # failed the gate: nothing of it was fused
UNAVAILABLE = "unavailable"  # no usable channel (all missing or flagged)
STATUSES = (ACCEPTED, PARTIAL, REJECTED, UNAVAILABLE)


@dataclass(frozen=True, slots=True)
class GroupResult:
    """The innovation test of one measurement group in one update.

    Attributes
    ----------
    name
        ``tension``, ``excursion``, ``length`` or ``constraint``.
    status
        One of ``STATUSES``.
    nis
        Normalised innovation squared y^T S^-1 y over the usable channels at
        the predicted state (NaN when unavailable). On a consistent filter
        its mean is ``dof``.
    dof
        Number of usable channels (the chi-square degrees of freedom).
    gate
        The chi-square threshold ``nis`` was held to (inf for the constraint,
        which is never gated).
    innovation
        (n,) z - h(x_pred) in the group's units ([N], [m], [m], [N m, N]); NaN
        for channels that did not report.
    excluded
        Channel names left out of this update: missing, flagged stuck, or
        the single outlier of a ``partial`` group.
    """

    name: str
    status: str
    nis: float
    dof: int
    gate: float
    innovation: np.ndarray
    excluded: tuple[str, ...]

    @property
    def fused(self) -> bool:
        """Whether any of the group entered the state."""
        return self.status in (ACCEPTED, PARTIAL)


@dataclass(frozen=True, slots=True)
class EstimatorUpdate:
    """The estimate after one predict + correct, and how it was reached.

    Attributes
    ----------
    cycle
        Updates since the estimator was started (1 for the first).
    lam
        (6,) [N m, N] estimated base wrench lambda.
    tau
        (3,) [N, N, m] estimated actuation.
    covariance
        (9, 9) covariance of (lambda, tau) in [N m, N, N, N, m] units squared.
    groups
        One ``GroupResult`` per group, in ``GROUPS`` order.
    flagged
        Every channel flagged stuck so far (never trusted again).
    newly_flagged
        The channels flagged in this update.
    withdrawn
        Flags withdrawn in this update: opposite encoders flagged together, the model's error
        (``crhil.estimation.joint``), trusted again.
    relocalized
        True when, after the excursions kept failing their gate, this update
        moved the estimate to another equilibrium branch (``lam`` is then the
        new branch's).
    predicted_residual
        (6,) F(lambda, tau) at the predicted state [N m, N]: how far off the
        manifold the prediction landed.
    world
        The world's estimate beside it (``crhil.estimation.joint.WorldEstimate``),
        or None when only the configuration is estimated.
    """

    cycle: int
    lam: np.ndarray
    tau: np.ndarray
    covariance: np.ndarray
    groups: tuple[GroupResult, ...]
    flagged: tuple[str, ...]
    newly_flagged: tuple[str, ...]
    relocalized: bool
    predicted_residual: np.ndarray
    world: Any = None
    withdrawn: tuple[str, ...] = ()

    @property
    def x(self) -> np.ndarray:
        """The estimate as a manifold point (lambda, tau), (9,) (``Configuration.x``)."""
        return Configuration(self.lam, self.tau).x

    @property
    def std(self) -> np.ndarray:
        """(9,) one-sigma of (lambda, tau) [N m, N, N, N, m]."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def group(self, name: str) -> GroupResult:
        for g in self.groups:
            if g.name == name:
                return g
        raise KeyError(name)

    @property
    def nis(self) -> dict[str, float]:
        """NIS per group name."""
        return {g.name: g.nis for g in self.groups}

    @property
    def accepted(self) -> tuple[str, ...]:
        """Groups fused into the state this update (accepted or partial)."""
        return tuple(g.name for g in self.groups if g.fused)

    @property
    def rejected(self) -> tuple[str, ...]:
        return tuple(g.name for g in self.groups if g.status == REJECTED)
