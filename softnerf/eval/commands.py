"""CLI commands of the evaluation stage: `softnerf eval` and `softnerf mesh`."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _check_run(run: Path) -> None:
    if not Path(run).exists():
        raise FileNotFoundError(f"{run}: run folder not found")


def evaluate(
    run: Path,
    data: Path,
    split: str = "test",
    resolution: int = 256,
    out: Path | None = None,
    views: int | None = None,
    device: str = "auto",
) -> None:
    """3D metrics (Table I: Accuracy, Completeness, Completion ratio, Chamfer-L1, F-score) and 2D mask
    metrics of a trained model on a dataset split; writes OUT/metrics.json and the predicted meshes.

    Args:
        run: the trained model's run folder.
        data: the dataset folder (transforms.json, masks/, meshes/).
        split: the split to evaluate ("test" or "train").
        resolution: grid points per axis of the predicted meshes.
        out: output folder (default: RUN/eval_SPLIT).
        views: render at most this many views per configuration for the mask metrics (default: all;
            0: 3D metrics only).
        device: "auto", "cpu" or "cuda".
    """
    from softnerf.data import load_dataset
    from softnerf.eval.evaluate import evaluate as evaluate_model
    from softnerf.model import SelfModel

    _check_run(run)
    if not Path(data).exists():
        raise FileNotFoundError(f"{data}: dataset folder not found")
    if resolution < 2:
        raise ValueError(f"--resolution: need at least 2, got {resolution}")
    model = SelfModel.load(run, device=device)
    dataset = load_dataset(data)
    target = Path(out) if out is not None else Path(run) / f"eval_{split}"
    evaluate_model(model, dataset, split=split, resolution=resolution, out=target, views=views)
    print(f"wrote {target / 'metrics.json'}")


def mesh(
    run: Path, cables: tuple[float, ...], out: Path, resolution: int = 256, device: str = "auto"
) -> None:
    """Export the model's predicted surface for given cable lengths as a .ply mesh (metres).

    Args:
        run: the trained model's run folder.
        cables: cable lengths in metres, one per cable.
        out: the .ply file to write.
        resolution: grid points per axis of the marching-cubes grid.
        device: "auto", "cpu" or "cuda".
    """
    from softnerf.model import SelfModel
    from softnerf.utils import atomic_write

    _check_run(run)
    out = Path(out)
    if out.suffix.lower() != ".ply":
        raise ValueError(f"--out: expected a .ply file name, got {out}")
    if not cables:
        raise ValueError("--cables: give one length per cable (metres)")
    if resolution < 2:
        raise ValueError(f"--resolution: need at least 2, got {resolution}")
    model = SelfModel.load(run, device=device)
    surface = model.mesh(np.asarray(cables, dtype=np.float64), resolution=resolution)
    if surface is None or len(surface.faces) == 0:
        raise ValueError(
            f"--cables {list(cables)}: the model predicts no surface in its bounds; nothing written"
        )
    atomic_write(out, lambda p: surface.export(p, file_type="ply"))
    print(f"wrote {out} ({len(surface.vertices)} vertices, {len(surface.faces)} faces)")
