"""How well a self-model explains observations of a robot: mask errors, the reference error they are
compared with, and the 3D metrics where ground-truth meshes exist.

The error of one image is a mask MSE at reduced resolution (cheap on a CPU), by one of two measures:

- "point" (the default): the model's mask rendered through every N-th pixel in each direction
  (`SelfModel.render_pixels`) against the ground-truth mask at those pixels, N = min(H, W) // 25 by
  default (about 25 x 25 points per image). A perfect model scores 0, so the error is the model's own.
- "block": what training stores: the ground-truth mask averaged over N x N blocks
  (`softnerf.data.blocks`) against the mask rendered through the blocks' centres, N = the model's
  `train.error_downsample`. A point sample of a block is not its average: that sampling error is a
  floor even a perfect model stays above, so this measure hardly sees a small damage.

An image's MSE is the sum of two parts, kept apart for detection: the *excess*, mean(max(pred - gt, 0)^2),
body the model predicts where the image shows none (a part lost), and the *missing*,
mean(max(gt - pred, 0)^2), body seen where the model predicts none (a part bent or added; also where a
model is short, as ours is at strong bends).

Cable lengths of a dataset are mapped into the model's command space first: by their position in the
dataset's own range ("range", the default: for the simulator, whose ranges have equal widths, the same
winch displacement from rest), or taken as they are ("none").
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from softnerf.data.blocks import block_average, block_centres
from softnerf.eval.metrics import mean_metrics, mesh_metrics
from softnerf.tasks.cables import from_unit, to_unit
from softnerf.utils import keep_denormals, pick_evenly

GRID_POINTS = 25  # the point measure's grid: about this many points along the shorter image side
CommandMapping = Literal["range", "none"]
Measure = Literal["point", "block"]
MEASURES = ("point", "block")


def check_measure(measure: str) -> None:
    """Raises ValueError for a measure other than "point" and "block"."""
    if measure not in MEASURES:
        raise ValueError(f"measure: expected 'point' or 'block', got {measure!r}")


def grid_pixels(height: int, width: int, n: int) -> torch.Tensor:
    """(h * w, 2) integer pixel coordinates (column, row) of every n-th pixel, starting at n // 2."""
    rows = torch.arange(n // 2, height, n, dtype=torch.float32)
    cols = torch.arange(n // 2, width, n, dtype=torch.float32)
    rr, cc = torch.meshgrid(rows, cols, indexing="ij")
    return torch.stack([cc.reshape(-1), rr.reshape(-1)], dim=-1)


def model_downsample(model: Any, default: int = 20) -> int:
    """N of the model's training (config.train.error_downsample), else `default`."""
    cfg = getattr(model, "config", None)
    return int(getattr(getattr(cfg, "train", None), "error_downsample", default))


def measure_n(measure: Measure, camera: Any, model: Any, downsample: int | None) -> int:
    """N of a measure for an image: `downsample` if given, else the measure's default (module docstring)."""
    if downsample is not None:
        if int(downsample) < 1:
            raise ValueError(f"downsample: must be >= 1, got {downsample}")
        return int(downsample)
    if measure == "block":
        return model_downsample(model)
    return max(1, min(int(camera.height), int(camera.width)) // GRID_POINTS)


def map_cable_lengths(
    lengths: np.ndarray, data_range: np.ndarray, model_range: np.ndarray, mode: CommandMapping = "range"
) -> np.ndarray:
    """Cable lengths of a dataset in the model's command space (module docstring)."""
    lengths = np.asarray(lengths, dtype=np.float64)
    if mode == "none":
        return lengths
    if mode != "range":
        raise ValueError(f"command_mapping: expected 'range' or 'none', got {mode!r}")
    return from_unit(to_unit(lengths, data_range), model_range)


def frame_mask_error_parts(
    model: Any,
    dataset: Any,
    frame: Any,
    cable_lengths: np.ndarray,
    measure: Measure = "point",
    downsample: int | None = None,
) -> tuple[float, float]:
    """(excess, missing) of one frame by a measure (module docstring); their sum is its mask MSE."""
    check_measure(measure)
    cam = frame.camera
    n = measure_n(measure, cam, model, downsample)
    gt_full = dataset.load_mask(frame)
    if measure == "point":
        pix = grid_pixels(cam.height, cam.width, n)
        gt = gt_full[pix[:, 1].long().numpy(), pix[:, 0].long().numpy()].astype(np.float64)
    else:
        pix = block_centres(cam.height, cam.width, n)
        gt = block_average(gt_full, n).numpy().reshape(-1).astype(np.float64)
    cables = torch.as_tensor(np.asarray(cable_lengths), dtype=torch.float32)
    with torch.no_grad():
        out = model.render_pixels(cam, cables, pix, with_rgb=False)
    diff = out["mask"].detach().float().cpu().numpy().reshape(-1).clip(0.0, 1.0) - gt
    return float(np.mean(np.maximum(diff, 0.0) ** 2)), float(np.mean(np.maximum(-diff, 0.0) ** 2))


def select_frames(
    dataset: Any,
    split: str | None = None,
    views: int | None = 8,
    max_configs: int | None = None,
    seed: int = 0,
) -> list[Any]:
    """Frames with masks of one split (None: all), at most `views` per configuration (evenly spaced over
    its views) of at most `max_configs` configurations (a seeded random subset)."""
    frames = [f for f in dataset.frames if f.mask_path is not None and (split is None or f.split == split)]
    by_config: dict[int, list[Any]] = {}
    for f in frames:
        by_config.setdefault(int(f.config), []).append(f)
    configs = sorted(by_config)
    if max_configs is not None and len(configs) > max_configs:
        rng = np.random.default_rng(seed)
        configs = sorted(rng.choice(configs, size=max_configs, replace=False).tolist())
    out: list[Any] = []
    for c in configs:
        fs = by_config[c]
        if views is not None:
            fs = [fs[i] for i in pick_evenly(range(len(fs)), views)]
        out += fs
    return out


def mask_errors(
    model: Any,
    dataset: Any,
    frames: list[Any],
    measure: Measure = "point",
    downsample: int | None = None,
    command_mapping: CommandMapping = "range",
    progress: bool = False,
    parts: bool = False,
) -> dict[int, list[Any]]:
    """Per configuration, the mask MSE of each of `frames` (cable lengths mapped to the model); with
    `parts`, its (excess, missing) instead."""
    model_range = np.asarray(model.cable_length_range)
    out: dict[int, list[Any]] = {}
    for f in tqdm(frames, desc="masks", unit="view", disable=not progress):
        cables = map_cable_lengths(f.cable_lengths, dataset.cable_length_range, model_range, command_mapping)
        err = frame_mask_error_parts(model, dataset, f, cables, measure, downsample)
        out.setdefault(int(f.config), []).append(err if parts else sum(err))
    return out


def mean_error(errors: dict[int, list[Any]]) -> Any:
    """The mean over all images of `mask_errors`' result: a float, or (excess, missing) for its parts."""
    values = np.asarray([e for v in errors.values() for e in v], dtype=np.float64)
    if values.ndim == 1:
        return float(values.mean())
    return float(values[:, 0].mean()), float(values[:, 1].mean())


def heldout_split(dataset: Any) -> str:
    """The split a model's reference error is measured on: its dataset's held-out configurations ("test",
    the motions it was not fitted to, as new data will be) where there are some with masks, else
    "train"."""
    return "test" if any(f.split == "test" and f.mask_path is not None for f in dataset.frames) else "train"


def _stored_record(model: Any, measure: Measure, downsample: int | None) -> dict[str, Any]:
    """model.meta["detection_reference"] (`store_reference`) if it was measured this way, else {}."""
    rec = (getattr(model, "meta", None) or {}).get("detection_reference") or {}
    return rec if rec.get("measure") == measure and rec.get("downsample") == downsample else {}


def stored_reference(model: Any, measure: Measure = "point", downsample: int | None = None) -> float | None:
    """The model's own error on its original data stored in `model.meta` for this measure, or None:
    meta["detection_reference"] (`store_reference`), or for "block" at the training's N the error
    stored at the end of training (meta["train_error"]["mask_mse_down"])."""
    rec = _stored_record(model, measure, downsample)
    if rec.get("error") is not None:
        return float(rec["error"])
    if measure == "block" and downsample in (None, model_downsample(model)):
        value = (getattr(model, "meta", None) or {}).get("train_error", {}).get("mask_mse_down")
        if value is not None and math.isfinite(float(value)):
            return float(value)
    return None


def stored_reference_parts(
    model: Any, measure: Measure = "point", downsample: int | None = None
) -> tuple[float, float] | None:
    """The (excess, missing) of `stored_reference`, where `store_reference` kept them; else None."""
    parts = _stored_record(model, measure, downsample).get("parts")
    return None if parts is None else (float(parts[0]), float(parts[1]))


def reference_error(
    model: Any,
    reference: Any,
    split: str | None = None,
    views: int | None = 4,
    max_configs: int | None = 32,
    measure: Measure = "point",
    downsample: int | None = None,
    command_mapping: CommandMapping = "range",
    progress: bool = False,
    parts: bool = False,
) -> Any:
    """The model's mean mask MSE on a reference dataset (its original data) by the detection measure, on
    `split` (None: `heldout_split`); with `parts`, (excess, missing)."""
    split = heldout_split(reference) if split is None else split
    frames = select_frames(reference, split, views, max_configs)
    if not frames:
        raise ValueError(f"{reference.root}: no frames with masks in split {split!r} for the reference error")
    errors = mask_errors(model, reference, frames, measure, downsample, command_mapping, progress, parts)
    return mean_error(errors)


def store_reference(
    model: Any,
    error: Any,
    measure: Measure = "point",
    downsample: int | None = None,
    data: str | Path = "",
    split: str | None = None,
) -> None:
    """Keep a reference error measured on the model's original data (`reference_error`, on the split
    `split` of the dataset `data`, recorded as given; a float, or its (excess, missing) parts) in
    model.meta["detection_reference"]; later `detect(model, new, reference=None)` uses it. Save the model
    to keep it on disk."""
    values = np.atleast_1d(np.asarray(error, dtype=np.float64)).reshape(-1)
    if values.size not in (1, 2):
        raise ValueError(f"error: expected an error or an (excess, missing) pair, got {error!r}")
    parts = None if values.size == 1 else [float(values[0]), float(values[1])]
    model.meta["detection_reference"] = {
        "measure": measure,
        "downsample": downsample,
        "error": float(values.sum()),
        "parts": parts,
        "data": str(data),
        "split": split,
    }


def shape_metrics(
    model: Any,
    dataset: Any,
    configs: list[int],
    resolution: int = 128,
    n_points: int = 20_000,
    command_mapping: CommandMapping = "range",
) -> dict[str, Any]:
    """Mean Table I metrics (softnerf.eval.metrics.mesh_metrics) of the model's meshes against the
    dataset's ground-truth meshes over `configs` (those with a mesh); {} if none has one."""
    per: dict[str, dict[str, float]] = {}
    lengths = dataset.configs()
    for c in configs:
        path = dataset.mesh_path(c)
        if path is None or c not in lengths:
            continue
        gt = trimesh.load(path, force="mesh", process=False)
        cables = map_cable_lengths(
            lengths[c], dataset.cable_length_range, model.cable_length_range, command_mapping
        )
        pred = model.mesh(cables, resolution=resolution)
        with keep_denormals():
            per[str(c)] = mesh_metrics(pred, gt, n_points=n_points)
    if not per:
        return {}
    return {"mean": mean_metrics(per), "per_config": per, "resolution": resolution, "points": n_points}
