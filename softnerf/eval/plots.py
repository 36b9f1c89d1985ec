"""Figures: convergence curves (Fig. 4), predicted vs ground-truth shapes (Fig. 3), model images.

Drawn with matplotlib's Agg backend (no display needed) and written atomically as PNG. Shapes are
rendered with the ray caster that made the dataset (`softnerf.data.raycast`), so a predicted and a
ground-truth mesh look exactly alike where they agree.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh
from PIL import Image

from softnerf.data.cameras import Camera, camera_rig, rig_radius_for_box
from softnerf.data.raycast import DEFAULT_SHADING, render_mesh
from softnerf.eval.evaluate import sorted_configs
from softnerf.render.mesh import padded_bounds
from softnerf.utils import atomic_write

OVERLAY_BOTH = (0.80, 0.80, 0.80)
OVERLAY_MISSED = (0.90, 0.20, 0.20)  # ground truth only: the prediction misses it
OVERLAY_EXTRA = (0.20, 0.45, 0.95)  # prediction only: surface that is not there
BACKGROUND = (0.1, 0.1, 0.1)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path, dpi: int = 110) -> None:
    """Write a matplotlib figure as PNG atomically and close it."""
    plt = _pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    atomic_write(Path(path), lambda p: p.write_bytes(buf.getvalue()))


def save_png(path: Path, image: np.ndarray) -> None:
    """Write an (H, W) or (H, W, 3) uint8 image as PNG atomically."""
    atomic_write(Path(path), lambda p: Image.fromarray(np.ascontiguousarray(image)).save(p, format="PNG"))


# ---------------------------------------------------------------- Fig. 4
# ---------------------------------------------------------------- shapes (Fig. 3)
def figure_camera(
    scene_box: np.ndarray, width: int = 320, elevation_deg: float = 25.0, azimuth_deg: float = -60.0
) -> Camera:
    """An oblique camera looking at the scene box's centre, the whole box in view."""
    box = np.asarray(scene_box, dtype=np.float64)
    return camera_rig(
        box.mean(axis=0),
        rig_radius_for_box(box, 2.5),
        n_views=1,
        width=width,
        box=box,
        elevations_deg=(elevation_deg,),
        azimuth_offset_deg=azimuth_deg,
    )[0]


def scaled_camera(camera: Camera, width: int) -> Camera:
    """The same camera at another image width (intrinsics scaled, aspect kept)."""
    if width < 1:
        raise ValueError(f"width: must be positive, got {width}")
    s = width / camera.width
    return Camera(
        c2w=camera.c2w,
        fx=camera.fx * s,
        fy=camera.fy * s,
        cx=camera.cx * s,
        cy=camera.cy * s,
        width=width,
        height=max(1, round(camera.height * s)),
        k1=camera.k1,
        k2=camera.k2,
        p1=camera.p1,
        p2=camera.p2,
        k3=camera.k3,
    )


def render_shape(mesh: trimesh.Trimesh | None, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 (H, W, 3), mask bool (H, W)) of a mesh with the dataset's renderer; an empty or
    missing mesh gives the plain background."""
    if mesh is None or len(mesh.faces) == 0:
        bg = np.clip(np.rint(np.asarray(DEFAULT_SHADING.background) * 255), 0, 255).astype(np.uint8)
        rgb = np.broadcast_to(bg, (camera.height, camera.width, 3)).copy()
        return rgb, np.zeros((camera.height, camera.width), dtype=bool)
    out = render_mesh(mesh, camera)
    return out.rgb, out.mask


def mask_overlay(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3): grey where both masks hold the robot, red where only the ground truth does
    (missed), blue where only the prediction does (extra)."""
    gt, pred = np.asarray(gt, dtype=bool), np.asarray(pred, dtype=bool)
    out = np.empty((*gt.shape, 3), dtype=np.float64)
    out[:] = BACKGROUND
    out[gt & pred] = OVERLAY_BOTH
    out[gt & ~pred] = OVERLAY_MISSED
    out[~gt & pred] = OVERLAY_EXTRA
    return np.clip(np.rint(out * 255), 0, 255).astype(np.uint8)


def plot_shapes(
    rows: Sequence[tuple[str, trimesh.Trimesh, trimesh.Trimesh | None]],
    camera: Camera,
    path: Path,
    title: str = "",
) -> None:
    """Predicted vs ground-truth surface, one row per configuration: ground truth | prediction | overlay.

    Args:
        rows: (row label, ground-truth mesh, predicted mesh or None) per configuration.
        camera: the view all of them are rendered from.
        path: the PNG to write.
        title: the figure title (e.g. the method).
    """
    if not rows:
        raise ValueError("rows: need at least one configuration to draw")
    plt = _pyplot()
    aspect = camera.height / camera.width
    fig, axes = plt.subplots(len(rows), 3, figsize=(9.6, 3.2 * aspect * len(rows) + 0.6), squeeze=False)
    for r, (label, gt, pred) in enumerate(rows):
        gt_rgb, gt_mask = render_shape(gt, camera)
        pred_rgb, pred_mask = render_shape(pred, camera)
        empty = pred is None or len(pred.faces) == 0
        panels = [
            (gt_rgb, f"{label}: ground truth"),
            (pred_rgb, f"{label}: predicted" + (" (no surface)" if empty else "")),
            (mask_overlay(gt_mask, pred_mask), "grey both, red missed, blue extra"),
        ]
        for c, (image, name) in enumerate(panels):
            ax = axes[r, c]
            ax.imshow(image, interpolation="nearest")
            ax.set_title(name, fontsize=9)
            ax.set_axis_off()
    if title:
        fig.suptitle(title)
    save_figure(fig, path)


# ---------------------------------------------------------------- model images (`softnerf render`)
def _colormap(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Depth -> uint8 RGB with matplotlib's viridis over the valid range; invalid pixels black."""
    import matplotlib

    v = np.asarray(values, dtype=np.float64)
    out = np.zeros((*v.shape, 3), dtype=np.uint8)
    if not valid.any():
        return out
    lo, hi = float(v[valid].min()), float(v[valid].max())
    t = (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v)
    rgb = matplotlib.colormaps["viridis"](np.clip(t, 0, 1))[..., :3]
    out[valid] = np.clip(np.rint(rgb[valid] * 255), 0, 255).astype(np.uint8)
    return out


def model_image(
    rendered: Mapping[str, np.ndarray], what: Literal["rgb", "mask", "depth"] = "rgb"
) -> np.ndarray:
    """uint8 image of a `SelfModel.render` result: rgb (H, W, 3), mask (H, W) or depth (colour-mapped
    where the mask is above 0.5)."""
    if what == "rgb":
        return np.clip(np.rint(np.asarray(rendered["rgb"]) * 255), 0, 255).astype(np.uint8)
    if what == "mask":
        return np.clip(np.rint(np.asarray(rendered["mask"]) * 255), 0, 255).astype(np.uint8)
    if what == "depth":
        return _colormap(np.asarray(rendered["depth"]), np.asarray(rendered["mask"]) > 0.5)
    raise ValueError(f"what: expected 'rgb', 'mask' or 'depth', got {what!r}")


def side_by_side(images: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    """Images of one height next to each other (grey ones become RGB), a dark gap between them."""
    rgb = [np.repeat(im[..., None], 3, axis=-1) if im.ndim == 2 else im for im in images]
    heights = {im.shape[0] for im in rgb}
    if len(heights) != 1:
        raise ValueError(f"images: need one height, got {sorted(heights)}")
    h = heights.pop()
    spacer = np.zeros((h, gap, 3), dtype=np.uint8)
    parts: list[np.ndarray] = []
    for i, im in enumerate(rgb):
        parts += [spacer, im] if i else [im]
    return np.concatenate(parts, axis=1).astype(np.uint8)


__all__ = [
    "figure_camera",
    "mask_overlay",
    "model_image",
    "plot_shapes",
    "render_shape",
    "save_figure",
    "save_png",
    "scaled_camera",
    "side_by_side",
]


# (file, elevation, azimuth, view) of the shape figures: from the side (bends in Z) and from above (in Y)
SHAPE_VIEWS = (
    ("shapes_side.png", 5.0, -90.0, "from the side"),
    ("shapes_top.png", 80.0, -90.0, "from above"),
)


def _load(path: Path | None) -> trimesh.Trimesh | None:
    if path is None or not Path(path).is_file():
        return None
    mesh = trimesh.load(path, force="mesh", process=False)
    return mesh if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) else None


def shape_figures(
    dataset: Any,
    eval_dir: Path,
    per_config: dict[str, dict[str, float]],
    out: Path,
    width: int = 256,
    prefix: str = "",
) -> list[str]:
    """OUT/shapes_side.png and OUT/shapes_top.png: ground truth | prediction | overlay for each configuration
    that has a ground-truth mesh (predictions read from EVAL_DIR/meshes/cNNN.ply), worst tip first.

    Returns the names of the files written (none when no configuration has a ground-truth mesh)."""
    rows = []
    for c in sorted_configs(per_config):
        gt = _load(dataset.mesh_path(int(c)))
        if gt is None:
            continue
        pred = _load(Path(eval_dir) / "meshes" / f"c{int(c):03d}.ply")
        tip = per_config[c].get("tip_error_mm", float("nan"))
        rows.append((f"c{int(c):03d}, tip error {tip:.1f} mm", gt, pred))
    if not rows:
        return []
    corners = np.concatenate([m.bounds for _, gt, pred in rows for m in (gt, pred) if m is not None])
    box = np.asarray(dataset.scene_box, dtype=np.float64)
    corners = np.clip(corners, box[0], box[1])  # a stray prediction does not shrink the robot
    extent = float(np.max(corners.max(0) - corners.min(0)))
    names = []
    for name, elevation, azimuth, view in SHAPE_VIEWS:
        camera = figure_camera(padded_bounds(corners, 0.05 * extent), width, elevation, azimuth)
        plot_shapes(rows, camera, Path(out) / f"{prefix}{name}", title=f"predicted vs true shape, {view}")
        names.append(f"{prefix}{name}")
    return names
