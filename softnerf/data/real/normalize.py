"""The world frame of an imported capture, from the cameras and the robot masks (`normalize_world`).

+Z up (from the cameras: a phone held upright keeps its +X axis level, so up is the direction most
orthogonal to every camera's +X axis), the origin at the centre of the box around the robot (the union
over actuations of the visual hulls of the masks), +X along the box's longest horizontal side, and the
scale chosen so the box fits in [-1, 1]^3, or metres when one known distance is given (the robot's
largest dimension in one actuation, e.g. its length when straight).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from softnerf.data.cameras import Camera
from softnerf.data.real.poses import SfMError
from softnerf.data.real.segment import dilate


def up_direction(c2ws: Sequence[np.ndarray]) -> np.ndarray:
    """World up from camera-to-world matrices (OpenGL): the unit vector most orthogonal to every camera's
    +X axis (a phone held upright keeps it level), signed to agree with the cameras' mean +Y axis; the
    mean +Y axis itself when the +X axes do not span a plane (all cameras parallel)."""
    m = np.asarray(c2ws, dtype=np.float64)
    xs, ys = m[:, :3, 0], m[:, :3, 1]
    mean_up = ys.mean(axis=0)
    mean_up /= max(np.linalg.norm(mean_up), 1e-12)
    _, s, vt = np.linalg.svd(xs, full_matrices=True)
    if len(s) < 2 or s[1] < 0.1 * s[0]:
        return mean_up
    up = vt[-1]
    return up if up @ mean_up >= 0 else -up


def focus_point(c2ws: Sequence[np.ndarray]) -> np.ndarray:
    """The point closest (least squares) to every camera's optical axis: what the cameras look at."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for c2w in np.asarray(c2ws, dtype=np.float64):
        d = -c2w[:3, 2]
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ c2w[:3, 3]
    return np.linalg.lstsq(a, b, rcond=None)[0]


def visual_hull(
    views: Sequence[tuple[Camera, np.ndarray]],
    center: np.ndarray,
    half_size: float,
    resolution: int = 64,
    misses: int = 0,
) -> np.ndarray:
    """Voxel centres (N, 3) inside the visual hull of masks: inside the mask in every view that sees them,
    up to `misses` views excepted, and seen by at least half of the views. The grid is a cube (center,
    half_size) of resolution^3 voxels."""
    lin = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    grid = np.stack(np.meshgrid(lin, lin, lin, indexing="ij"), axis=-1).reshape(-1, 3)
    points = np.asarray(center) + half_size * grid
    missed = np.zeros(len(points), dtype=np.int64)
    seen_by = np.zeros(len(points), dtype=np.int64)
    for camera, mask in views:
        uv, depth = camera.project(points)
        inside = np.zeros(len(points), dtype=bool)
        with np.errstate(invalid="ignore"):
            col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            seen = (depth > 0) & (col >= 0) & (row >= 0) & (col < camera.width) & (row < camera.height)
        idx = np.nonzero(seen)[0]
        inside[idx] = mask[row[idx].astype(np.int64), col[idx].astype(np.int64)]
        missed += seen & ~inside
        seen_by += seen
        keep = missed <= misses
        points, missed, seen_by = points[keep], missed[keep], seen_by[keep]
        if len(points) == 0:
            break
    return points[seen_by >= max(1, math.ceil(0.5 * len(views)))]


def point_set_diameter(points: np.ndarray) -> float:
    """The greatest distance between two of the points (over their convex hull's vertices)."""
    pts = np.asarray(points, dtype=np.float64)
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):  # flat or tiny sets: all points
        pass
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    return float(d.max())


@dataclass
class Normalization:
    """The similarity from the SfM world to the dataset world: x_new = scale * rotation @ (x - origin).

    Attributes:
        rotation: (3, 3).
        origin: (3,) in the SfM world.
        scale: new units per SfM unit.
        scene_box: (2, 3) the box around the robot, in the new frame.
        metric: whether the new units are metres (a known distance was given).
        hull_extent: (3,) size of the robot's box (union of the hulls) along the new axes, new units.
    """

    rotation: np.ndarray
    origin: np.ndarray
    scale: float
    scene_box: np.ndarray
    metric: bool
    hull_extent: np.ndarray

    def apply_c2w(self, c2w: np.ndarray) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.rotation @ np.asarray(c2w)[:3, :3]
        out[:3, 3] = self.scale * self.rotation @ (np.asarray(c2w)[:3, 3] - self.origin)
        return out

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(points) - self.origin) @ self.rotation.T

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous similarity."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = -self.scale * self.rotation @ self.origin
        return m

    def to_dict(self) -> dict[str, Any]:
        return {
            "transform": self.matrix().tolist(),
            "scale": self.scale,
            "metric": self.metric,
            "robot_extent": self.hull_extent.tolist(),
        }


def normalize_world(
    views_by_config: dict[int, list[tuple[Camera, np.ndarray]]],
    known_distance: float | None = None,
    scale_config: int | None = None,
    padding: float = 0.15,
    resolution: int = 64,
) -> Normalization:
    """The world frame of an imported dataset (module docstring), from the cameras and the robot masks.

    Args:
        views_by_config: configuration -> [(camera, robot mask)], cameras in the SfM world.
        known_distance: metres: the robot's largest dimension (the greatest distance between two of its
            points, e.g. its length when straight) in configuration `scale_config`, measured on its
            visual hull; None = no metric scale (the box around all configurations fits in [-1, 1]^3).
        scale_config: the configuration of `known_distance` (default: the first).
        padding: the scene box is the robot's box grown by this share of its size on every side.
        resolution: voxels per side of the visual hull grids.

    Raises:
        SfMError: the masks' hull is empty (masks and cameras do not agree).
    """
    all_c2w = [cam.c2w for views in views_by_config.values() for cam, _ in views]
    up = up_direction(all_c2w)
    center = focus_point(all_c2w)
    dists = [np.linalg.norm(c[:3, 3] - center) for c in all_c2w]
    cam0 = views_by_config[next(iter(views_by_config))][0][0]
    half_fov = math.atan(0.5 * max(cam0.width / cam0.fx, cam0.height / cam0.fy))
    half = float(np.median(dists)) * math.tan(half_fov) * 1.2
    hulls: dict[int, np.ndarray] = {}
    step = 2 * half / resolution
    for config, views in views_by_config.items():
        misses = 1 if len(views) >= 8 else 0
        # The coarse pass dilates the masks by a voxel's image size, so that thin parts (the tip) cannot
        # fall between the voxel centres and be cut from the box of the fine pass.
        grow = [math.ceil(cam.fx * step / float(np.median(dists))) for cam, _ in views]
        coarse_views = [(cam, dilate(m, r)) for (cam, m), r in zip(views, grow)]
        coarse = visual_hull(coarse_views, center, half, resolution, misses)
        if len(coarse) == 0:
            raise SfMError(
                f"configuration {config}: the visual hull of its masks is empty: the masks and the camera "
                "poses do not agree (bad segmentation or poses)"
            )
        lo, hi = coarse.min(axis=0), coarse.max(axis=0)
        c2, h2 = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) + 2 * step
        fine = visual_hull(views, c2, h2, resolution, misses)
        hulls[config] = fine if len(fine) else coarse
    # x along the longest horizontal spread of the robot's voxels, y = up x x.
    points = np.concatenate(list(hulls.values()))
    flat = points - points.mean(axis=0)
    flat -= np.outer(flat @ up, up)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    x_axis = vt[0] - (vt[0] @ up) * up
    x_axis /= np.linalg.norm(x_axis)
    if x_axis @ (all_c2w[0][:3, 3] - center) < 0:  # deterministic sign: the first camera at +x
        x_axis = -x_axis
    rotation = np.stack([x_axis, np.cross(up, x_axis), up])
    rotated = points @ rotation.T
    lo, hi = rotated.min(axis=0), rotated.max(axis=0)
    origin = rotation.T @ (0.5 * (lo + hi))
    extent = hi - lo
    box = np.stack([lo - padding * extent - 0.5 * (lo + hi), hi + padding * extent - 0.5 * (lo + hi)])
    if known_distance is not None:
        if not known_distance > 0:
            raise ValueError(f"scale: the known distance must be positive (metres), got {known_distance}")
        ref = next(iter(hulls)) if scale_config is None else scale_config
        if ref not in hulls:
            raise ValueError(f"scale_config: no configuration {ref} (have {sorted(hulls)})")
        scale = known_distance / point_set_diameter(hulls[ref])
    else:
        scale = 1.0 / float(np.max(np.abs(box)))
    return Normalization(rotation, origin, scale, box * scale, known_distance is not None, extent * scale)
