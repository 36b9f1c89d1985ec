"""Damage recovery (Sec. III-C of the paper): keep training the self-model on the changed robot's data.

Recovery continues the model's own training (the `Trainer`) on the new data's train split, past its
coarse phase: all hash levels on, NeuS annealing done, error-guided sampling from the first iteration.
It evaluates on the held-out part every `eval_every` iterations and writes that error curve, and it
stores the recovered model's own error on those held-out configurations as its new detection reference.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softnerf.tasks.damage.measure import (
    CommandMapping,
    Measure,
    heldout_split,
    map_cable_lengths,
    mask_errors,
    mean_error,
    reference_error,
    select_frames,
    shape_metrics,
    store_reference,
)
from softnerf.train.trainer import Trainer
from softnerf.utils import atomic_write, atomic_write_text, write_json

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
    err = mean_error(mask_errors(model, data, frames, measure, downsample, command_mapping="none"))
    row = {k: math.nan for k in CURVE_FIELDS}
    row["mask_mse"] = err
    row["ratio_to_reference"] = err / ref if ref else math.nan
    if mesh_ids:
        shape = shape_metrics(model, data, mesh_ids, mesh_resolution, command_mapping="none")
        if shape:
            row.update({k: v for k, v in shape["mean"].items() if k in CURVE_FIELDS})
    return row


def write_curve(path: Path, curve: list[dict[str, float]]) -> None:
    """The curve as CSV (columns CURVE_FIELDS; NaN, not measured, as empty), atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CURVE_FIELDS)
    writer.writeheader()
    for row in curve:
        writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})
    atomic_write_text(Path(path), buf.getvalue())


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
        reference_views: images per held-out configuration (of at most 64 configurations) on which the
            recovered model's own error is measured and stored as its detection reference.
        mesh_configs: held-out configurations with ground-truth meshes for the 3D metrics (0: none).
        mesh_resolution: grid points per axis of those meshes.
        reference: the error to plot as the model's original error (e.g. `DetectionReport.reference_error`).
        measure, downsample: the mask measure of the curve (softnerf.tasks.damage.measure).
        command_mapping: "range" or "none" (softnerf.tasks.damage.measure).
        heldout_fraction: share of configurations held out when the dataset has no test split.
        device: auto, cpu or cuda.
        seed: seeds the held-out choice and the training order.
        overwrite: allow an existing non-empty `out`.
        progress: progress bars.

    The recovered model's meta gets "detection_reference": its error (with its excess and missing parts)
    on the new data's held-out configurations by the measure, so that `detect(recovered, later_data)`
    needs no reference dataset. Where the data had no test split, those configurations were drawn with
    `heldout_fraction` and `seed` (recorded in meta["recovery"]).

    Raises:
        FileExistsError: `out` exists and is not empty (without overwrite).
        ValueError: bad iteration counts or a dataset without training frames.
    """
    out = Path(out)
    if iters < 1 or eval_every < 1:
        raise ValueError(f"iters, eval_every: must be >= 1, got {iters}, {eval_every}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise FileExistsError(
            f"{out}: exists and is not empty; pass --overwrite (overwrite=True) or another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    work = model.copy(device)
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
        write_curve(out / "curve.csv", curve)

    evaluate_now()
    while trainer.iteration < iters:
        trainer.train(iters=min(iters, trainer.iteration + eval_every))
        evaluate_now()
    recovered = trainer.model
    recovered.meta = dict(recovered.meta)
    split = heldout_split(data)  # the motions it was not fitted to, as new data will be
    own = reference_error(
        recovered, data, split, reference_views, 64, measure, downsample, "none", parts=True
    )
    store_reference(recovered, own, measure, downsample, data=dataset.root, split=split)
    recovered.meta["recovery"] = {
        "data": str(dataset.root),
        "iterations": trainer.iteration,
        "train_seconds": round(trainer.elapsed, 2),
        "command_mapping": command_mapping,
        "heldout_fraction": heldout_fraction,
        "seed": seed,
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
    write_json(out / "recovery.json", {"summary": summary, "curve": curve})
    recovered.save(out / "model.pt")
    return RecoveryResult(recovered, curve, out, summary)
