"""Camera poses in the dataset's convention, from COLMAP's: the pose conversions and `PoseResult`, what
every pose source (SfM, a COLMAP model, a transforms.json) returns. COLMAP's intrinsics are read by
`softnerf.data.cameras.colmap_intrinsics`.

COLMAP stores world-to-camera poses (`cam_from_world`) with OpenCV camera axes (+X right, +Y down,
+Z forward); a dataset holds camera-to-world matrices with OpenGL axes (+X right, +Y up, +Z back):
c2w_gl = inverse(cam_from_world) @ diag(1, -1, -1, 1). Both put the centre of the top-left pixel at
(0.5, 0.5), so the principal point carries over unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnerf.data.cameras import Camera

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
SUPPORTED_MODELS: tuple[str, ...] = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


class SfMError(ValueError):
    """Structure-from-motion failed or a camera model / pose file cannot be used."""


def c2w_from_cam_from_world(cam_from_world: np.ndarray) -> np.ndarray:
    """COLMAP's world-to-camera (3x4 or 4x4, OpenCV axes) -> camera-to-world (4x4, OpenGL axes)."""
    m = np.eye(4)
    m[:3, :4] = np.asarray(cam_from_world, dtype=np.float64)[:3, :4]
    return np.linalg.inv(m) @ OPENCV_TO_OPENGL


def cam_from_world_from_c2w(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world (OpenGL) -> COLMAP's world-to-camera (3x4, OpenCV axes)."""
    return np.linalg.inv(np.asarray(c2w, dtype=np.float64) @ OPENCV_TO_OPENGL)[:3]


@dataclass
class PoseResult:
    """Cameras found for a set of images.

    Attributes:
        cameras: image name -> camera (camera-to-world OpenGL, with its distortion), registered ones only.
        points: (P, 3) sparse scene points (may be empty).
        info: what produced it (reprojection error, model counts, ...), for the dataset's metadata.
        model_dir: the COLMAP sparse model on disk, if any.
        colors: (P, 3) uint8 RGB of the points, or empty when the source has none.
    """

    cameras: dict[str, Camera]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    info: dict[str, Any] = field(default_factory=dict)
    model_dir: Path | None = None
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.uint8))
