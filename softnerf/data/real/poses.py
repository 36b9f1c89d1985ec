"""Camera poses in the dataset's convention, from COLMAP's: the pose and intrinsics conversions and
`PoseResult`, what every pose source (SfM, a COLMAP model, a transforms.json) returns.

COLMAP stores world-to-camera poses (`cam_from_world`) with OpenCV camera axes (+X right, +Y down,
+Z forward); a dataset holds camera-to-world matrices with OpenGL axes (+X right, +Y up, +Z back):
c2w_gl = inverse(cam_from_world) @ diag(1, -1, -1, 1). Both put the centre of the top-left pixel at
(0.5, 0.5), so the principal point carries over unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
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


def intrinsics_from_colmap(model: str, params: Sequence[float], width: int, height: int) -> dict[str, float]:
    """fx, fy, cx, cy, k1, k2, p1, p2 of a COLMAP camera (models of SUPPORTED_MODELS)."""
    p = [float(v) for v in params]
    out = {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    if model == "SIMPLE_PINHOLE":
        out |= {"fx": p[0], "fy": p[0], "cx": p[1], "cy": p[2]}
    elif model == "PINHOLE":
        out |= {"fx": p[0], "fy": p[1], "cx": p[2], "cy": p[3]}
    elif model == "SIMPLE_RADIAL":
        out |= {"fx": p[0], "fy": p[0], "cx": p[1], "cy": p[2], "k1": p[3]}
    elif model == "RADIAL":
        out |= {"fx": p[0], "fy": p[0], "cx": p[1], "cy": p[2], "k1": p[3], "k2": p[4]}
    elif model == "OPENCV":
        out |= {
            "fx": p[0],
            "fy": p[1],
            "cx": p[2],
            "cy": p[3],
            "k1": p[4],
            "k2": p[5],
            "p1": p[6],
            "p2": p[7],
        }
    else:
        raise SfMError(
            f"camera model {model!r} is not supported ({', '.join(SUPPORTED_MODELS)}); undistort the images "
            "with COLMAP's image_undistorter first, or run SfM with one of these"
        )
    return out


def make_camera(c2w: np.ndarray, intrinsics: dict[str, float], width: int, height: int) -> Camera:
    keys = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
    return Camera(c2w=c2w, width=width, height=height, **{k: intrinsics.get(k, 0.0) for k in keys})


@dataclass
class PoseResult:
    """Cameras found for a set of images.

    Attributes:
        cameras: image name -> camera (camera-to-world OpenGL, with its distortion), registered ones only.
        points: (P, 3) sparse scene points (may be empty).
        info: what produced it (reprojection error, model counts, ...), for the dataset's metadata.
        model_dir: the COLMAP sparse model on disk, if any.
    """

    cameras: dict[str, Camera]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    info: dict[str, Any] = field(default_factory=dict)
    model_dir: Path | None = None
