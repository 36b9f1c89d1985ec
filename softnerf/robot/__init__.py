"""The simulated cable-driven soft trunk: spec, mechanics (discrete elastic rod), surface mesh."""

from softnerf.robot.mechanics import simulate_shape, simulate_shapes
from softnerf.robot.shape import RobotShape
from softnerf.robot.spec import MechanicsSettings, TrunkSpec

__all__ = ["MechanicsSettings", "RobotShape", "TrunkSpec", "simulate_shape", "simulate_shapes"]
