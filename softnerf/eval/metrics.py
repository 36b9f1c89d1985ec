"""Metrics of Table I (3D, in cm), the finer 3D metrics of issue 12 (mm) and the 2D mask metrics (Fig. 8).

3D metrics compare point clouds sampled from the predicted and the ground-truth surface
(NICE-SLAM / iMAP practice, as docs/paper.md states it). Directions: "pred -> gt" is the distance from each
predicted point to the nearest ground-truth point, "gt -> pred" the reverse. Definitions, with their
limits, also in docs/results/metrics.md.

Table I (`point_metrics`):
- Accuracy (cm): mean pred -> gt distance.
- Completeness (cm): mean gt -> pred distance.
- Completion ratio (%), `completion_ratio_2cm`: share of ground-truth points within 2 cm of the
  prediction (gt -> pred, the paper's). `completion_ratio_2cm_pred_to_gt`: the other direction, the
  share of predicted points within 2 cm of the ground truth (surface that is not there lowers it).
- Chamfer-L1 (cm): mean of Accuracy and Completeness.
- F-score at t (%), t = 1, 2, 5 mm: harmonic mean of precision (share of predicted points within t of
  the ground truth) and recall (share of ground-truth points within t of the prediction).
- `p95_pred_to_gt_mm`, `p95_gt_to_pred_mm`: the 95th percentile of the distances in each direction (mm):
  what the worst 5 % of the surface (a missing or extra tip) is off by, which a mean hides.

Shape (`shape_metrics`), from the body coordinate of `softnerf.eval.body` (backbone and tip of each
point cloud from the cloud alone; base at the world origin, rest axis +X):
- `tip_error_mm`: distance between the predicted and the ground-truth tip, where a cloud's tip is the
  end of its backbone on its surface (the end face's centre for our trunk). It grows when the predicted
  tip is short, long, or bent another way.
- `tip_along_mm`: the signed part of that along the ground truth's end direction (unit vector over the
  backbone's last 1 cm): negative when the prediction is short, positive when it is long.
- `completeness_base_mm`, `completeness_middle_mm`, `completeness_last20_mm`: mean gt -> pred distance
  (mm) of the ground-truth points whose body coordinate (normalised arclength of their nearest backbone
  point, 0 at the base, 1 at the tip) is in [0, 0.4), [0.4, 0.8) and [0.8, 1]: where along the body
  the prediction misses.

Sample count: 50,000 area-weighted points per mesh by default. Distances to a point sample, not to
the surface, are biased upward by about half the sample spacing, 0.5 sqrt(area / n): for the trunk
(~0.012 m^2) that is ~0.025 cm at 50k (10 % of the paper's best Accuracy, 0.24 cm), 0.012 cm at 200k
(NICE-SLAM's number) and 0.006 cm at 1M; two samplings of one trunk mesh at 50k have p95 distances of
0.49 mm and F@1mm 100 %. 200k costs ~1 s per mesh pair for a good prediction, but a blob-like one
(an early model) makes the k-d tree queries from inside it slow (minutes at 200k). The tip of one
50k-point sample of a mesh varies by 0.2-0.4 mm with the seed, so identical meshes have a tip error of
about 0.3-0.6 mm (0.4 mm measured). The two meshes are sampled with different seeds (seed, seed + 1),
so identical meshes show that bias instead of an exact, misleading 0.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from softnerf.eval.body import Body, fit_body
from softnerf.utils import keep_denormals

log = logging.getLogger(__name__)

DEFAULT_POINTS = 50_000
COMPLETION_THRESHOLD_M = 0.02
TIP_DIRECTION_M = 0.01  # the ground truth's end direction, for tip_along_mm
WRONG_DIRECTION_DEG = 45.0  # a bend whose predicted deflection is further than this from the truth's
MIN_DEFLECTION = 0.1  # bend_angle_deg is measured where the true tip leaves the rest axis by >= this x length
FSCORE_THRESHOLDS_M = {"fscore_1mm": 0.001, "fscore_2mm": 0.002, "fscore_5mm": 0.005}
PERCENTILE = 95.0
# body coordinate ranges of the three parts of `shape_metrics` (the last one includes 1.0)
BODY_PARTS = {"completeness_base_mm": (0.0, 0.4), "completeness_middle_mm": (0.4, 0.8),
              "completeness_last20_mm": (0.8, 1.0)}  # fmt: skip
MESH_KEYS = (
    "accuracy_cm",
    "completeness_cm",
    "completion_ratio_2cm",
    "completion_ratio_2cm_pred_to_gt",
    "chamfer_l1_cm",
    "fscore_1mm",
    "fscore_2mm",
    "fscore_5mm",
    "p95_pred_to_gt_mm",
    "p95_gt_to_pred_mm",
)
SHAPE_KEYS = ("tip_error_mm", "tip_along_mm", "bend_angle_deg", *BODY_PARTS)
MASK_KEYS = ("mask_mse", "mask_iou")
ALL_KEYS = MESH_KEYS + SHAPE_KEYS + MASK_KEYS
# keys where larger is better (ratios, F-scores, IoU); the others are errors, and tip_along_mm is signed
HIGHER_IS_BETTER = frozenset(
    {"completion_ratio_2cm", "completion_ratio_2cm_pred_to_gt", *FSCORE_THRESHOLDS_M, "mask_iou"}
)
SIGNED_KEYS = frozenset({"tip_along_mm"})


def _is_degenerate(mesh: trimesh.Trimesh | None) -> bool:
    if mesh is None or len(getattr(mesh, "faces", ())) == 0:
        return True
    area = float(mesh.area)
    return not (math.isfinite(area) and area > 0.0)


def failed_mesh_metrics() -> dict[str, float]:
    """Metrics of a missing prediction: distances and errors inf, ratios 0 %, `tip_along_mm` NaN."""
    out = {k: (0.0 if k in HIGHER_IS_BETTER else math.inf) for k in MESH_KEYS + SHAPE_KEYS}
    out["tip_along_mm"] = math.nan
    return out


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


def _ratio_metrics(d_pred_to_gt: np.ndarray, d_gt_to_pred: np.ndarray) -> dict[str, float]:
    """Table I and the percentile / F-score metrics from the two distance arrays (metres)."""
    accuracy = 100.0 * float(d_pred_to_gt.mean())
    completeness = 100.0 * float(d_gt_to_pred.mean())
    out = {
        "accuracy_cm": accuracy,
        "completeness_cm": completeness,
        "completion_ratio_2cm": 100.0 * float((d_gt_to_pred < COMPLETION_THRESHOLD_M).mean()),
        "completion_ratio_2cm_pred_to_gt": 100.0 * float((d_pred_to_gt < COMPLETION_THRESHOLD_M).mean()),
        "chamfer_l1_cm": 0.5 * (accuracy + completeness),
    }
    for key, t in FSCORE_THRESHOLDS_M.items():
        precision = float((d_pred_to_gt < t).mean())
        recall = float((d_gt_to_pred < t).mean())
        out[key] = 0.0 if precision + recall == 0 else 100.0 * 2 * precision * recall / (precision + recall)
    out["p95_pred_to_gt_mm"] = 1000.0 * float(np.percentile(d_pred_to_gt, PERCENTILE))
    out["p95_gt_to_pred_mm"] = 1000.0 * float(np.percentile(d_gt_to_pred, PERCENTILE))
    return {k: out[k] for k in MESH_KEYS}


def point_metrics(
    pred_points: np.ndarray, gt_points: np.ndarray, shape: bool = False, gt_body: Body | None = None
) -> dict[str, float]:
    """The `MESH_KEYS` metrics from two point clouds in metres (see the module docstring); cm, mm and %.
    With `shape`, also the `SHAPE_KEYS` (`shape_metrics`, with `gt_body` if already fitted), sharing the
    nearest-point distances."""
    d_pred_to_gt = nearest_distances(gt_points, pred_points)
    d_gt_to_pred = nearest_distances(pred_points, gt_points)
    out = _ratio_metrics(d_pred_to_gt, d_gt_to_pred)
    if shape:
        out.update(shape_metrics(pred_points, gt_points, d_gt_to_pred=d_gt_to_pred, gt_body=gt_body))
    return out


def shape_metrics(
    pred_points: np.ndarray,
    gt_points: np.ndarray,
    d_gt_to_pred: np.ndarray | None = None,
    gt_body: Body | None = None,
) -> dict[str, float]:
    """The `SHAPE_KEYS` metrics (mm): tip error, its signed part along the body, and the mean gt -> pred
    distance over the base, middle and last 20 % of the ground truth's body coordinate.

    Args:
        pred_points, gt_points: (n, 3) surface samples in metres (area-weighted).
        d_gt_to_pred: distance of each ground-truth point to the prediction, if already computed.
        gt_body: `fit_body(gt_points)`, if already computed.

    The tip of each cloud is `softnerf.eval.body.fit_body(...).tip`: the end of the body's backbone on
    its surface, found from the cloud alone (base at the world origin, rest axis +X); see that module
    for the algorithm and its limits (bodies that touch themselves).
    """
    gt_body = fit_body(gt_points) if gt_body is None else gt_body
    pred_body = fit_body(pred_points)
    if d_gt_to_pred is None:
        d_gt_to_pred = nearest_distances(pred_points, gt_points)
    offset = pred_body.tip - gt_body.tip
    line, arc = gt_body.backbone, gt_body.backbone_arclength
    back = np.array([np.interp(arc[-1] - TIP_DIRECTION_M, arc, line[:, j]) for j in range(3)])
    direction = line[-1] - back
    norm = float(np.linalg.norm(direction))
    out = {
        "tip_error_mm": 1000.0 * float(np.linalg.norm(offset)),
        "tip_along_mm": 1000.0 * float(offset @ direction) / norm if norm > 0 else math.nan,
        "bend_angle_deg": bend_angle(pred_body.tip, gt_body.tip, float(arc[-1])),
    }
    u = gt_body.coordinate
    for key, (lo, hi) in BODY_PARTS.items():
        part = (u >= lo) & ((u < hi) if hi < 1.0 else (u <= hi))
        out[key] = 1000.0 * float(d_gt_to_pred[part].mean()) if part.any() else math.nan
    return out


def bend_angle(pred_tip: np.ndarray, gt_tip: np.ndarray, length: float) -> float:
    """The angle (degrees) between the predicted and the true tip deflection, a deflection being the tip's
    offset from the straight rest pose's tip (the base at the origin, `length` along +X). NaN where the
    true tip is within `MIN_DEFLECTION` x length of that pose (a bend with no direction to get wrong).
    A prediction is a wrong-direction bend where this exceeds `WRONG_DIRECTION_DEG`."""
    rest = np.array([length, 0.0, 0.0])
    true, pred = np.asarray(gt_tip, float) - rest, np.asarray(pred_tip, float) - rest
    if not length > 0 or np.linalg.norm(true) < MIN_DEFLECTION * length:
        return math.nan
    norm = float(np.linalg.norm(pred))
    if norm == 0.0:
        return 90.0  # no bend at all: as far from the truth's direction as a perpendicular one
    cos = float(true @ pred) / (float(np.linalg.norm(true)) * norm)
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def mesh_metrics(
    pred: trimesh.Trimesh | None,
    gt: trimesh.Trimesh,
    n_points: int = DEFAULT_POINTS,
    seed: int = 0,
    shape: bool = True,
) -> dict[str, float]:
    """All 3D metrics of `pred` against `gt`: `MESH_KEYS` (Table I, F-scores at 1, 2, 5 mm, completion
    ratios both ways, 95th percentiles) and, with `shape`, `SHAPE_KEYS` (tip error, errors along the body).

    Args:
        pred: predicted surface, metres; None, no faces or zero area count as a failed prediction.
        gt: ground-truth surface, metres.
        n_points: surface samples per mesh (area-weighted).
        seed: `pred` is sampled with `seed`, `gt` with `seed + 1`.
        shape: also the shape metrics (about 2 s more per pair at 50k points).

    Returns:
        {"accuracy_cm": mean pred -> nearest gt distance (cm), "completeness_cm": mean gt -> nearest
        pred distance (cm), "completion_ratio_2cm": % of gt points within 2 cm of pred,
        "completion_ratio_2cm_pred_to_gt": % of pred points within 2 cm of gt, "chamfer_l1_cm":
        (accuracy + completeness) / 2, "fscore_1mm", "fscore_2mm", "fscore_5mm": F-score in %,
        "p95_pred_to_gt_mm", "p95_gt_to_pred_mm": 95th percentiles (mm), and with `shape`
        "tip_error_mm", "tip_along_mm", "completeness_base_mm", "completeness_middle_mm",
        "completeness_last20_mm" (see `shape_metrics`)}.
        A failed prediction gives inf distances and errors, 0 % ratios and a NaN `tip_along_mm`, with a
        warning.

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
        failed = failed_mesh_metrics()
        return failed if shape else {k: failed[k] for k in MESH_KEYS}
    return point_metrics(sample_surface(pred, n_points, seed), sample_surface(gt, n_points, seed + 1), shape)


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

    inf (a failed mesh: its distances and errors) and NaN (not measured, e.g. no ground-truth mesh for
    a real robot) are left out of that key's mean, with a warning naming the failed configurations; a
    failed configuration's ratios (0 %) are finite and stay in, so a failure still lowers the mean
    Completion ratio and F-scores. A key with no finite value has mean inf if any configuration had
    inf, NaN otherwise.
    """
    keys = _keys(per_config)
    out: dict[str, float] = {}
    left_out: dict[str, list[str]] = {}
    for key in keys:
        values = np.array([m[key] for m in per_config.values() if key in m], dtype=np.float64)
        finite = values[np.isfinite(values)]
        if finite.size:
            out[key] = float(finite.mean())
        else:
            out[key] = math.inf if np.isinf(values).any() else math.nan
        failed = [c for c, m in per_config.items() if key in m and math.isinf(m[key])]
        if failed and finite.size:
            left_out.setdefault(", ".join(failed), []).append(key)
    for configs, which in left_out.items():
        log.warning("mean_metrics: %s left out of the mean of %s (inf)", configs, ", ".join(which))
    return out


def _keys(per_config: dict[str, dict[str, float]]) -> list[str]:
    keys: list[str] = []
    for metrics in per_config.values():
        keys += [k for k in metrics if k not in keys]
    return keys


def worst_value(key: str, values: list[float]) -> float:
    """The worst of a key's values: the least for `HIGHER_IS_BETTER` keys, the largest in magnitude
    (sign kept) for `SIGNED_KEYS`, the largest otherwise; NaN left out (NaN if nothing is left)."""
    v = np.array([x for x in values if not math.isnan(x)], dtype=np.float64)
    if v.size == 0:
        return math.nan
    if key in HIGHER_IS_BETTER:
        return float(v.min())
    if key in SIGNED_KEYS:
        return float(v[np.argmax(np.abs(v))])
    return float(v.max())


def summary_metrics(per_config: dict[str, dict[str, float]]) -> dict[str, dict[str, Any]]:
    """{"mean": `mean_metrics`, "median": per key, "worst": per key (`worst_value`), "worst_config":
    per key, the configuration with the worst value}. Medians and worst values keep inf (a failed
    mesh: the median is inf when at least half failed) and leave NaN (not measured) out."""
    median: dict[str, float] = {}
    worst: dict[str, float] = {}
    worst_config: dict[str, str | None] = {}
    for key in _keys(per_config):
        pairs = [(c, m[key]) for c, m in per_config.items() if key in m and not math.isnan(m[key])]
        median[key] = float(np.median([v for _, v in pairs])) if pairs else math.nan
        worst[key] = worst_value(key, [v for _, v in pairs])
        worst_config[key] = next((c for c, v in pairs if v == worst[key]), None)
    return {"mean": mean_metrics(per_config), "median": median, "worst": worst, "worst_config": worst_config}


__all__ = [
    "ALL_KEYS",
    "MIN_DEFLECTION",
    "WRONG_DIRECTION_DEG",
    "bend_angle",
    "BODY_PARTS",
    "DEFAULT_POINTS",
    "HIGHER_IS_BETTER",
    "MASK_KEYS",
    "MESH_KEYS",
    "SHAPE_KEYS",
    "SIGNED_KEYS",
    "failed_mesh_metrics",
    "mask_metrics",
    "mean_metrics",
    "mesh_metrics",
    "point_metrics",
    "sample_surface",
    "shape_metrics",
    "summary_metrics",
    "worst_value",
]
