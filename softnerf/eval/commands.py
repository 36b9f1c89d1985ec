"""CLI commands of the evaluation stage: `softnerf eval`, `softnerf mesh` and `softnerf render`.

Outputs are checked as writable before the model is loaded. `eval` decodes the split's images and masks
first, then writes into a hidden temporary folder renamed into place at the end (under a lock, the
previous output kept until then): a failed or killed evaluation leaves no partial folder, and the next
one tidies what a killed one left, saying so.
"""

from __future__ import annotations

import errno
import functools
import logging
import shutil
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh
import trimesh.exchange.export
from PIL import Image

from softnerf.data import Dataset, load_dataset
from softnerf.data.dataset import check_target, dataset_lock, fsync_tree, move_into_place, recover_target
from softnerf.eval.evaluate import evaluate as evaluate_model
from softnerf.eval.plots import (
    figure_camera,
    model_image,
    save_png,
    scaled_camera,
    shape_figures,
    side_by_side,
)
from softnerf.model import SelfModel
from softnerf.utils import atomic_write, check_writable, make_temp_dir

MAX_RENDER_WIDTH = 8192  # pixels: a larger image is a mistake (and an allocation of many GB), not a render

log = logging.getLogger(__name__)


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
    writes OUT/metrics.json (per configuration, mean, median, worst), the predicted meshes and, where
    the dataset has ground-truth meshes, OUT/shapes_side.png and OUT/shapes_top.png (ground truth |
    prediction | overlay per configuration, worst tip first).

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
    target = Path(out) if out is not None else Path(run) / f"eval_{split}"
    # before any long work: a writable place, and never replace a folder that is not an evaluation's
    check_target(target, overwrite=True, marker="metrics.json", kind="metrics folder")
    check_writable(target.parent, "folder")
    model = SelfModel.load(run, device=device)
    dataset = load_dataset(data)
    if isinstance(dataset, Dataset):  # a truncated image or mask stops here, named, before any output
        dataset.check_files(dataset.split(split))
    with dataset_lock(target):
        recover_target(target)
        tmp = make_temp_dir(target)
        try:
            metrics = evaluate_model(model, dataset, split=split, resolution=resolution, out=tmp, views=views)
            figures = shape_figures(dataset, tmp, metrics["per_config"], tmp)
            fsync_tree(tmp)
            move_into_place(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    pictures = f", the predicted vs true shapes in {', '.join(figures)}" if figures else ""
    print(f"wrote {target / 'metrics.json'}, the predicted meshes under {target / 'meshes'}{pictures}")


# trimesh exporters that write no mesh file of their own: in-memory dicts, ASCII STL (a variant of .stl,
# no suffix of its own) and point clouds
_NOT_MESH_FILES = frozenset({"dict", "dict64", "stl_ascii", "xyz"})
# the formats whose trimesh writer keeps per-vertex colours (OFF and STL keep none)
COLOR_FORMATS = ("glb", "gltf", "obj", "ply")


def _encode_mesh(surface: trimesh.Trimesh, fmt: str) -> bytes:
    """The whole file of `surface` in format `fmt`, in memory (glTF with its buffers embedded, so that
    it is one file and nothing is written beside it)."""
    data = surface.export(file_type=fmt, **({"embed_buffers": True} if fmt == "gltf" else {}))
    if isinstance(data, dict):
        if len(data) != 1:
            raise ValueError(f"--out: trimesh's {fmt} writer gives {len(data)} files, not one")
        data = next(iter(data.values()))
    return data.encode("utf-8") if isinstance(data, str) else bytes(data)


@functools.cache
def mesh_formats() -> tuple[str, ...]:
    """The --out suffixes `softnerf mesh` writes: the mesh exporters of the installed trimesh that work
    here (e.g. 3mf needs lxml and dae pycollada: each is tried once on a tetrahedron)."""
    exporters = getattr(trimesh.exchange.export, "_mesh_exporters", None)
    names = set(exporters) if exporters else {"glb", "gltf", "obj", "off", "ply", "stl"}
    probe = trimesh.Trimesh(
        vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
        faces=[[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        process=False,
    )
    found = []
    for fmt in sorted(names - _NOT_MESH_FILES):
        try:
            _encode_mesh(probe, fmt)
        except Exception:  # a writer whose optional dependency is missing
            continue
        found.append(fmt)
    return tuple(found)


def mesh(
    run: Path,
    cables: tuple[float, ...],
    out: Path,
    resolution: int = 256,
    colors: bool = False,
    device: str = "auto",
) -> None:
    """Export the model's predicted surface for given cable lengths as a mesh file (metres), in the
    format of the --out suffix: any mesh format the installed trimesh writes (glb, gltf, obj, off, ply,
    stl; 3mf / dae where lxml / pycollada are installed).

    Args:
        run: the trained model's run folder.
        cables: cable lengths in metres, one per cable.
        out: the file to write; its suffix is the format (e.g. shape.ply, shape.glb, shape.obj).
        resolution: grid points per axis of the marching-cubes grid.
        colors: vertex colours from the model's colour decoder, each seen head-on (the view direction
            along the negative vertex normal); glb, gltf, obj and ply keep them. SoftNeRF only: TRBST
            has no colour decoder.
        device: "auto", "cpu" or "cuda".
    """

    _check_run(run)
    out = Path(out)
    if out.is_dir():
        raise IsADirectoryError(errno.EISDIR, "--out is a folder; give a mesh file name", str(out))
    fmt = out.suffix.lower().lstrip(".")
    formats = mesh_formats()
    if fmt not in formats:
        raise ValueError(
            f"--out: cannot write a {out.suffix or 'suffix-less'} file ({out}); the suffix is the format, "
            f"one of {', '.join('.' + f for f in formats)}"
        )
    if colors and fmt not in COLOR_FORMATS:
        raise ValueError(
            f"--colors: a .{fmt} file keeps no vertex colours; give --out one of "
            f"{', '.join('.' + f for f in COLOR_FORMATS if f in formats)}, or leave out --colors"
        )
    if not cables:
        raise ValueError("--cables: give one length per cable (metres)")
    if resolution < 2:
        raise ValueError(f"--resolution: need at least 2, got {resolution}")
    check_writable(out, "file")  # before the model is loaded and meshed
    model = SelfModel.load(run, device=device)
    lengths = np.asarray(cables, dtype=np.float64)
    n_cables = getattr(model, "num_cables", len(lengths))
    if lengths.shape != (n_cables,) or not np.all(np.isfinite(lengths)):
        raise ValueError(f"--cables: the model has {n_cables} cables, got {list(cables)}")
    if colors and not model.has_colors:  # before meshing
        raise ValueError(
            f"--colors: the {model.method} model has no colour decoder (it renders a silhouette only); "
            "leave out --colors"
        )
    if hasattr(model, "cable_length_range"):
        warn_if_extrapolating(model, lengths)
    # (colors passed only when asked: a stand-in model with mesh(lengths, resolution) still works)
    surface = model.mesh(lengths, resolution=resolution, **({"colors": True} if colors else {}))
    if surface is None or len(surface.faces) == 0:
        raise ValueError(
            f"--cables {list(cables)}: the model predicts no surface in its bounds; nothing written"
        )
    data = _encode_mesh(surface, fmt)  # whole in memory first: a failed writer leaves no file
    atomic_write(out, lambda p: p.write_bytes(data))
    print(
        f"wrote {out} ({len(surface.vertices)} vertices, {len(surface.faces)} faces"
        f"{', vertex colours' if colors else ''})"
    )


def warn_if_extrapolating(model: SelfModel, lengths: np.ndarray) -> bool:
    """Warn (and return True) when cable lengths lie outside the range the model was trained on: its
    shape there is an extrapolation. (`softnerf plan` refuses targets outside the robot's range, and a
    dataset's frames must lie inside its own cable_length_range.)"""
    lo, hi = model.cable_length_range[:, 0], model.cable_length_range[:, 1]
    bad = np.flatnonzero((lengths < lo - 1e-9) | (lengths > hi + 1e-9))
    for i in bad.tolist():
        log.warning(
            "--cables: cable %d = %.4f m is outside the model's training range [%.4f, %.4f] m; the model "
            "extrapolates there, the shape is a guess",
            i, lengths[i], lo[i], hi[i],
        )  # fmt: skip
    return bool(bad.size)


def render(
    run: Path,
    out: Path,
    data: Path | None = None,
    frame: int = 0,
    cables: tuple[float, ...] | None = None,
    what: Literal["rgb", "mask", "depth"] = "rgb",
    width: int | None = None,
    azimuth: float = -90.0,
    elevation: float = 20.0,
    compare: bool = False,
    device: str = "auto",
) -> None:
    """Render the model's image for given cable lengths, from a dataset frame's camera or, without
    --data, from a camera around the model's scene box (--azimuth, --elevation).

    Args:
        run: the trained model's run folder (or a model .pt file).
        out: the .png file to write.
        data: the dataset folder whose frame gives the camera (optional: a model alone needs --cables).
        frame: index of the frame in the dataset's transforms.json (its camera; and its cable lengths
            when --cables is not given).
        cables: cable lengths in metres, one per cable (default: the frame's).
        what: rgb (colour), mask (accumulated opacity) or depth (colour-mapped where the mask > 0.5).
        width: render at this image width, intrinsics scaled (default: the frame's; 400 without --data).
        azimuth: without --data: the camera's azimuth around the vertical axis, degrees (-90 looks along
            +Y at the X-Z plane).
        elevation: without --data: the camera's elevation above the horizontal, degrees.
        compare: put the frame's own image (or mask for --what mask) on the left (needs --data).
        device: "auto", "cpu" or "cuda".
    """

    _check_run(run)
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"--out: expected a .png file name, got {out}")
    check_writable(out, "file")
    if width is not None and not 1 <= width <= MAX_RENDER_WIDTH:
        raise ValueError(f"--width: must be in 1..{MAX_RENDER_WIDTH} pixels, got {width}")
    if data is None:
        if cables is None:
            raise ValueError("--cables: needed without --data (no frame to take them from)")
        if compare:
            raise ValueError("--compare: needs --data (the frame's own image)")
        if not -90.0 <= elevation <= 90.0:
            raise ValueError(f"--elevation: must be in [-90, 90] degrees, got {elevation}")
        model = SelfModel.load(run, device=device)
        camera = figure_camera(model.scene_box, width or 400, elevation, azimuth)
        f = dataset = None
    else:
        if not Path(data).exists():
            raise FileNotFoundError(f"{data}: dataset folder not found")
        dataset = load_dataset(data)
        if not 0 <= frame < len(dataset.frames):
            raise ValueError(
                f"--frame: {data}/transforms.json has frames 0..{len(dataset.frames) - 1}, got {frame}"
            )
        f = dataset.frames[frame]
        model = SelfModel.load(run, device=device)
        camera = f.camera if width is None else scaled_camera(f.camera, width)
    lengths = np.asarray(f.cable_lengths if cables is None else cables, dtype=np.float64)
    if lengths.shape != (model.num_cables,):
        raise ValueError(f"--cables: the model has {model.num_cables} cables, got {len(lengths)} values")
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
