"""CLI commands of the evaluation stage: `softnerf eval`, `softnerf mesh` and `softnerf render`."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from softnerf.data import load_dataset
from softnerf.eval.evaluate import evaluate as evaluate_model
from softnerf.eval.plots import model_image, save_png, scaled_camera, side_by_side
from softnerf.model import SelfModel
from softnerf.utils import atomic_write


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
    """3D metrics (Table I: Accuracy, Completeness, Completion ratio, Chamfer-L1; F-scores at 1, 2, 5 mm,
    95th-percentile distances, the completion ratio both ways, the tip error and the errors along the
    body: docs/results/metrics.md) and 2D mask metrics of a trained model on a dataset split. Prints a
    table, one row per configuration sorted by tip error (worst first), then mean, median and worst;
    writes OUT/metrics.json (per configuration, mean, median, worst) and the predicted meshes.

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

    _check_run(run)
    if not Path(data).exists():
        raise FileNotFoundError(f"{data}: dataset folder not found")
    if resolution < 2:
        raise ValueError(f"--resolution: need at least 2, got {resolution}")
    model = SelfModel.load(run, device=device)
    dataset = load_dataset(data)
    target = Path(out) if out is not None else Path(run) / f"eval_{split}"
    evaluate_model(model, dataset, split=split, resolution=resolution, out=target, views=views)
    print(f"wrote {target / 'metrics.json'} and the predicted meshes under {target / 'meshes'}")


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


def render(
    run: Path,
    data: Path,
    out: Path,
    frame: int = 0,
    cables: tuple[float, ...] | None = None,
    what: Literal["rgb", "mask", "depth"] = "rgb",
    width: int | None = None,
    compare: bool = False,
    device: str = "auto",
) -> None:
    """Render the model's image from the camera of a dataset frame, for given cable lengths.

    Args:
        run: the trained model's run folder (or a model .pt file).
        data: the dataset folder whose frame gives the camera.
        out: the .png file to write.
        frame: index of the frame in the dataset's transforms.json (its camera; and its cable lengths
            when --cables is not given).
        cables: cable lengths in metres, one per cable (default: the frame's).
        what: rgb (colour), mask (accumulated opacity) or depth (colour-mapped where the mask > 0.5).
        width: render at this image width, intrinsics scaled (default: the frame's).
        compare: put the frame's own image (or mask for --what mask) on the left.
        device: "auto", "cpu" or "cuda".
    """

    _check_run(run)
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"--out: expected a .png file name, got {out}")
    if not Path(data).exists():
        raise FileNotFoundError(f"{data}: dataset folder not found")
    dataset = load_dataset(data)
    if not 0 <= frame < len(dataset.frames):
        raise ValueError(
            f"--frame: {data}/transforms.json has frames 0..{len(dataset.frames) - 1}, got {frame}"
        )
    if width is not None and width < 1:
        raise ValueError(f"--width: must be positive, got {width}")
    f = dataset.frames[frame]
    model = SelfModel.load(run, device=device)
    lengths = np.asarray(f.cable_lengths if cables is None else cables, dtype=np.float64)
    if lengths.shape != (model.num_cables,):
        raise ValueError(f"--cables: the model has {model.num_cables} cables, got {len(lengths)} values")
    camera = f.camera if width is None else scaled_camera(f.camera, width)
    image = model_image(model.render(camera, lengths), what)
    if compare:
        if what == "mask":
            ref = np.where(dataset.load_mask(f), 255, 0).astype(np.uint8)
        else:
            ref = dataset.load_image(f)
        if ref.shape[:2] != image.shape[:2]:
            ref = np.asarray(Image.fromarray(ref).resize((image.shape[1], image.shape[0]), Image.NEAREST))
        image = side_by_side([ref, image])
    save_png(out, image)
    print(
        f"wrote {out} ({image.shape[1]} x {image.shape[0]}, {what}, cables {np.round(lengths, 5).tolist()})"
    )
