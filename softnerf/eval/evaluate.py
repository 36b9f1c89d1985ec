"""Evaluate a self-model on a dataset split: 3D metrics per configuration, mask metrics per view.

`metrics.json`:
```
{"per_config": {"<config id>": {<ALL_KEYS>: ..}, ...},
 "mean": {<ALL_KEYS>: ..}, "median": {..}, "worst": {..}, "worst_config": {<key>: "<config id>"}}
```
with the keys of `softnerf.eval.metrics.ALL_KEYS`: Table I (`accuracy_cm`, `completeness_cm`,
`completion_ratio_2cm` (gt -> pred, the paper's), `chamfer_l1_cm`), `completion_ratio_2cm_pred_to_gt`,
`fscore_1mm` / `_2mm` / `_5mm`, `p95_pred_to_gt_mm`, `p95_gt_to_pred_mm`, `tip_error_mm`, `tip_along_mm`,
`completeness_base_mm` / `_middle_mm` / `_last20_mm`, `mask_mse`, `mask_iou` (definitions in
`softnerf.eval.metrics` and docs/results/metrics.md). "worst" is the least of a ratio, the largest of an
error, the largest in magnitude of `tip_along_mm`. Ratios (completion ratios, F-scores, IoU) in percent,
distances in cm (Table I) or mm (the rest), mask MSE in [0, 1]. The file is strict JSON: inf (a failed
mesh) and NaN (not measured: no ground-truth mesh, or no views) are written as null; the returned dict
keeps them as floats.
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
    mesh_metrics,
    summary_metrics,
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


def _finite_or_none(metrics: dict[str, Any]) -> dict[str, Any]:
    """inf / NaN -> None (JSON null), so that metrics.json is strict JSON."""
    return {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in metrics.items()}


# (key, header, format) of the columns of `format_table` / `markdown_table`, in order
COLUMNS = (
    ("tip_error_mm", "tip mm", "{:.1f}"),
    ("tip_along_mm", "along mm", "{:+.1f}"),
    ("completeness_base_mm", "base mm", "{:.2f}"),
    ("completeness_middle_mm", "mid mm", "{:.2f}"),
    ("completeness_last20_mm", "last20% mm", "{:.2f}"),
    ("fscore_1mm", "F@1mm%", "{:.1f}"),
    ("fscore_2mm", "F@2mm%", "{:.1f}"),
    ("fscore_5mm", "F@5mm%", "{:.1f}"),
    ("p95_pred_to_gt_mm", "p95 p>g mm", "{:.2f}"),
    ("p95_gt_to_pred_mm", "p95 g>p mm", "{:.2f}"),
    ("accuracy_cm", "acc cm", "{:.3f}"),
    ("completeness_cm", "comp cm", "{:.3f}"),
    ("completion_ratio_2cm", "2cm g>p%", "{:.1f}"),
    ("completion_ratio_2cm_pred_to_gt", "2cm p>g%", "{:.1f}"),
    ("mask_mse", "maskMSE", "{:.5f}"),
    ("mask_iou", "IoU%", "{:.1f}"),
)


def _cell(v: float | None, fmt: str) -> str:
    if v is None or math.isnan(v):
        return "-"
    return "inf" if math.isinf(v) else fmt.format(v)


def sorted_configs(per_config: dict[str, dict[str, float]]) -> list[str]:
    """Configuration ids by tip error, worst first (a failed mesh, inf, first; not measured, NaN, last)."""

    def key(c: str) -> tuple[int, float, str]:
        v = per_config[c].get("tip_error_mm", math.nan)
        return (1, 0.0, c) if math.isnan(v) else (0, -v, c)

    return sorted(per_config, key=key)


def _rows(per_config: dict[str, dict[str, float]], summary: dict[str, dict[str, Any]]) -> list[list[str]]:
    """Cells of the table: the configurations by tip error (worst first), then mean, median and worst."""
    rows = [[c] + [_cell(per_config[c].get(k), f) for k, _, f in COLUMNS] for c in sorted_configs(per_config)]
    for name in ("mean", "median", "worst"):
        part = summary.get(name, {})
        rows.append([name] + [_cell(part.get(k), f) for k, _, f in COLUMNS])
    return rows


def _summary(per_config: dict[str, dict[str, float]], mean: dict[str, float] | None) -> dict[str, Any]:
    summary = summary_metrics(per_config) if per_config else {"mean": {}, "median": {}, "worst": {}}
    if mean is not None:
        summary["mean"] = mean
    return summary


def format_table(
    per_config: dict[str, dict[str, float]],
    mean: dict[str, float] | None = None,
    summary: dict[str, dict[str, Any]] | None = None,
) -> str:
    """A plain-text table: one row per configuration, sorted by tip error (worst first), then the mean,
    median and worst over the configurations (`summary_metrics`; `mean` replaces its mean if given)."""
    summary = _summary(per_config, mean) if summary is None else summary
    headers = ["config"] + [h for _, h, _ in COLUMNS]
    rows = _rows(per_config, summary)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))
    sep = "-" * len(line(headers))
    n = len(per_config)
    return "\n".join([line(headers), sep, *(line(r) for r in rows[:n]), sep, *(line(r) for r in rows[n:])])


def markdown_table(
    per_config: dict[str, dict[str, float]], summary: dict[str, dict[str, Any]] | None = None
) -> str:
    """The same table as `format_table`, as Markdown (for reports)."""
    summary = _summary(per_config, None) if summary is None else summary
    headers = ["config"] + [h for _, h, _ in COLUMNS]
    rows = _rows(per_config, summary)
    n = len(per_config)
    rows = rows[:n] + [[f"**{r[0]}**", *r[1:]] for r in rows[n:]]
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    return "\n".join(out + ["| " + " | ".join(r) + " |" for r in rows])


def tip_summary(summary: dict[str, dict[str, Any]]) -> str:
    """One line: the tip error's mean, median and worst (with its configuration)."""
    f = lambda v: _cell(v, "{:.1f}")
    worst_c = summary.get("worst_config", {}).get("tip_error_mm")
    return (
        f"tip error: mean {f(summary['mean'].get('tip_error_mm'))} mm, median "
        f"{f(summary['median'].get('tip_error_mm'))} mm, worst {f(summary['worst'].get('tip_error_mm'))} mm"
        + (f" (config {worst_c})" if worst_c is not None else "")
    )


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
        {"per_config": {str(config id): metrics}, "mean": metrics, "median": metrics, "worst": metrics,
        "worst_config": {key: config id}} with the keys of `ALL_KEYS`; 3D metrics are NaN for a
        configuration without a ground-truth mesh (a real robot), 2D metrics NaN when no view was
        rendered. The mean follows `mean_metrics` (inf left out, with a warning), median and worst
        `summary_metrics` (inf kept). Prints the table (`format_table`) and the tip error's summary.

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
    summary = summary_metrics(per_config)
    result: dict[str, dict[str, Any]] = {"per_config": per_config}
    for name in ("mean", "median", "worst"):
        result[name] = {k: summary[name].get(k, math.nan) for k in ALL_KEYS}
    result["worst_config"] = {k: summary["worst_config"].get(k) for k in ALL_KEYS}
    if out is not None:
        doc = {"per_config": {c: _finite_or_none(m) for c, m in per_config.items()}}
        doc.update(
            {name: _finite_or_none(result[name]) for name in ("mean", "median", "worst", "worst_config")}
        )
        atomic_write_text(Path(out) / "metrics.json", json.dumps(doc, indent=2, allow_nan=False) + "\n")
    print(format_table(per_config, summary=result))
    print(tip_summary(result))
    return result


__all__ = [
    "COLUMNS",
    "MESH_KEYS",
    "SelfModelLike",
    "evaluate",
    "evaluate_config",
    "format_table",
    "markdown_table",
    "sorted_configs",
    "tip_summary",
]
