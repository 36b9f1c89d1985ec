"""Evaluate a self-model on a dataset split: Table I metrics per configuration, mask metrics per view.

`metrics.json`:
```
{"per_config": {"<config id>": {"accuracy_cm": .., "completeness_cm": .., "completion_ratio_2cm": ..,
                                "chamfer_l1_cm": .., "fscore_2mm": .., "fscore_5mm": ..,
                                "mask_mse": .., "mask_iou": ..}, ...},
 "mean": {same keys}}
```
Ratios (completion ratio, F-scores, IoU) in percent, distances in cm, mask MSE in [0, 1]. The file is
strict JSON: inf (a failed mesh) and NaN (not measured: no ground-truth mesh, or no views) are
written as null; the returned dict keeps them as floats.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import trimesh

from softnerf.eval.metrics import (
    ALL_KEYS,
    DEFAULT_POINTS,
    MASK_KEYS,
    MESH_KEYS,
    mask_metrics,
    mean_metrics,
    mesh_metrics,
)
from softnerf.utils import atomic_write, atomic_write_text

log = logging.getLogger(__name__)


class SelfModelLike(Protocol):
    """What `evaluate` needs of a model (the `SelfModel` plug-in API)."""

    def mesh(self, cable_lengths: np.ndarray, resolution: int = 256) -> trimesh.Trimesh: ...

    def render(
        self, camera: Any, cable_lengths: np.ndarray, with_rgb: bool = True
    ) -> dict[str, np.ndarray]: ...


def _frames_of(dataset: Any, split: str) -> dict[int, list[Any]]:
    """Frames of a split that have a mask, by configuration id."""
    by_config: dict[int, list[Any]] = {}
    skipped = 0
    for frame in dataset.frames:
        if frame.split != split:
            continue
        if getattr(frame, "mask_path", "") is None:
            skipped += 1
            continue
        by_config.setdefault(int(frame.config), []).append(frame)
    if skipped:
        log.warning("evaluate: %d %s frames have no mask; left out of the mask metrics", skipped, split)
    return by_config


def _pick_views(frames: list[Any], views: int | None) -> list[Any]:
    """All frames, or `views` of them evenly spaced over the config's views (deterministic)."""
    if views is None or views >= len(frames):
        return frames
    idx = np.unique(np.linspace(0, len(frames) - 1, views).round().astype(int))
    return [frames[i] for i in idx]


def _load_gt_mesh(path: Path) -> trimesh.Trimesh:
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: ground-truth mesh not found")
    mesh = trimesh.load(path, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: the ground-truth mesh has no faces")
    return mesh


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _progress(items: Iterable[Any], enabled: bool, total: int) -> Iterable[Any]:
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, total=total, desc="eval", unit="config")


def evaluate_config(
    model: SelfModelLike,
    dataset: Any,
    config: int,
    cable_lengths: np.ndarray,
    frames: list[Any],
    resolution: int = 256,
    n_points: int = DEFAULT_POINTS,
    mesh_out: Path | None = None,
) -> dict[str, float]:
    """All metrics of one configuration (NaN where not measured); writes the predicted mesh if asked."""
    result = {k: math.nan for k in ALL_KEYS}
    lengths = np.asarray(cable_lengths, dtype=np.float64)
    gt_path = dataset.mesh_path(config)
    if gt_path is not None:
        pred = model.mesh(lengths, resolution=resolution)
        result.update(mesh_metrics(pred, _load_gt_mesh(Path(gt_path)), n_points=n_points))
        if mesh_out is not None and pred is not None and len(pred.faces):
            atomic_write(mesh_out, lambda p: pred.export(p, file_type="ply"))
    per_view = []
    for frame in frames:
        rendered = model.render(frame.camera, lengths, with_rgb=False)
        if "mask" not in rendered:
            raise ValueError(f"model.render: result has no 'mask' (keys: {sorted(rendered)})")
        per_view.append(mask_metrics(_to_numpy(rendered["mask"]), dataset.load_mask(frame)))
    for key in MASK_KEYS:
        if per_view:
            result[key] = float(np.mean([m[key] for m in per_view]))
    return result


def _finite_or_none(metrics: dict[str, float]) -> dict[str, float | None]:
    """inf / NaN -> None (JSON null), so that metrics.json is strict JSON."""
    return {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}


def format_table(per_config: dict[str, dict[str, float]], mean: dict[str, float]) -> str:
    """A plain-text table: one row per configuration, then the mean."""
    headers = [
        "config",
        "acc cm",
        "comp cm",
        "ratio2cm%",
        "chamfer cm",
        "F@2mm%",
        "F@5mm%",
        "maskMSE",
        "IoU%",
    ]
    fmt = ["{:.3f}", "{:.3f}", "{:.2f}", "{:.3f}", "{:.2f}", "{:.2f}", "{:.5f}", "{:.2f}"]

    def row(name: str, m: dict[str, float]) -> list[str]:
        cells = []
        for key, f in zip(ALL_KEYS, fmt):
            v = m.get(key, math.nan)
            cells.append("-" if math.isnan(v) else ("inf" if math.isinf(v) else f.format(v)))
        return [name, *cells]

    rows = [row(c, m) for c, m in per_config.items()] + [row("mean", mean)]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))
    sep = "-" * len(line(headers))
    return "\n".join([line(headers), sep, *(line(r) for r in rows[:-1]), sep, line(rows[-1])])


def evaluate(
    model: SelfModelLike,
    dataset: Any,
    split: str = "test",
    resolution: int = 256,
    out: Path | None = None,
    views: int | None = None,
    progress: bool = True,
    n_points: int = DEFAULT_POINTS,
    save_meshes: bool = True,
) -> dict[str, dict[str, Any]]:
    """Metrics of `model` on every configuration of a dataset split.

    Args:
        model: a self-model: `mesh(cable_lengths, resolution)` (metres) and `render(camera,
            cable_lengths)` with "mask" (H, W) in [0, 1].
        dataset: a `softnerf.data.Dataset` (uses `frames`, `configs(split)`, `mesh_path(config)`,
            `load_mask(frame)`).
        split: which frames ("train" or "test").
        resolution: grid points per axis of the predicted mesh.
        out: folder for `metrics.json` (and `meshes/cNNN.ply`, the predicted meshes); None: no files.
        views: render at most this many views per configuration (evenly spaced); None: all; 0: no
            2D metrics.
        progress: show a progress bar.
        n_points: surface samples per mesh for the 3D metrics.
        save_meshes: write the predicted meshes under `out/meshes`.

    Returns:
        {"per_config": {str(config id): metrics}, "mean": metrics} with the keys of `ALL_KEYS`;
        3D metrics are NaN for a configuration without a ground-truth mesh (a real robot), 2D metrics
        NaN when no view was rendered. The mean follows `mean_metrics` (inf left out, with a warning).

    Raises:
        ValueError: the split has no frames, or `views` is negative.
    """
    if views is not None and views < 0:
        raise ValueError(f"views: must be >= 0 or None, got {views}")
    configs = dataset.configs(split)
    if not configs:
        raise ValueError(f"split: the dataset has no configurations in split {split!r}")
    frames = _frames_of(dataset, split)
    per_config: dict[str, dict[str, float]] = {}
    for config in _progress(sorted(configs), progress, len(configs)):
        mesh_out = out / "meshes" / f"c{int(config):03d}.ply" if out is not None and save_meshes else None
        per_config[str(config)] = evaluate_config(
            model,
            dataset,
            int(config),
            np.asarray(configs[config]),
            _pick_views(frames.get(int(config), []), views),
            resolution=resolution,
            n_points=n_points,
            mesh_out=mesh_out,
        )
    mean = mean_metrics(per_config)
    result = {"per_config": per_config, "mean": {k: mean.get(k, math.nan) for k in ALL_KEYS}}
    if out is not None:
        doc = {
            "per_config": {c: _finite_or_none(m) for c, m in per_config.items()},
            "mean": _finite_or_none(result["mean"]),
        }
        atomic_write_text(Path(out) / "metrics.json", json.dumps(doc, indent=2, allow_nan=False) + "\n")
    print(format_table(per_config, result["mean"]))
    return result


__all__ = ["MESH_KEYS", "SelfModelLike", "evaluate", "evaluate_config", "format_table"]
