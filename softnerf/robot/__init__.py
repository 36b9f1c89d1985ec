"""The simulated cable-driven soft trunk (modelled on SofaGym's Trunk).

- `TrunkSpec`: geometry, material, cables, mechanics settings; `robot.json` (save/load),
  `damaged(k)`, `rest_cable_lengths()`, `cable_length_range`, `cable_names`.
- `simulate_shape(spec, cable_lengths)` / `simulate_shapes(spec, batch)`: static equilibrium of a
  discrete elastic rod with pull-only cables -> `RobotShape` (backbone, frames, radii, tensions,
  and `.mesh`, the watertight swept surface in metres).
- `workspace_box(spec)`: the box the trunk reaches over its cable-length range.
"""

from softnerf.robot.mechanics import simulate_shape, simulate_shapes
from softnerf.robot.shape import RobotShape
from softnerf.robot.spec import MechanicsSettings, TrunkSpec
from softnerf.robot.workspace import workspace_box

__all__ = [
    "MechanicsSettings",
    "RobotShape",
    "TrunkSpec",
    "simulate_shape",
    "simulate_shapes",
    "workspace_box",
]
