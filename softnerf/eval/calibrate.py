"""The level of an occupancy field (TRBST) at which its shape is taken, calibrated on training meshes.

TRBST renders a pixel as the plain sum of its samples' opacities alpha (no transmittance), so a robot
ray only needs its few samples inside the body to add up to 1: how large alpha grows inside the body
depends on the body's thickness and the sample spacing, and no fixed level is right for every robot
(on our trunk, 2-6 samples of the `fast` preset cross the body). The level is therefore chosen on the
training configurations: points are drawn in the scene box and near the ground-truth surfaces
(uniform share `uniform`, the rest at surface samples plus Gaussian noise of `noise` metres), labelled
inside/outside by the meshes, and the level whose inside set {alpha > level} has the best IoU with the
true inside is kept. Only the training split is used: the test split stays unseen, as for SoftNeRF,
whose level (SDF = 0) is fixed by construction.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import trimesh

from softnerf.utils import pick_evenly

log = logging.getLogger(__name__)

# the cheaper calibration of every Fig. 4 point (`softnerf.eval.reproduce.CurveRecorder`)
CURVE_CONFIGS = 2
CURVE_POINTS = 10_000
CANDIDATE_LEVELS = np.concatenate([np.geomspace(0.005, 0.1, 14, endpoint=False), np.linspace(0.1, 0.95, 18)])


def level_iou(values: np.ndarray, inside: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """IoU of {values > level} with `inside` for each level."""
    pred = values[None, :] > levels[:, None]
    inter = (pred & inside[None, :]).sum(axis=1)
    union = (pred | inside[None, :]).sum(axis=1)
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def sample_labelled_points(
    mesh: trimesh.Trimesh, box: np.ndarray, n: int, rng: np.random.Generator, uniform: float, noise: float
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points (metres) and whether each lies inside the closed `mesh`."""
    n_uniform = int(round(n * uniform))
    pts_u = rng.uniform(box[0], box[1], size=(n_uniform, 3))
    surf, _ = trimesh.sample.sample_surface(mesh, n - n_uniform, seed=int(rng.integers(2**31)))
    pts_s = surf + rng.normal(scale=noise, size=surf.shape)
    pts = np.concatenate([pts_u, pts_s])
    return pts, mesh.contains(pts)


@dataclass(frozen=True)
class LabelledPoints:
    """Points (metres) near and around the ground-truth meshes of some configurations, with their
    inside/outside labels: what a calibration scores a model on. They depend on the data only, so one
    set serves every calibration of a run (`CurveRecorder` keeps one)."""

    configs: list[int]
    cable_lengths: list[np.ndarray]
    points: list[np.ndarray]
    inside: np.ndarray  # all configurations' labels, concatenated


def configs_with_meshes(dataset: Any, split: str = "train") -> list[int]:
    """The configurations of a split that have a ground-truth mesh, sorted."""
    return [c for c in sorted(dataset.configs(split)) if dataset.mesh_path(c) is not None]


def labelled_points(
    dataset: Any,
    box: np.ndarray,
    split: str = "train",
    configs: int = 4,
    points: int = 20_000,
    uniform: float = 0.3,
    noise: float = 0.005,
    seed: int = 0,
) -> LabelledPoints:
    """`points` labelled points for each of `configs` configurations of `split` (evenly spaced).

    Raises:
        ValueError: the split has no ground-truth meshes.
    """
    with_mesh = configs_with_meshes(dataset, split)
    if not with_mesh:
        raise ValueError(f"{dataset.root}: the {split} split has no ground-truth meshes to calibrate on")
    pick = pick_evenly(with_mesh, configs)
    lengths = dataset.configs(split)
    rng = np.random.default_rng(seed)
    pts, inside = [], []
    for c in pick:
        mesh = trimesh.load(dataset.mesh_path(c), force="mesh", process=False)
        p, ins = sample_labelled_points(mesh, np.asarray(box), points, rng, uniform, noise)
        pts.append(p.astype(np.float32))
        inside.append(ins)
    return LabelledPoints(pick, [np.asarray(lengths[c]) for c in pick], pts, np.concatenate(inside))


def best_level(model: Any, samples: LabelledPoints, levels: np.ndarray = CANDIDATE_LEVELS) -> dict[str, Any]:
    """The occupancy level of a TRBST `SelfModel` with the best inside-IoU on `samples`.
    Returns {"level", "iou", "configs"}; the model is not changed.

    Raises:
        ValueError: the model is not an occupancy model.
    """
    if getattr(model, "method", None) != "trbst":
        raise ValueError(f"best_level: needs a TRBST model, got method {model.method!r}")
    level0 = float(model.net.cfg.trbst.occupancy_threshold)
    with torch.no_grad():
        sdf = [
            np.asarray(model.sdf(p, c), dtype=np.float64)
            for p, c in zip(samples.points, samples.cable_lengths)
        ]
    values = level0 - np.concatenate(sdf)  # TRBST's sdf is level - occupancy
    iou = level_iou(values, samples.inside, np.asarray(levels))
    best = int(np.argmax(iou))
    if iou[best] == 0.0:
        log.warning("best_level: the field is empty at every level; keeping %g", level0)
        return {"level": level0, "iou": 0.0, "configs": samples.configs}
    return {"level": float(levels[best]), "iou": float(iou[best]), "configs": samples.configs}


def set_occupancy_level(model: Any, level: float) -> None:
    """Take the shape of a TRBST model at `level` from now on (`mesh`, `sdf`; saved with the model).
    The model gets its own copy of the config: a trainer's config object is left as it was."""
    cfg = copy.deepcopy(model.config)
    cfg.trbst.occupancy_threshold = float(level)
    model.config = cfg
    model.net.cfg = cfg


def calibrate_if_possible(
    model: Any, dataset: Any, samples: LabelledPoints | None = None, **kwargs: Any
) -> dict[str, Any] | None:
    """Calibrate and set the level of a TRBST model when the dataset's training split has ground-truth
    meshes (simulated data); None (and the level unchanged) otherwise or for a SoftNeRF model.
    `samples`: labelled points drawn before (else drawn now with `kwargs`, see `labelled_points`)."""
    if getattr(model, "method", None) != "trbst":
        return None
    if samples is None:
        if not configs_with_meshes(dataset, "train"):
            return None
        samples = labelled_points(dataset, model.scene_box, "train", **kwargs)
    found = best_level(model, samples)
    set_occupancy_level(model, found["level"])
    return found
