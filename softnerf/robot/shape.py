"""The equilibrium shape of the trunk for one cable setting."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import trimesh

from softnerf.robot.surface import ring_vertices, sweep_mesh


@dataclass
class RobotShape:
    """Static equilibrium shape of the trunk (world frame, metres).

    Attributes:
        centerline: (K, 3) backbone points, base face (s = 0) to tip face.
        frames: (K, 3, 3) material frames at those points; columns (d1, d2, tangent).
        arclength: (K,) material (rest) arclength of each point.
        radii: (K,) outer radius (taper and V-shaped necks) at each point.
        cable_lengths: (C,) achieved cable lengths.
        commanded: (C,) commanded cable lengths.
        tensions: (C,) cable tensions (N), 0 for a slack cable.
        converged: the solver met its tolerances.
        residual: KKT stationarity residual, max |K^-1 grad L| (rad or strain).
        violation: largest excess of a cable's length over its command (m).
        iterations: SQP iterations used.
        coordinates: (N, 4) solver coordinates per link: rotation vector of its joint, axial strain.
        nodes: (N+1, 3) joint positions (clamp end .. tip).
        n_around: vertices per ring of the surface mesh.
    """

    centerline: np.ndarray
    frames: np.ndarray
    arclength: np.ndarray
    radii: np.ndarray
    cable_lengths: np.ndarray
    commanded: np.ndarray
    tensions: np.ndarray
    converged: bool
    residual: float
    violation: float = 0.0
    iterations: int = 0
    coordinates: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    nodes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    n_around: int = 48

    @property
    def tip_position(self) -> np.ndarray:
        """Centre of the tip face (3,)."""
        return self.centerline[-1].copy()

    @property
    def tip_tangent(self) -> np.ndarray:
        """Unit axis direction at the tip (3,)."""
        return self.frames[-1, :, 2].copy()

    def bending_angle(self) -> float:
        """Angle (rad) between the tip tangent and the rest axis (+X)."""
        return float(np.arccos(np.clip(self.tip_tangent[0], -1.0, 1.0)))

    def surface_points(self, n_around: int = 16) -> np.ndarray:
        """Points on the surface (rings of the sweep), (K * n_around, 3)."""
        return ring_vertices(self.centerline, self.frames, self.radii, n_around).reshape(-1, 3)

    @functools.cached_property
    def mesh(self) -> trimesh.Trimesh:
        """Watertight surface (metres): the radius profile swept along the backbone frames, end caps."""
        return sweep_mesh(self.centerline, self.frames, self.radii, self.n_around)
