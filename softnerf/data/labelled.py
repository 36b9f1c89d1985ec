"""Points labelled inside / outside by a dataset's ground-truth meshes (simulated data only).

A method whose surface is a level of its field that no construction fixes (TRBST's occupancy) picks
that level on such points of the training configurations; the test split stays unseen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh

from softnerf.utils import pick_evenly


def sample_labelled_points(
    mesh: trimesh.Trimesh, box: np.ndarray, n: int, rng: np.random.Generator, uniform: float, noise: float
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points (metres) and whether each lies inside the closed `mesh`: a share `uniform` drawn
    in `box`, the rest at surface samples plus Gaussian noise of `noise` metres."""
    n_uniform = int(round(n * uniform))
    pts_u = rng.uniform(box[0], box[1], size=(n_uniform, 3))
    surf, _ = trimesh.sample.sample_surface(mesh, n - n_uniform, seed=int(rng.integers(2**31)))
    pts_s = surf + rng.normal(scale=noise, size=surf.shape)
    pts = np.concatenate([pts_u, pts_s])
    return pts, mesh.contains(pts)


@dataclass(frozen=True)
class LabelledPoints:
    """Points (metres) near and around the ground-truth meshes of some configurations, with their
    inside/outside labels. They depend on the data only, so one set serves every calibration of a run."""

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
