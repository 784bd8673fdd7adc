"""The Cosserat-rod statics of a tendon-driven continuum robot in elastic fields."""

from crhil.model.configuration import Configuration, Endpoint
from crhil.model.parameters import Obstacle, RobotParameters, World
from crhil.model.stability import Check, Stability, StabilityMode, Verdict, energy_j, stability
from crhil.model.statics import Equilibrium, Measurement, Shape, StaticsModel

__all__ = [
    "Check", "Configuration", "Endpoint", "Equilibrium", "Measurement", "Obstacle", "RobotParameters",
    "Shape", "Stability", "StabilityMode", "StaticsModel", "Verdict", "World", "energy_j", "stability",
]
