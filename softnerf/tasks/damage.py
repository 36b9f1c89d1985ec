"""Damage detection and recovery (Sec. III-C of the paper) on a self-model.

Detection. The model predicts the robot masks of new observations; their error is compared with the
model's own error on its original data:

    ratio = new error / reference error;   damaged  <=>  ratio > threshold (default 1.5)

The error of one image is a mask MSE at reduced resolution (cheap on a CPU; `views` and
`max_configs` bound the number of images further). Two measures:

- "point" (the default): the model's mask rendered through the centres of every N-th pixel in each
  direction (`SelfModel.render_pixels`) against the ground-truth mask at those same pixels. N is
  chosen per image for a grid of about 25 x 25 points (N = min(H, W) // 25: 8 at 200 px, 52 at
  1300 px), or given. A perfect model scores 0, so the error is the model's own.
- "block": what training stores (`softnerf.train.trainer.training_summary`): the ground-truth mask
  averaged over N x N blocks against the mask rendered through the blocks' centres, N = the model's
  `train.error_downsample` (20 in the paper and `fast`). It can use the error stored at the end of
  training as its reference, but it hardly sees a small damage: a point sample of a block is not its
  average, and that sampling error is a floor that even a perfect model cannot go below.

Measured with stand-in models whose masks are ray-cast from the simulator's own surface with the
radius 10, 20, 30 % too large (a model error of 0.0024-0.0074 MSE), on 200 px images (6 configurations,
8 views), reference on another intact dataset, damage = the last 2 discs lost: point measure at
N = 8: fresh intact data ratio 0.79 / 1.04 / 0.92, damaged 3.11 / 2.20 / 1.56 (N = 4: fresh 1.11 /
1.05 / 1.04, damaged 3.43 / 2.05 / 1.61; 4 views instead of 8 change these by up to 0.2, 1.5 for the
first damaged one); block measure at N = 20: fresh 1.09 / 1.09 / 1.11, damaged 1.24 / 1.22 / 1.26
(blind). 25 x 25 points per image are nearly as sensitive as 50 x 50 at a quarter of the rays, which
matter: `SelfModel.render_pixels` renders a few hundred to a few thousand rays a second on a CPU.

The reference is the model's error on its original data by the same measure: computed on request on
the original dataset (its train split: what the model was fitted to), given as a number, or stored in
`model.meta` (`store_reference`; `recover` stores one for the recovered model; for "block", the
training's own value). Why a threshold of 1.5: between the ratios above on fresh data of the same
robot (0.8-1.1) and on the damaged one (1.56 and up). A trained model's error on new motions also
exceeds its training error by its generalisation gap (unseen cable lengths), which must stay below
50 % for the default to hold; a lost part of the body adds the whole missing silhouette and the
changed bending to every image, an MSE of about 0.004-0.005 on these images, so a model whose own
error is much larger than that cannot see the damage at all. `damage scenario` measures both on a
trained model. Detection needs masks only (a real robot has no ground-truth meshes); where the new
dataset holds ground-truth meshes the 3D metrics of Table I are reported too.

Commands. A damaged robot is driven by the same actuators: the new dataset's cable lengths are
mapped into the model's cable-length range by their position in the dataset's own range
(`command_mapping="range"`, the default: for the simulator, whose ranges have equal widths, this is
the same winch displacement from rest), or taken as they are (`"none"`).

Recovery keeps training the model on the new data's train split (the `Trainer`, all hash levels on,
NeuS annealing done, error-guided sampling from the start: the model is past its coarse phase),
evaluating on the held-out part every `eval_every` iterations.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from softnerf.utils import atomic_write, atomic_write_text, denormals_flushed, keep_denormals  # noqa: F401

DEFAULT_THRESHOLD = 1.5
GRID_POINTS = 25  # the point measure's grid: about this many points along the shorter image side
CommandMapping = Literal["range", "none"]
Measure = Literal["point", "block"]
CURVE_FIELDS = [
    "iter",
    "seconds",
    "mask_mse",
    "ratio_to_reference",
    "accuracy_cm",
    "completeness_cm",
    "completion_ratio_2cm",
    "chamfer_l1_cm",
    "fscore_5mm",
]


# ----------------------------------------------------------------------------------------- masks
def grid_pixels(height: int, width: int, n: int) -> torch.Tensor:
    """(h * w, 2) integer pixel coordinates (column, row) of every n-th pixel, starting at n // 2."""
    rows = torch.arange(n // 2, height, n, dtype=torch.float32)
    cols = torch.arange(n // 2, width, n, dtype=torch.float32)
    rr, cc = torch.meshgrid(rows, cols, indexing="ij")
    return torch.stack([cc.reshape(-1), rr.reshape(-1)], dim=-1)


def block_pixels(height: int, width: int, n: int) -> torch.Tensor:
    """(h * w, 2) pixel coordinates (column, row) of the centres of the N x N blocks of an image, h =
    ceil(H / N), w = ceil(W / N), such that the ray generator's +0.5 lands on the block centre."""
    h, w = math.ceil(height / n), math.ceil(width / n)
    rows = torch.arange(h, dtype=torch.float32) * n + min(n, height) / 2 - 0.5
    cols = torch.arange(w, dtype=torch.float32) * n + min(n, width) / 2 - 0.5
    rr, cc = torch.meshgrid(rows.clamp(max=height - 1), cols.clamp(max=width - 1), indexing="ij")
    return torch.stack([cc.reshape(-1), rr.reshape(-1)], dim=-1)


def downsample_mask(mask: np.ndarray, n: int) -> np.ndarray:
    """(H, W) bool mask -> (ceil(H / N) * ceil(W / N),) block averages in [0, 1], row-major; a block at
    the border averages only its real pixels."""
    m = np.asarray(mask, dtype=np.float64)
    H, W = m.shape
    h, w = math.ceil(H / n), math.ceil(W / n)
    padded = np.zeros((h * n, w * n))
    ones = np.zeros((h * n, w * n))
    padded[:H, :W] = m
    ones[:H, :W] = 1.0
    s = padded.reshape(h, n, w, n).sum(axis=(1, 3))
    c = ones.reshape(h, n, w, n).sum(axis=(1, 3))
    return (s / c).reshape(-1)


def measure_n(measure: Measure, camera: Any, model: Any, downsample: int | None) -> int:
    """N of a measure for an image (module docstring)."""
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
    """Cable lengths of a dataset in the model's command space (module docstring, "Commands")."""
    lengths = np.asarray(lengths, dtype=np.float64)
    if mode == "none":
        return lengths
    if mode != "range":
        raise ValueError(f"command_mapping: expected 'range' or 'none', got {mode!r}")
    d = np.asarray(data_range, dtype=np.float64)
    m = np.asarray(model_range, dtype=np.float64)
    span = np.where(d[:, 1] > d[:, 0], d[:, 1] - d[:, 0], 1.0)
    return m[:, 0] + (lengths - d[:, 0]) / span * (m[:, 1] - m[:, 0])


def frame_mask_error(
    model: Any,
    dataset: Any,
    frame: Any,
    cable_lengths: np.ndarray,
    measure: Measure = "point",
    downsample: int | None = None,
) -> float:
    """Mask MSE of one frame by a measure (module docstring)."""
    if measure not in ("point", "block"):
        raise ValueError(f"measure: expected 'point' or 'block', got {measure!r}")
    cam = frame.camera
    n = measure_n(measure, cam, model, downsample)
    gt_full = dataset.load_mask(frame)
    if measure == "point":
        pix = grid_pixels(cam.height, cam.width, n)
        gt = gt_full[pix[:, 1].long().numpy(), pix[:, 0].long().numpy()].astype(np.float64)
    else:
        pix = block_pixels(cam.height, cam.width, n)
        gt = downsample_mask(gt_full, n)
    device = getattr(model, "device", torch.device("cpu"))
    cables = torch.as_tensor(np.asarray(cable_lengths), dtype=torch.float32, device=device)
    with torch.no_grad():
        out = model.render_pixels(cam, cables, pix.to(device), with_rgb=False)
    pred = out["mask"].detach().float().cpu().numpy().reshape(-1).clip(0.0, 1.0)
    return float(np.mean((pred - gt) ** 2))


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
        if views is not None and views < len(fs):
            idx = np.unique(np.linspace(0, len(fs) - 1, views).round().astype(int))
            fs = [fs[i] for i in idx]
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
) -> dict[int, list[float]]:
    """Per configuration, the mask MSE of each of `frames` (cable lengths mapped to the model)."""
    from tqdm import tqdm

    model_range = np.asarray(model.cable_length_range)
    out: dict[int, list[float]] = {}
    for f in tqdm(frames, desc="masks", unit="view", disable=not progress):
        cables = map_cable_lengths(f.cable_lengths, dataset.cable_length_range, model_range, command_mapping)
        out.setdefault(int(f.config), []).append(
            frame_mask_error(model, dataset, f, cables, measure, downsample)
        )
    return out


def _mean(errs: dict[int, list[float]]) -> float:
    return float(np.mean([e for v in errs.values() for e in v]))


def model_downsample(model: Any, default: int = 20) -> int:
    """N of the model's training (config.train.error_downsample), else `default`."""
    cfg = getattr(model, "config", None)
    return int(getattr(getattr(cfg, "train", None), "error_downsample", default))


def stored_reference(model: Any, measure: Measure = "point", downsample: int | None = None) -> float | None:
    """The model's own error on its original data stored in `model.meta` for this measure, or None:
    meta["detection_reference"] (`store_reference`), or for "block" at the training's N the error
    stored at the end of training (meta["train_error"]["mask_mse_down"])."""
    meta = getattr(model, "meta", None) or {}
    rec = meta.get("detection_reference") or {}
    if rec.get("measure") == measure and rec.get("downsample") == downsample and rec.get("error") is not None:
        return float(rec["error"])
    if measure == "block" and downsample in (None, model_downsample(model)):
        value = meta.get("train_error", {}).get("mask_mse_down")
        if value is not None and math.isfinite(float(value)):
            return float(value)
    return None


def reference_error(
    model: Any,
    reference: Any,
    split: str = "train",
    views: int | None = 4,
    max_configs: int | None = 32,
    measure: Measure = "point",
    downsample: int | None = None,
    command_mapping: CommandMapping = "range",
    progress: bool = False,
) -> float:
    """The model's mean mask MSE on a reference dataset (its original data), by the detection measure."""
    frames = select_frames(reference, split, views, max_configs)
    if not frames:
        raise ValueError(f"{reference.root}: no frames with masks in split {split!r} for the reference error")
    return _mean(mask_errors(model, reference, frames, measure, downsample, command_mapping, progress))


def store_reference(
    model: Any,
    reference: Any,
    split: str = "train",
    views: int | None = 4,
    max_configs: int | None = 32,
    measure: Measure = "point",
    downsample: int | None = None,
    command_mapping: CommandMapping = "range",
) -> float:
    """Compute the reference error on `reference` and keep it in model.meta["detection_reference"]
    (save the model to keep it on disk); later `detect(model, new, reference=None)` uses it."""
    err = reference_error(model, reference, split, views, max_configs, measure, downsample, command_mapping)
    model.meta["detection_reference"] = {
        "measure": measure,
        "downsample": downsample,
        "error": err,
        "data": str(reference.root),
        "split": split,
    }
    return err


# ----------------------------------------------------------------------------------------- 3D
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
    import trimesh

    from softnerf.eval.metrics import mean_metrics, mesh_metrics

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


# ----------------------------------------------------------------------------------------- detection
@dataclass
class DetectionReport:
    """The outcome of `detect`.

    Attributes:
        damaged: the verdict, ratio > threshold.
        new_error: mean mask MSE of the model on the new observations.
        reference_error: the model's own error on its original data, by the same measure.
        ratio: new_error / reference_error.
        threshold: the ratio above which damage is declared.
        reference_source: "model.meta", "given" or "computed: <dataset> (<split>)".
        measure: "point" or "block" (module docstring); downsample: N (None: per image, automatic).
        frames: images compared; configs: their configurations.
        per_config: configuration id -> mean error of its images.
        flagged_share: share of configurations whose own ratio exceeds the threshold.
        command_mapping: how the new cable lengths were mapped into the model's range.
        shape: 3D metrics (softnerf.eval.metrics) on configurations with ground-truth meshes, or {}.
        seconds: wall time.
        data: the new dataset's folder.
    """

    damaged: bool
    new_error: float
    reference_error: float
    ratio: float
    threshold: float
    reference_source: str
    measure: str
    downsample: int | None
    frames: int
    configs: int
    per_config: dict[int, float]
    flagged_share: float
    command_mapping: str
    shape: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    data: str = ""

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["per_config"] = {str(k): v for k, v in self.per_config.items()}
        return finite_json(d)

    def summary(self) -> str:
        """One paragraph for the terminal."""
        verdict = "DAMAGE DETECTED" if self.damaged else "no damage detected"
        n = "auto" if self.downsample is None else self.downsample
        text = (
            f"{verdict}: mask MSE ({self.measure} measure, N={n}) on {self.frames} new images of "
            f"{self.configs} configurations {self.new_error:.5f} vs reference {self.reference_error:.5f} "
            f"({self.reference_source}); ratio {self.ratio:.2f} (threshold {self.threshold:.2f}); "
            f"{100 * self.flagged_share:.0f} % of configurations above it"
        )
        if self.shape:
            m = self.shape["mean"]
            text += (
                f"; 3D on {len(self.shape['per_config'])} configurations: "
                f"chamfer {m['chamfer_l1_cm']:.3f} cm, completion ratio {m['completion_ratio_2cm']:.1f} %"
            )
        return text


def finite_json(value: Any) -> Any:
    """inf / NaN -> None, recursively (strict JSON)."""
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def detect(
    model: Any,
    dataset: Any,
    reference: Any = None,
    threshold: float = DEFAULT_THRESHOLD,
    views: int | None = 4,
    max_configs: int | None = 32,
    split: str | None = None,
    reference_split: str = "train",
    measure: Measure = "point",
    downsample: int | None = None,
    mesh_configs: int = 3,
    mesh_resolution: int = 128,
    command_mapping: CommandMapping = "range",
    progress: bool = False,
) -> DetectionReport:
    """Does the robot of `dataset` still match the model? (module docstring)

    Args:
        model: a self-model (`SelfModel`, or anything with `render_pixels`, `cable_length_range`, and for
            the 3D metrics `mesh`).
        dataset: the new observations (`softnerf.data.Dataset`).
        reference: the model's own error on its original data: None: stored in `model.meta` for this
            measure (`stored_reference`); a number: measured before by this measure; or the original
            dataset (a `Dataset`), on which it is computed now.
        threshold: damage is declared when new error / reference error exceeds it.
        views: images per configuration (evenly spaced over its views); None: all.
        max_configs: configurations of the new dataset (a seeded random subset; the reference dataset's
            too); None: all.
        split: which frames of the new dataset (None: all of them).
        reference_split: the split of a reference dataset (default "train": what the model was fitted to).
        measure: "point" (default) or "block" (module docstring).
        downsample: N (default: point: about 25 x 25 points per image; block: the model's training N).
        mesh_configs: configurations with ground-truth meshes on which the 3D metrics are computed (0: none).
        mesh_resolution: grid points per axis of the predicted meshes.
        command_mapping: "range" or "none" (module docstring).
        progress: show progress bars.

    Raises:
        ValueError: no reference available, no frames, or a bad threshold or measure.
    """
    t0 = time.perf_counter()
    if not threshold > 0:
        raise ValueError(f"threshold: must be > 0, got {threshold}")
    if measure not in ("point", "block"):
        raise ValueError(f"measure: expected 'point' or 'block', got {measure!r}")
    if reference is None:
        ref = stored_reference(model, measure, downsample)
        if ref is None:
            raise ValueError(
                f"model.meta: no reference error stored for the {measure!r} measure (N={downsample}); pass "
                "the original dataset as reference (softnerf damage detect --reference DATA)"
                + ("" if measure == "block" else ", or use the training's own with measure='block'")
            )
        source = "model.meta"
    elif isinstance(reference, int | float):
        ref, source = float(reference), "given"
        if not (math.isfinite(ref) and ref >= 0):
            raise ValueError(f"reference: a reference error must be a finite number >= 0, got {reference}")
    else:
        ref = reference_error(
            model,
            reference,
            reference_split,
            views,
            max_configs,
            measure,
            downsample,
            command_mapping,
            progress,
        )
        source = f"computed: {reference.root} ({reference_split})"
    frames = select_frames(dataset, split, views, max_configs)
    if not frames:
        raise ValueError(f"{dataset.root}: no frames with masks" + (f" in split {split!r}" if split else ""))
    errs = mask_errors(model, dataset, frames, measure, downsample, command_mapping, progress)
    new = _mean(errs)
    per_config = {c: float(np.mean(v)) for c, v in errs.items()}
    ratio = new / ref if ref > 0 else (math.inf if new > 0 else 1.0)
    flagged = float(np.mean([(v / ref if ref > 0 else math.inf) > threshold for v in per_config.values()]))
    shape: dict[str, Any] = {}
    if mesh_configs > 0 and hasattr(model, "mesh"):
        with_mesh = [c for c in sorted(per_config) if dataset.mesh_path(c) is not None][:mesh_configs]
        shape = shape_metrics(model, dataset, with_mesh, mesh_resolution, command_mapping=command_mapping)
    return DetectionReport(
        damaged=bool(ratio > threshold),
        new_error=new,
        reference_error=ref,
        ratio=ratio,
        threshold=threshold,
        reference_source=source,
        measure=measure,
        downsample=downsample,
        frames=len(frames),
        configs=len(per_config),
        per_config=per_config,
        flagged_share=flagged,
        command_mapping=command_mapping,
        shape=shape,
        seconds=time.perf_counter() - t0,
        data=str(dataset.root),
    )


# ----------------------------------------------------------------------------------------- recovery
def commands_in_model_space(
    dataset: Any,
    model: Any,
    command_mapping: CommandMapping = "range",
    heldout_fraction: float = 0.2,
    seed: int = 0,
) -> Any:
    """A copy of `dataset` (in memory; the files are shared) whose frames' cable lengths are mapped into
    the model's range, with a held-out test split: the dataset's own, else `heldout_fraction` of its
    configurations (seeded)."""
    model_range = np.asarray(model.cable_length_range, dtype=np.float64)
    test_configs = {int(f.config) for f in dataset.frames if f.split == "test"}
    if not test_configs:
        configs = sorted({int(f.config) for f in dataset.frames})
        k = int(round(heldout_fraction * len(configs)))
        if len(configs) < 2 or k < 1:
            raise ValueError(
                f"{dataset.root}: no test split and too few configurations ({len(configs)}) to hold some out"
            )
        rng = np.random.default_rng(seed)
        test_configs = set(rng.choice(configs, size=min(k, len(configs) - 1), replace=False).tolist())
    frames = []
    for f in dataset.frames:
        split = "test" if int(f.config) in test_configs else ("train" if f.split == "test" else f.split)
        cables = map_cable_lengths(f.cable_lengths, dataset.cable_length_range, model_range, command_mapping)
        frames.append(dataclasses.replace(f, cable_lengths=cables, split=split))
    if not any(f.split == "train" for f in frames):
        raise ValueError(f"{dataset.root}: no training frames left after holding out the test configurations")
    return dataclasses.replace(dataset, frames=frames, cable_length_range=model_range)


def recovery_config(model: Any, iters: int, lr_scale: float = 1.0, seed: int = 0, config: Any = None) -> Any:
    """The training config of a recovery: the model's own, continued (all hash levels on, NeuS
    annealing finished, error-guided sampling from the first iteration), for `iters` iterations."""
    cfg = copy.deepcopy(config if config is not None else model.config)
    t = cfg.train
    t.iters = int(iters)
    t.progressive_levels = False
    t.cos_anneal_iters = 1
    t.coarse_iters = 0
    t.warmup_iters = min(t.warmup_iters, max(1, iters // 20))
    t.lr *= lr_scale
    t.lr_mlp *= lr_scale
    t.seed = seed
    return cfg


@dataclass
class RecoveryResult:
    """The outcome of `recover`: the recovered model, the error curve (one row per evaluation, fields
    of CURVE_FIELDS), and the files written (model.pt, curve.csv, curve.png, recovery.json)."""

    model: Any
    curve: list[dict[str, float]]
    out: Path
    summary: dict[str, Any]


def _curve_row(
    model: Any,
    data: Any,
    frames: list[Any],
    measure: Measure,
    downsample: int | None,
    mesh_ids: list[int],
    mesh_resolution: int,
    ref: float | None,
) -> dict[str, float]:
    err = _mean(mask_errors(model, data, frames, measure, downsample, command_mapping="none"))
    row = {k: math.nan for k in CURVE_FIELDS}
    row["mask_mse"] = err
    row["ratio_to_reference"] = err / ref if ref else math.nan
    if mesh_ids:
        shape = shape_metrics(model, data, mesh_ids, mesh_resolution, command_mapping="none")
        if shape:
            row.update({k: v for k, v in shape["mean"].items() if k in CURVE_FIELDS})
    return row


def _write_curve(out: Path, curve: list[dict[str, float]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CURVE_FIELDS)
    writer.writeheader()
    for row in curve:
        writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})
    atomic_write_text(out / "curve.csv", buf.getvalue())


def plot_curve(
    path: Path, curve: list[dict[str, float]], reference: float | None = None, title: str = ""
) -> None:
    """The held-out error against recovery iterations (mask MSE, and chamfer where measured); PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iter"] for r in curve]
    has_3d = any(math.isfinite(r.get("chamfer_l1_cm", math.nan)) for r in curve)
    fig, axes = plt.subplots(1, 2 if has_3d else 1, figsize=(9 if has_3d else 5, 3.6), squeeze=False)
    ax = axes[0, 0]
    ax.plot(it, [r["mask_mse"] for r in curve], "o-", label="held-out damaged data")
    if reference:
        ax.axhline(reference, color="gray", ls="--", label="model's original error")
    ax.set_xlabel("recovery iteration")
    ax.set_ylabel("mask MSE")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if has_3d:
        ax = axes[0, 1]
        ax.plot(it, [r["chamfer_l1_cm"] for r in curve], "o-", color="C1")
        ax.set_xlabel("recovery iteration")
        ax.set_ylabel("Chamfer-L1 (cm), held-out")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    atomic_write(Path(path), lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def recover(
    model: Any,
    dataset: Any,
    out: str | Path,
    iters: int = 5000,
    eval_every: int = 1000,
    config: Any = None,
    lr_scale: float = 1.0,
    eval_views: int | None = 4,
    eval_max_configs: int | None = 16,
    reference_views: int | None = 4,
    mesh_configs: int = 2,
    mesh_resolution: int = 96,
    reference: float | None = None,
    measure: Measure = "point",
    downsample: int | None = None,
    command_mapping: CommandMapping = "range",
    heldout_fraction: float = 0.2,
    device: str = "auto",
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
) -> RecoveryResult:
    """Keep training `model` on the new (damaged) robot's data and track the held-out error.

    Args:
        model: the self-model to recover (`SelfModel`); it is copied, the original is not changed.
        dataset: the new robot's data (random motions of the damaged robot); its train split is trained on,
            its test split (or `heldout_fraction` of its configurations) evaluated.
        out: the folder written: model.pt (the recovered model), curve.csv, curve.png, recovery.json.
        iters: recovery iterations (the paper shows 5,000).
        eval_every: iterations between evaluations (the paper: 1,000); also evaluated before the first.
        config: training config (default: the model's own, see `recovery_config`).
        lr_scale: scales both learning rates of the config.
        eval_views, eval_max_configs: held-out images per configuration and configurations evaluated.
        reference_views: images per training configuration (of at most eval_max_configs) on which the
            recovered model's own error is measured and stored as its detection reference.
        mesh_configs: held-out configurations with ground-truth meshes for the 3D metrics (0: none).
        mesh_resolution: grid points per axis of those meshes.
        reference: the error to plot as the model's original error (e.g. `DetectionReport.reference_error`).
        measure, downsample: the mask measure of the curve (module docstring).
        command_mapping: "range" or "none" (module docstring).
        heldout_fraction: share of configurations held out when the dataset has no test split.
        device: auto, cpu or cuda.
        seed: seeds the held-out choice and the training order.
        overwrite: allow an existing non-empty `out`.
        progress: progress bars.

    The recovered model's meta gets "detection_reference": its error on the new training data by the
    measure, so that `detect(recovered, later_data)` needs no reference dataset.

    Raises:
        FileExistsError: `out` exists and is not empty (without overwrite).
        ValueError: bad iteration counts or a dataset without training frames.
    """
    from softnerf.train.trainer import Trainer

    out = Path(out)
    if iters < 1 or eval_every < 1:
        raise ValueError(f"iters, eval_every: must be >= 1, got {iters}, {eval_every}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise FileExistsError(
            f"{out}: exists and is not empty; pass --overwrite (overwrite=True) or another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    work = type(model).from_checkpoint(model.checkpoint(), device=device, source="recover")
    data = commands_in_model_space(dataset, work, command_mapping, heldout_fraction, seed)
    cfg = recovery_config(work, iters, lr_scale, seed, config)
    eval_frames = select_frames(data, "test", eval_views, eval_max_configs, seed)
    mesh_ids = [c for c in sorted({int(f.config) for f in eval_frames}) if data.mesh_path(c) is not None]
    mesh_ids = mesh_ids[:mesh_configs]
    trainer = Trainer(cfg, data, out=None, device=device, model=work, progress=progress)

    curve: list[dict[str, float]] = []

    def evaluate_now() -> None:
        m = trainer.model
        row = _curve_row(m, data, eval_frames, measure, downsample, mesh_ids, mesh_resolution, reference)
        row.update({"iter": trainer.iteration, "seconds": round(trainer.elapsed, 2)})
        curve.append(row)
        _write_curve(out, curve)

    evaluate_now()
    while trainer.iteration < iters:
        trainer.train(iters=min(iters, trainer.iteration + eval_every))
        evaluate_now()
    recovered = trainer.model
    recovered.meta = dict(recovered.meta)
    store_reference(
        recovered, data, "train", reference_views, 64, measure, downsample, command_mapping="none"
    )
    recovered.meta["detection_reference"]["data"] = str(dataset.root)
    recovered.meta["recovery"] = {
        "data": str(dataset.root),
        "iterations": trainer.iteration,
        "train_seconds": round(trainer.elapsed, 2),
        "command_mapping": command_mapping,
        "original_meta": {k: v for k, v in model.meta.items() if k != "recovery"},
    }
    plot_curve(out / "curve.png", curve, reference, title=f"recovery on {Path(dataset.root).name}")
    summary = {
        "data": str(dataset.root),
        "iterations": trainer.iteration,
        "seconds": round(time.perf_counter() - t_start, 2),
        "train_seconds": round(trainer.elapsed, 2),
        "eval_images": len(eval_frames),
        "eval_configs": len({int(f.config) for f in eval_frames}),
        "mesh_configs": mesh_ids,
        "measure": measure,
        "downsample": downsample,
        "reference_error": reference,
        "before": curve[0],
        "after": curve[-1],
        "recovered_reference_error": recovered.meta["detection_reference"]["error"],
        "model": str(out / "model.pt"),
    }
    record = finite_json({"summary": summary, "curve": curve})
    atomic_write_text(out / "recovery.json", json.dumps(record, indent=2))
    recovered.save(out / "model.pt")
    return RecoveryResult(recovered, curve, out, summary)


# ----------------------------------------------------------------------------------------- scenario
def _simulated_like(
    intact: Any, out: Path, damage: int, seed: int, sizes: dict[str, Any], progress: bool
) -> Any:
    """A dataset simulated with the intact dataset's settings (sizes overridable), reused if present."""
    from softnerf.data import load_dataset, simulate_dataset
    from softnerf.robot import TrunkSpec

    if (out / "transforms.json").is_file():
        return load_dataset(out)
    sim = dict(intact.meta.get("simulation", {}))
    kw = {k: sim.get(k) for k in ("configs", "views", "resolution", "test_configs")}
    kw.update({k: v for k, v in sizes.items() if v is not None})
    if any(v is None for v in kw.values()):
        raise ValueError(
            f"{intact.root / 'transforms.json'}: simulation: missing (not a simulated dataset?); "
            "the scenario needs the settings that made it"
        )
    spec = None
    if intact.robot:
        spec = TrunkSpec.from_dict(intact.robot, source=str(intact.root / "robot.json")).intact()
    preset = str(sim.get("preset", "default"))
    simulate_dataset(out, preset=preset, seed=seed, damage=damage, progress=progress, spec=spec, **kw)
    return load_dataset(out)


def run_scenario(
    run: str | Path,
    intact_data: str | Path,
    out: str | Path,
    damage: int = 2,
    iters: int = 5000,
    eval_every: int = 1000,
    threshold: float = DEFAULT_THRESHOLD,
    views: int | None = 4,
    max_configs: int | None = 32,
    configs: int | None = None,
    new_views: int | None = None,
    resolution: int | None = None,
    test_configs: int | None = None,
    seed: int = 1,
    downsample: int | None = None,
    mesh_configs: int = 3,
    mesh_resolution: int = 128,
    device: str = "auto",
    progress: bool = True,
) -> dict[str, Any]:
    """The paper's damage experiment on the simulator, end to end.

    With the model of the intact trunk (`run`, trained on `intact_data`): simulate fresh data of the
    intact trunk and data of the trunk without its last `damage` discs (out/data_fresh, out/data_damaged;
    the intact dataset's settings, new seed; reused if present), detect on both with the point measure
    (reference: the model's error on the intact training data) and with the block measure against the
    error stored at the end of training, recover on the damaged data (out/recovered), detect again with
    the recovered model on the damaged robot's held-out configurations, and report margins and the 3D
    metrics on those configurations before and after. Writes out/scenario.json and out/scenario.md.
    """
    from softnerf.data import load_dataset
    from softnerf.model.selfmodel import SelfModel

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = SelfModel.load(run, device=device)
    intact = load_dataset(intact_data)
    sizes = {"configs": configs, "views": new_views, "resolution": resolution, "test_configs": test_configs}
    fresh = _simulated_like(intact, out / "data_fresh", 0, seed, sizes, progress)
    damaged = _simulated_like(intact, out / "data_damaged", damage, seed, sizes, progress)

    ref = reference_error(model, intact, "train", views, max_configs, "point", downsample, "range", progress)
    kw: dict[str, Any] = dict(
        threshold=threshold, views=views, max_configs=max_configs, downsample=downsample, progress=progress
    )
    det_fresh = detect(model, fresh, reference=ref, mesh_configs=0, **kw)
    det_damaged = detect(model, damaged, reference=ref, mesh_configs=0, **kw)
    for d in (det_fresh, det_damaged):
        d.reference_source = f"computed: {intact.root} (train)"
    block: dict[str, Any] = {}
    stored = stored_reference(model, "block")
    if stored is not None:
        bkw = {**kw, "downsample": None}
        b_fresh = detect(model, fresh, reference=None, measure="block", mesh_configs=0, **bkw)
        b_damaged = detect(model, damaged, reference=None, measure="block", mesh_configs=0, **bkw)
        block = {
            "stored_reference_error": stored,
            "downsample": model_downsample(model),
            "fresh": {"error": b_fresh.new_error, "ratio": b_fresh.ratio, "flagged": b_fresh.damaged},
            "damaged": {"error": b_damaged.new_error, "ratio": b_damaged.ratio, "flagged": b_damaged.damaged},
        }

    test_ids = sorted(damaged.configs("test")) or sorted(damaged.configs())
    shape_ids = [c for c in test_ids if damaged.mesh_path(c) is not None][:mesh_configs]
    shape_before = shape_metrics(model, damaged, shape_ids, mesh_resolution) if shape_ids else {}

    rec = recover(
        model, damaged, out / "recovered", iters=iters, eval_every=eval_every, reference=ref,
        mesh_configs=min(2, mesh_configs), downsample=downsample, device=device, seed=seed, overwrite=True,
        progress=progress,
    )  # fmt: skip
    recovered = rec.model
    det_after = detect(
        recovered, damaged, reference=None, threshold=threshold, views=views, max_configs=max_configs,
        split="test", downsample=downsample, mesh_configs=0, progress=progress,
    )  # fmt: skip
    shape_after = shape_metrics(recovered, damaged, shape_ids, mesh_resolution) if shape_ids else {}

    report = {
        "run": str(run),
        "intact_data": str(intact.root),
        "damage": damage,
        "threshold": threshold,
        "measure": "point",
        "downsample": downsample,
        "reference_error": ref,
        "fresh": det_fresh.to_dict(),
        "damaged": det_damaged.to_dict(),
        "fresh_flagged": det_fresh.damaged,
        "damaged_flagged": det_damaged.damaged,
        "margin_damaged": det_damaged.ratio / threshold,
        "margin_fresh": threshold / det_fresh.ratio if det_fresh.ratio > 0 else math.inf,
        "block_measure": block,
        "recovery": rec.summary,
        "after_recovery": det_after.to_dict(),
        "shape_configs": shape_ids,
        "shape_before": shape_before.get("mean", {}),
        "shape_after": shape_after.get("mean", {}),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    report = finite_json(report)
    atomic_write_text(out / "scenario.json", json.dumps(report, indent=2))
    atomic_write_text(out / "scenario.md", scenario_markdown(report))
    return report


def scenario_markdown(r: dict[str, Any]) -> str:
    """A short markdown summary of a `run_scenario` report."""

    def f(v: Any, fmt: str = "{:.5f}") -> str:
        return "-" if v is None else fmt.format(v)

    n = "auto (about 25 x 25 points per image)" if r["downsample"] is None else r["downsample"]
    lines = [
        f"# Damage scenario: {r['damage']} terminal discs removed",
        "",
        f"Model: `{r['run']}`; intact data: `{r['intact_data']}`.",
        f"Point measure, N = {n}. Reference (the model's error on its intact training views): "
        f"{f(r['reference_error'])}. Threshold on the ratio: {r['threshold']:.2f}.",
        "",
        "| data | mask MSE | ratio | flagged | margin |",
        "|---|---|---|---|---|",
        f"| fresh intact | {f(r['fresh']['new_error'])} | {f(r['fresh']['ratio'], '{:.2f}')} | "
        f"{r['fresh_flagged']} | {f(r['margin_fresh'], '{:.2f}')} (threshold / ratio) |",
        f"| damaged | {f(r['damaged']['new_error'])} | {f(r['damaged']['ratio'], '{:.2f}')} | "
        f"{r['damaged_flagged']} | {f(r['margin_damaged'], '{:.2f}')} (ratio / threshold) |",
        "| damaged, after recovery (held out, vs its new own error) | "
        f"{f(r['after_recovery']['new_error'])} | {f(r['after_recovery']['ratio'], '{:.2f}')} | "
        f"{r['after_recovery']['damaged']} | |",
    ]
    b = r.get("block_measure") or {}
    if b:
        lines += [
            "",
            f"Block measure at 1/{b['downsample']} against the error stored at the end of training "
            f"({f(b['stored_reference_error'])}): fresh ratio {f(b['fresh']['ratio'], '{:.2f}')} "
            f"(flagged {b['fresh']['flagged']}), damaged ratio {f(b['damaged']['ratio'], '{:.2f}')} "
            f"(flagged {b['damaged']['flagged']}).",
        ]
    rec = r["recovery"]
    lines += [
        "",
        f"Recovery: {rec['iterations']} iterations in {rec['train_seconds']} s; held-out mask MSE "
        f"{f(rec['before']['mask_mse'])} -> {f(rec['after']['mask_mse'])} "
        "(curve: recovered/curve.csv, recovered/curve.png).",
    ]
    if r["shape_before"]:
        lines += [
            "",
            f"3D metrics on the damaged robot's held-out configurations {r['shape_configs']}:",
            "",
            "| model | accuracy cm | completeness cm | completion ratio 2 cm % | chamfer cm | F@5mm % |",
            "|---|---|---|---|---|---|",
        ]
        for name, m in (("before recovery", r["shape_before"]), ("after recovery", r["shape_after"])):
            lines.append(
                f"| {name} | {f(m.get('accuracy_cm'), '{:.3f}')} | {f(m.get('completeness_cm'), '{:.3f}')} | "
                f"{f(m.get('completion_ratio_2cm'), '{:.1f}')} | {f(m.get('chamfer_l1_cm'), '{:.3f}')} | "
                f"{f(m.get('fscore_5mm'), '{:.1f}')} |"
            )
    return "\n".join(lines) + "\n"


__all__ = [
    "CURVE_FIELDS",
    "DEFAULT_THRESHOLD",
    "DetectionReport",
    "RecoveryResult",
    "block_pixels",
    "commands_in_model_space",
    "detect",
    "downsample_mask",
    "finite_json",
    "frame_mask_error",
    "grid_pixels",
    "map_cable_lengths",
    "mask_errors",
    "measure_n",
    "model_downsample",
    "plot_curve",
    "recover",
    "recovery_config",
    "reference_error",
    "run_scenario",
    "scenario_markdown",
    "select_frames",
    "shape_metrics",
    "store_reference",
    "stored_reference",
]
