"""Metrics of Table I (3D, in cm) and the 2D mask metrics (Fig. 8).

3D metrics compare point clouds sampled from the predicted and the ground-truth surface
(NICE-SLAM / iMAP practice, as PAPER.md states it):

- Accuracy (cm): mean distance from predicted-surface points to the nearest ground-truth point.
- Completeness (cm): mean distance from ground-truth points to the nearest predicted point.
- Completion ratio (%): share of ground-truth points within 2 cm of the prediction.
- Chamfer-L1 (cm): mean of Accuracy and Completeness.
- F-score at t (%), t = 2 mm, 5 mm: harmonic mean of precision (share of predicted points within t of
  the ground truth) and recall (share of ground-truth points within t of the prediction).

Sample count: 50,000 area-weighted points per mesh by default. Distances to a point sample, not to
the surface, are biased upward by about half the sample spacing, 0.5 sqrt(area / n): for the trunk
(~0.012 m^2) that is ~0.025 cm at 50k (10 % of the paper's best Accuracy, 0.24 cm), 0.012 cm at 200k
(NICE-SLAM's number) and 0.006 cm at 1M. 200k costs ~1 s per mesh pair for a good prediction, but a
blob-like one (an early model) makes the k-d tree queries from inside it slow (minutes at 200k).
The two meshes are sampled with different seeds (seed, seed + 1), so identical meshes show that
bias instead of an exact, misleading 0.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from softnerf.utils import keep_denormals

log = logging.getLogger(__name__)

DEFAULT_POINTS = 50_000
COMPLETION_THRESHOLD_M = 0.02
FSCORE_THRESHOLDS_M = {"fscore_2mm": 0.002, "fscore_5mm": 0.005}
MESH_KEYS = (
    "accuracy_cm",
    "completeness_cm",
    "completion_ratio_2cm",
    "chamfer_l1_cm",
    "fscore_2mm",
    "fscore_5mm",
)
MASK_KEYS = ("mask_mse", "mask_iou")
ALL_KEYS = MESH_KEYS + MASK_KEYS


def _is_degenerate(mesh: trimesh.Trimesh | None) -> bool:
    if mesh is None or len(getattr(mesh, "faces", ())) == 0:
        return True
    area = float(mesh.area)
    return not (math.isfinite(area) and area > 0.0)


def failed_mesh_metrics() -> dict[str, float]:
    """Metrics of a missing prediction: distances inf, ratios 0 %."""
    return {
        "accuracy_cm": math.inf,
        "completeness_cm": math.inf,
        "completion_ratio_2cm": 0.0,
        "chamfer_l1_cm": math.inf,
        "fscore_2mm": 0.0,
        "fscore_5mm": 0.0,
    }


def sample_surface(mesh: trimesh.Trimesh, n_points: int, seed: int) -> np.ndarray:
    """(n_points, 3) area-weighted uniform samples of the mesh surface, reproducible from `seed`."""
    points, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    return np.asarray(points, dtype=np.float64)


def nearest_distances(
    cloud: np.ndarray, queries: np.ndarray, bound: float = 0.05, far_sample: int = 2_000
) -> np.ndarray:
    """Distance from each query to its nearest point of `cloud` (metres).

    The k-d tree is queried with an upper bound, so queries far from the cloud (an empty corner of a bad
    prediction) do not walk the whole tree; those few get a brute-force distance to a seeded subsample of
    the cloud, which errs by at most the subsample's spacing (small against distances over `bound`).
    Queries from inside a blob-like closed shell of points remain slow (each visits much of the tree),
    which is why the default sample count is 50k."""
    with keep_denormals():
        d, _ = cKDTree(cloud, balanced_tree=False).query(queries, distance_upper_bound=bound)
    far = ~np.isfinite(d)
    if far.any():
        rng = np.random.default_rng(0)
        sub = cloud if len(cloud) <= far_sample else cloud[rng.choice(len(cloud), far_sample, replace=False)]
        q = queries[far]
        best = np.full(len(q), np.inf)
        for i in range(0, len(sub), 2048):
            block = sub[i : i + 2048]
            dist = np.sqrt(((q[:, None, :] - block[None, :, :]) ** 2).sum(-1)).min(axis=1)
            best = np.minimum(best, dist)
        d[far] = np.maximum(best, bound)
    return d


def point_metrics(pred_points: np.ndarray, gt_points: np.ndarray) -> dict[str, float]:
    """Table I metrics from two point clouds in metres (see the module docstring); cm and %."""
    d_pred_to_gt = nearest_distances(gt_points, pred_points)
    d_gt_to_pred = nearest_distances(pred_points, gt_points)
    accuracy = 100.0 * float(d_pred_to_gt.mean())
    completeness = 100.0 * float(d_gt_to_pred.mean())
    out = {
        "accuracy_cm": accuracy,
        "completeness_cm": completeness,
        "completion_ratio_2cm": 100.0 * float((d_gt_to_pred < COMPLETION_THRESHOLD_M).mean()),
        "chamfer_l1_cm": 0.5 * (accuracy + completeness),
    }
    for key, t in FSCORE_THRESHOLDS_M.items():
        precision = float((d_pred_to_gt < t).mean())
        recall = float((d_gt_to_pred < t).mean())
        out[key] = 0.0 if precision + recall == 0 else 100.0 * 2 * precision * recall / (precision + recall)
    return out


def mesh_metrics(
    pred: trimesh.Trimesh | None, gt: trimesh.Trimesh, n_points: int = DEFAULT_POINTS, seed: int = 0
) -> dict[str, float]:
    """Accuracy, Completeness, Completion ratio (2 cm), Chamfer-L1, F-score (2, 5 mm) of `pred` vs `gt`.

    Args:
        pred: predicted surface, metres; None, no faces or zero area count as a failed prediction.
        gt: ground-truth surface, metres.
        n_points: surface samples per mesh (area-weighted).
        seed: `pred` is sampled with `seed`, `gt` with `seed + 1`.

    Returns:
        {"accuracy_cm": mean pred -> nearest gt distance (cm), "completeness_cm": mean gt -> nearest
        pred distance (cm), "completion_ratio_2cm": % of gt points within 2 cm of pred,
        "chamfer_l1_cm": (accuracy + completeness) / 2, "fscore_2mm", "fscore_5mm": F-score in %}.
        A failed prediction gives inf distances and 0 % ratios, with a warning.

    Raises:
        ValueError: the ground truth is empty or degenerate, or n_points < 1.
    """
    if n_points < 1:
        raise ValueError(f"n_points: must be positive, got {n_points}")
    if _is_degenerate(gt):
        raise ValueError("gt: the ground-truth mesh has no faces or zero area")
    if _is_degenerate(pred):
        n_faces = 0 if pred is None else len(pred.faces)
        log.warning("mesh_metrics: predicted mesh is empty or degenerate (%d faces); distances inf", n_faces)
        return failed_mesh_metrics()
    return point_metrics(sample_surface(pred, n_points, seed), sample_surface(gt, n_points, seed + 1))


def mask_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """2D metrics of a predicted (soft) mask against the binary ground-truth mask.

    Args:
        pred: (H, W) predicted opacity in [0, 1] (float) or a bool mask.
        gt: (H, W) bool ground-truth mask (robot = True).

    Returns:
        {"mask_mse": mean over pixels of (pred - gt)^2, in [0, 1];
         "mask_iou": |{pred > 0.5} & gt| / |{pred > 0.5} | gt| in percent (100 when both are empty)}.

    Raises:
        ValueError: shapes differ, or pred holds NaN or values outside [0, 1] (by more than 1e-4).
    """
    p = np.asarray(pred)
    g = np.asarray(gt)
    if p.ndim != 2 or p.shape != g.shape:
        raise ValueError(f"pred, gt: expected two (H, W) arrays of one shape, got {p.shape} and {g.shape}")
    p = p.astype(np.float64)
    if not np.all(np.isfinite(p)) or p.min() < -1e-4 or p.max() > 1 + 1e-4:
        raise ValueError(f"pred: mask values must be finite and in [0, 1], got range [{p.min()}, {p.max()}]")
    p = np.clip(p, 0.0, 1.0)
    g = g.astype(bool)
    mse = float(np.mean((p - g) ** 2))
    hard = p > 0.5
    union = int(np.count_nonzero(hard | g))
    iou = 100.0 if union == 0 else 100.0 * np.count_nonzero(hard & g) / union
    return {"mask_mse": mse, "mask_iou": float(iou)}


def mean_metrics(per_config: dict[str, dict[str, float]]) -> dict[str, float]:
    """Mean over configurations, per key, of the finite values.

    inf (a failed mesh: its Accuracy, Completeness, Chamfer) and NaN (not measured, e.g. no
    ground-truth mesh for a real robot) are left out of that key's mean, with a warning naming the
    failed configurations; a failed configuration's ratios (0 %) are finite and stay in, so a failure
    still lowers the mean Completion ratio and F-scores. A key with no finite value has mean inf if
    any configuration had inf, NaN otherwise.
    """
    keys: list[str] = []
    for metrics in per_config.values():
        keys += [k for k in metrics if k not in keys]
    out: dict[str, float] = {}
    for key in keys:
        values = np.array([m[key] for m in per_config.values() if key in m], dtype=np.float64)
        finite = values[np.isfinite(values)]
        if finite.size:
            out[key] = float(finite.mean())
        else:
            out[key] = math.inf if np.isinf(values).any() else math.nan
        failed = [c for c, m in per_config.items() if key in m and math.isinf(m[key])]
        if failed and finite.size:
            log.warning("mean_metrics: %s left out of the mean of %s (inf)", ", ".join(failed), key)
    return out


__all__ = [
    "ALL_KEYS",
    "DEFAULT_POINTS",
    "MASK_KEYS",
    "MESH_KEYS",
    "failed_mesh_metrics",
    "mask_metrics",
    "mean_metrics",
    "mesh_metrics",
    "point_metrics",
    "sample_surface",
]
