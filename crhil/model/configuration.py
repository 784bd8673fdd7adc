"""The robot's configuration (lambda, tau), and a start or goal given by its tau.

lambda = C u(0) (6,) [N m, N] is the base wrench that fixes the rod's shape
at the actuation tau = (tau1, tau2, l) (3,) [N, N, m]; together they are a
point of the equilibrium manifold. The quantities derived from tau alone
belong to the robot (``RobotParameters.tendon_tensions``,
``RobotParameters.net_actuation``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True, slots=True)
class Configuration:
    """A point (lambda, tau) of the equilibrium manifold.

    Attributes
    ----------
    lam
        (6,) [N m, N] the base wrench lambda.
    tau
        (3,) [N, N, m] the actuation.
    """

    lam: np.ndarray
    tau: np.ndarray

    @classmethod
    def of(cls, obj: Any) -> Configuration:
        """The configuration of anything with ``lam`` and ``tau`` (an Equilibrium, a Waypoint, an update)."""
        return cls(np.asarray(obj.lam, dtype=float), np.asarray(obj.tau, dtype=float))

    @classmethod
    def from_x(cls, x: np.ndarray) -> Configuration:
        """The configuration of a stacked (9,) x = (lambda, tau)."""
        x = np.asarray(x, dtype=float)
        return cls(x[:6], x[6:9])

    @property
    def x(self) -> np.ndarray:
        """(9,) (lambda, tau) stacked, the planners' and estimators' coordinates."""
        lam = np.asarray(self.lam, dtype=float).reshape(6)
        return np.concatenate([lam, np.asarray(self.tau, dtype=float).reshape(3)])


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A start or goal: an actuation and an optional hint of the branch.

    Attributes
    ----------
    tau
        (3,) [N, N, m].
    lambda_guess
        (6,) [N m, N] Newton start that picks the branch, or None for Lambda(0) = 0.
    """

    tau: tuple[float, float, float]
    lambda_guess: tuple[float, ...] | None = None

    @classmethod
    def of(cls, obj: Any) -> Endpoint:
        """The endpoint of anything with ``tau`` and ``lambda_guess`` (or ``lam``): a problem's
        start or goal, an Equilibrium, a path Waypoint, a Configuration."""
        if isinstance(obj, Endpoint):
            return obj
        guess = getattr(obj, "lambda_guess", None)
        if guess is None:
            guess = getattr(obj, "lam", None)
        return cls(_floats(obj.tau), None if guess is None else _floats(guess))  # type: ignore[arg-type]

    def as_dict(self) -> dict[str, Any]:
        """The endpoint as a problem file's ``[start]`` or ``[goal]`` table."""
        d: dict[str, Any] = {"tau": list(self.tau)}
        if self.lambda_guess is not None:
            d["lambda_guess"] = list(self.lambda_guess)
        return d


def _floats(values: Any) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(values, dtype=float).reshape(-1))
