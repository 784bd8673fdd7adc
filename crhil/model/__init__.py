"""The Cosserat-rod statics of a tendon-driven continuum robot in elastic fields."""

from crhil.model.parameters import Obstacle, RobotParameters, World
from crhil.model.statics import Equilibrium, Measurement, Shape, StaticsModel

__all__ = ["Equilibrium", "Measurement", "Obstacle", "RobotParameters", "Shape", "StaticsModel", "World"]
