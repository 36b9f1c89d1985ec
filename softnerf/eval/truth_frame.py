"""3D scores of a model trained on an imported capture, in the capture's true world frame (issue 17).

A model trained on an import (`softnerf import-video`) predicts surfaces in the dataset's frame, not in
the robot's, so its meshes cannot be held against a simulated capture's true meshes as they are. Frames:

- T, the truth: the robot's frame in metres (truth/meshes, the true cameras of truth/capture.json);
- S, the pose source's world: COLMAP's, with an arbitrary position, orientation and scale;
- D, the dataset's: x_D = A x_S, A = transforms.json's `applied_transform` (the import's normalisation,
  `softnerf.data.real.normalize.Normalization.matrix`).

x_T = G A^-1 x_D, where G: S -> T is the Umeyama similarity from the SfM camera centres to the true
centres of the same video frames (as `softnerf.data.capture.pose_errors` aligns them). The SfM cameras are
read from the COLMAP model the import keeps (dataset/colmap, named through colmap/frames.json), so that
`applied_transform` is what takes the prediction back to COLMAP's world; without that model they are the
dataset's cameras mapped back by A^-1, and then the map does not depend on A at all (a least-squares
similarity commutes with similarities of its input). With `metric`, G's scale is not fitted but fixed to
A's, so that the dataset's units are taken as metres (the import's `--scale`) and only position and
orientation are aligned: that scores the metric scale too.

Then the metrics of `softnerf eval` (`softnerf.eval.metrics.mesh_metrics`) on the mapped mesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from softnerf.data.capture import CaptureTruth, umeyama
from softnerf.data.dataset import read_json
from softnerf.data.real.colmap import read_colmap_model
from softnerf.eval.metrics import DEFAULT_POINTS, mean_metrics, mesh_metrics


@dataclass(frozen=True)
class TruthAlignment:
    """The similarity from a dataset's frame to the capture's true frame: x_T = matrix @ [x_D, 1].

    Attributes:
        matrix: (4, 4).
        scale: true metres per dataset unit.
        metric: the scale was fixed to the import's (metres), not fitted.
        cameras: where the SfM-world cameras came from: "colmap" (the import's COLMAP model), "given"
            (the caller's), "applied_transform" (the dataset's cameras mapped back) or "truth" (the
            dataset is already in T).
        camera_error_m: (N,) distance of each aligned camera centre from its true one, metres.
    """

    matrix: np.ndarray
    scale: float
    metric: bool
    cameras: str
    camera_error_m: np.ndarray

    @classmethod
    def identity(cls) -> TruthAlignment:
        """A dataset already in the true frame (made from the capture's true cameras)."""
        return cls(np.eye(4), 1.0, True, "truth", np.zeros(0))

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def apply_mesh(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """A copy of `mesh` in the true frame (faces kept; the similarity keeps their orientation)."""
        return trimesh.Trimesh(self.apply_points(mesh.vertices), np.asarray(mesh.faces), process=False)

    def summary(self) -> dict[str, Any]:
        err = self.camera_error_m
        return {
            "cameras": self.cameras,
            "metric": self.metric,
            "scale_true_m_per_unit": self.scale,
            "camera_error_mm": {
                "mean": 1000.0 * float(err.mean()) if len(err) else 0.0,
                "max": 1000.0 * float(err.max()) if len(err) else 0.0,
            },
            "matrix": self.matrix.tolist(),
        }


def _similarity(scale: float, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = scale * rotation
    m[:3, 3] = translation
    return m


def applied_transform(dataset: Any) -> np.ndarray:
    """(4, 4) `applied_transform` of an imported dataset (x_D = A x_S), checked to be a similarity.

    Raises:
        ValueError: missing, not 3x4 (or 4x4) finite numbers, or not a positive scale times a rotation.
    """
    where = f"{Path(dataset.root) / 'transforms.json'}: applied_transform"
    raw = dataset.meta.get("applied_transform")
    if raw is None:
        raise ValueError(f"{where}: missing (only an import of a capture, softnerf import-video, has one)")
    try:
        m = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected 3x4 numbers, got {raw!r}") from None
    if m.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(m)):
        raise ValueError(f"{where}: expected 3x4 finite numbers, got shape {m.shape}")
    out = np.eye(4)
    out[:3] = m[:3]
    det = float(np.linalg.det(out[:3, :3]))
    scale = math.copysign(abs(det) ** (1.0 / 3.0), det)
    if not scale > 0 or not np.allclose(
        out[:3, :3].T @ out[:3, :3], scale**2 * np.eye(3), atol=1e-6 * scale**2
    ):
        raise ValueError(f"{where}: not a similarity (a positive scale times a rotation, then a shift)")
    return out


def sfm_cameras(dataset: Any) -> dict[str, np.ndarray] | None:
    """Camera-to-world matrices (OpenGL) in the SfM world, by the dataset image's file stem, from the
    COLMAP model an import keeps (colmap/, with colmap/frames.json naming each image); None without one.

    Raises:
        ValueError: colmap/frames.json is missing.
    """
    folder = Path(dataset.root) / "colmap"
    if not folder.is_dir():
        return None
    index_path = folder / "frames.json"
    if not index_path.is_file():
        raise ValueError(f"{index_path}: missing: it names the dataset image of each COLMAP image")
    index = read_json(index_path)
    poses = read_colmap_model(folder)
    # a given model may hold images the import did not keep: those are not in the index
    return {Path(index[key]).stem: cam.c2w for key, cam in poses.cameras.items() if key in index}


def truth_alignment(
    dataset: Any,
    truth: CaptureTruth,
    metric: bool = False,
    sfm_c2w: dict[str, np.ndarray] | None = None,
) -> TruthAlignment:
    """The similarity from an imported dataset's frame to the capture's true frame (module docstring).

    Args:
        dataset: an imported `softnerf.data.Dataset` (its configs record each frame's actuation name and
            video frame, its transforms.json `applied_transform`).
        truth: the capture's truth (`softnerf.data.capture.load_capture_truth`).
        metric: fix the scale to the import's (dataset units are metres) instead of fitting it.
        sfm_c2w: SfM-world cameras by image file stem; default `sfm_cameras(dataset)`, and where the
            dataset has no COLMAP model, its own cameras mapped back by applied_transform.

    Raises:
        ValueError: no applied_transform, a frame whose actuation or video frame the truth lacks, or
            fewer than 3 frames.
    """
    a = applied_transform(dataset)
    scale_a = float(np.linalg.det(a[:3, :3])) ** (1.0 / 3.0)
    capture_json = Path(truth.root) / "truth" / "capture.json"
    source = "given"
    if sfm_c2w is None:
        source, sfm_c2w = "colmap", sfm_cameras(dataset)
    if sfm_c2w is None:
        source, a_inv = "applied_transform", np.linalg.inv(a)
        sfm_c2w = {f.image_path.stem: a_inv @ f.camera.c2w for f in dataset.frames}
    est, true = [], []
    for config in dataset.configs():
        info = dataset.config_info(config)
        name = info.get("name")
        if name is None or "frames" not in info:
            raise ValueError(
                f"{Path(dataset.root) / 'transforms.json'}: configs: configuration {config} has no name "
                "and video frames (written by an import of a capture)"
            )
        videos = truth.data.get("videos", {})
        if name not in videos:
            raise ValueError(
                f"{capture_json}: videos.{name}: missing (configuration {config} of the dataset)"
            )
        for frame, index in zip(dataset.frames_of(config), info["frames"]):
            if not 0 <= int(index) < len(videos[name]["c2w"]):
                raise ValueError(f"{capture_json}: videos.{name}.c2w: no video frame {index}")
            if frame.image_path.stem not in sfm_c2w:
                raise ValueError(f"{frame.image_path}: no SfM camera for this image ({source})")
            est.append(np.asarray(sfm_c2w[frame.image_path.stem])[:3, 3])
            true.append(truth.camera(name, int(index)).c2w[:3, 3])
    if len(est) < 3:
        raise ValueError(f"{Path(dataset.root) / 'transforms.json'}: frames: {len(est)}, need >= 3 to align")
    est_c, true_c = np.array(est), np.array(true)
    s, rot, t = umeyama(est_c, true_c)
    if metric:
        s = scale_a
        t = true_c.mean(axis=0) - s * rot @ est_c.mean(axis=0)
    g = _similarity(s, rot, t)
    error = np.linalg.norm(est_c @ g[:3, :3].T + g[:3, 3] - true_c, axis=1)
    return TruthAlignment(g @ np.linalg.inv(a), s / scale_a, metric, source, error)


def true_mesh(truth: CaptureTruth, name: str) -> trimesh.Trimesh:
    """The true surface of actuation `name` (metres, the robot's frame).

    Raises:
        ValueError: the capture has no such mesh, or it has no faces.
    """
    path = truth.mesh_path(name)
    if not path.is_file():
        raise ValueError(f"{path}: missing: the true mesh of actuation {name} (truth/meshes of the capture)")
    mesh = trimesh.load(path, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: faces: the true mesh of actuation {name} has none")
    return mesh


def score_in_truth_frame(
    model: Any,
    dataset: Any,
    truth: CaptureTruth,
    alignment: TruthAlignment,
    configs: list[int] | None = None,
    resolution: int = 256,
    n_points: int = DEFAULT_POINTS,
) -> dict[str, Any]:
    """`mesh_metrics` of `model`'s meshes, mapped into the true frame by `alignment`, against the
    capture's true meshes.

    Args:
        model: `mesh(cable_lengths, resolution)` in the dataset's frame (a `softnerf.SelfModel`).
        dataset: the dataset the model was trained on (its configs name the capture's actuations).
        truth: the capture's truth.
        alignment: `truth_alignment(dataset, truth)` (or `TruthAlignment.identity()`).
        configs: dataset configurations to score; default its test split.
        resolution: marching-cubes grid points per axis.
        n_points: surface samples per mesh.

    Returns:
        {"per_config": {actuation name: metrics}, "mean": `mean_metrics` over them}.
    """
    all_configs = dataset.configs()
    chosen = sorted(dataset.configs("test")) if configs is None else list(configs)
    if not chosen:
        raise ValueError(f"{Path(dataset.root) / 'transforms.json'}: frames: no test configuration to score")
    per_config: dict[str, dict[str, float]] = {}
    for config in chosen:
        if config not in all_configs:
            raise ValueError(f"configs: the dataset has no configuration {config}")
        name = dataset.config_info(config).get("name", str(config))
        gt = true_mesh(truth, name)
        pred = model.mesh(np.asarray(all_configs[config], dtype=np.float64), resolution=resolution)
        mapped = alignment.apply_mesh(pred) if pred is not None and len(pred.faces) else pred
        per_config[name] = mesh_metrics(mapped, gt, n_points=n_points)
    return {"per_config": per_config, "mean": mean_metrics(per_config)}


__all__ = [
    "TruthAlignment",
    "applied_transform",
    "score_in_truth_frame",
    "sfm_cameras",
    "true_mesh",
    "truth_alignment",
]
