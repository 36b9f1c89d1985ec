"""`softnerf export nerfstudio`: one configuration (one cable setting) of a dataset as a static nerfstudio
scene.

Why one: the trunk deforms from one configuration to the next, and nerfstudio's models are of a static
scene; a dataset of many configurations reads right (`softnerf.data.dataset.nerfstudio_keys`) but a NeRF
of it blurs the shapes together. The views of one configuration are one static scene, in our metric frame.

Written, atomically (a temporary folder renamed into place, under the target's lock), into OUT::

    transforms.json   nerfstudio's fields: intrinsics (camera_model OPENCV, fl_x, fl_y, cx, cy, w, h,
                      k1, k2, p1, p2; per frame when the views differ), per frame file_path and
                      transform_matrix (camera-to-world, OpenGL axes, metres), train_filenames /
                      val_filenames / test_filenames, "orientation_override": "none"
    images/           RGBA PNGs: the dataset's RGB, alpha = its robot mask (255 = robot, 0 = background)
    depth/            when the dataset has depth: its maps on the robot, 0 (no depth) elsewhere, same
                      unit (depth_file_path, depth_unit_scale_factor)
    sparse_pc.ply     when the dataset has depth: the robot's surface back-projected from the depth maps,
                      coloured, for splatfacto's initialisation (ply_file_path)

Why RGBA and not `mask_path` (nerfstudio 1.1.5): its `mask_path` means "pixels to use": the pixel sampler
draws rays only where the mask is non-zero (`PixelSampler.sample_method`, nerfstudio/data/pixel_samplers.py)
and splatfacto multiplies the loss by it (`SplatfactoModel.get_loss_dict`). With the robot as the mask no
ray would ever cross the background, so the free space around the robot is never taught and floaters
or a swollen silhouette cost nothing. An RGBA image (`InputDataset.get_numpy_image`,
nerfstudio/data/datasets/base_dataset.py, keeps the 4 channels: the nerfstudio parser sets no
`alpha_color`) is composited by the model onto its background before the loss
(`RGBRenderer.blend_background_for_loss_computation`, nerfstudio/model_components/renderers.py;
splatfacto's `composite_with_background`): every pixel is supervised, background pixels as empty. With
`background_color random` (splatfacto's default; pass `--pipeline.model.background-color random` to
nerfacto, whose default "last_sample" composites the targets on black) that is exactly "transparent here".

Splits: views at positions 0, K, 2K, ... (K = `eval_every`, 8 as nerfstudio's own `eval_interval`) are
val and test, the rest train; with K = 0, or a single view, every view is in all three.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from softnerf.data.dataset import (
    DEPTH_UNIT,
    DEPTH_UNIT_SCALE,
    Dataset,
    DatasetError,
    Frame,
    check_target,
    config_name,
    dataset_lock,
    encode_depth,
    encode_mask,
    fsync_tree,
    load_dataset,
    move_into_place,
    read_json,
    recover_target,
    write_compact_json,
    write_png,
    write_point_cloud,
)
from softnerf.utils import check_writable, make_temp_dir

EXPORT_FORMAT = 1
MAX_POINTS = 50_000  # points kept in sparse_pc.ply (evenly over the back-projected depth pixels)
POINTS_FILE = "sparse_pc.ply"


def export_nerfstudio(
    data: str | os.PathLike[str],
    config: int,
    out: str | os.PathLike[str],
    *,
    eval_every: int = 8,
    overwrite: bool = False,
) -> Path:
    """Write configuration `config` of the dataset `data` as a static nerfstudio scene in `out` (module
    docstring).

    Raises:
        DatasetError: the dataset cannot be read, has no configuration `config` (the message lists the
            ones it has), or a frame of it has no mask; ValueError: a bad `eval_every`, or `out` is the
            dataset or inside it; FileExistsError: `out` exists and is not an empty folder (unless
            `overwrite`; even then only an earlier export or empty folder is replaced).
    """
    data, out = Path(data), Path(out)
    if isinstance(config, bool) or not isinstance(config, int | np.integer):
        raise ValueError(f"config: expected an integer configuration id, got {config!r}")
    if isinstance(eval_every, bool) or not isinstance(eval_every, int) or eval_every < 0:
        raise ValueError(
            f"eval_every: expected an integer >= 0 (0 = every view in every split), got {eval_every!r}"
        )
    src, dst = data.resolve(), out.resolve()
    if dst == src or src in dst.parents or dst in src.parents:
        raise ValueError(f"{out}: out: is, holds or lies inside the dataset {data}; export somewhere else")
    ds = load_dataset(data)
    frames = ds.frames_of(int(config))
    if not frames:
        raise DatasetError(
            f"{data / 'transforms.json'}: config: no configuration {config} in the dataset; it has "
            f"{_id_ranges(list(ds.configs()))}"
        )
    for frame in frames:
        if frame.mask_path is None:
            raise DatasetError(
                f"{data / 'transforms.json'}: frames[{frame.index}].mask_path: missing; the export needs the "
                "robot mask (it becomes the alpha channel)"
            )
    replace = overwrite or _empty_folder(out)
    _check_out(out, replace)
    check_writable(out.parent, "folder")
    with dataset_lock(out):
        recover_target(out)
        _check_out(out, replace)
        tmp = make_temp_dir(out)
        try:
            _write_scene(ds, int(config), frames, tmp, eval_every, out)
            fsync_tree(tmp)
            _check_out(out, replace)
            move_into_place(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return out


def _write_scene(
    ds: Dataset, config: int, frames: list[Frame], root: Path, eval_every: int, final: Path
) -> None:
    (root / "images").mkdir()
    scale = float(ds.meta.get("depth_unit_scale_factor", DEPTH_UNIT_SCALE))
    has_depth = all(f.depth_path is not None for f in frames)
    if has_depth:
        (root / "depth").mkdir()
    names = _file_names(frames)
    records, points, colours = [], [], []
    for frame, name in zip(frames, names):
        rgb, mask = ds.load_image(frame), ds.load_mask(frame)
        rel = f"images/{name}.png"
        write_png(root / rel, np.dstack([rgb, encode_mask(mask)]))
        record: dict[str, Any] = {"file_path": rel, "transform_matrix": frame.camera.c2w.tolist()}
        if has_depth:
            depth = ds.load_depth(frame)
            assert depth is not None
            depth = np.where(mask, depth, np.inf)  # a backdrop's depth would contradict alpha = 0 there
            record["depth_file_path"] = f"depth/{name}.png"
            write_png(root / record["depth_file_path"], encode_depth(depth, scale))
            p, c = _surface_points(frame, depth, mask, rgb)
            points.append(p)
            colours.append(c)
        record["_intrinsics"] = frame.camera.intrinsics_dict()
        record["source_frame"] = frame.index
        records.append(record)

    intrinsics = [r.pop("_intrinsics") for r in records]
    shared = intrinsics[0] if all(i == intrinsics[0] for i in intrinsics) else None
    if shared is None:
        for record, intr in zip(records, intrinsics):
            record.update(intr)
    files = [r["file_path"] for r in records]
    if eval_every == 0 or len(files) == 1:
        train, held = files, files
    else:
        held = files[::eval_every]
        train = [f for i, f in enumerate(files) if i % eval_every]
    top: dict[str, Any] = dict(shared or {})
    top.update(
        {
            "orientation_override": "none",
            "train_filenames": train,
            "val_filenames": held,
            "test_filenames": held,
            "scene_box": ds.scene_box.tolist(),
            "units": "m",
            "up": [0.0, 0.0, 1.0],
            "softnerf_export": {
                "format": EXPORT_FORMAT,
                "dataset": str(ds.root.resolve()),
                "config": config,
                "config_name": config_name(config),
                "split_in_dataset": frames[0].split,
                "cable_names": ds.cable_names,
                "cable_lengths": frames[0].cable_lengths.tolist(),
                "eval_every": eval_every,
            },
            "nerfstudio_notes": {
                "images": "RGBA, alpha = the robot mask: every pixel supervised, the background as empty",
                "background": "nerfacto: --pipeline.model.background-color random (splatfacto's default)",
                "metric_frame": "ns-train ... nerfstudio-data --center-method none --auto-scale-poses False",
                "depth_unit": "nerfstudio reads depth_unit_scale_factor only from its option "
                "--depth-unit-scale-factor (default 1e-3); train_command passes ours",
                "train_command": ns_train_command(final, scale if has_depth else None),
            },
        }
    )
    if has_depth:
        top["depth_unit_scale_factor"] = scale
        top["depth_unit"] = DEPTH_UNIT
        cloud = np.concatenate(points) if points else np.zeros((0, 3))
        if len(cloud):
            keep = np.unique(np.linspace(0, len(cloud) - 1, min(MAX_POINTS, len(cloud))).astype(np.int64))
            write_point_cloud(root / POINTS_FILE, cloud[keep], np.concatenate(colours)[keep])
            top["ply_file_path"] = POINTS_FILE
    top["frames"] = records
    write_compact_json(root / "transforms.json", top)


def _surface_points(
    frame: Frame, depth: np.ndarray, mask: np.ndarray, rgb: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) and colours (N, 3) of the robot's pixels with a depth (along the viewing axis)."""
    cam = frame.camera
    rows, cols = np.nonzero(mask & np.isfinite(depth))
    origins, dirs = cam.rays(np.stack([cols, rows], axis=1))
    along = depth[rows, cols] / (dirs @ cam.forward)
    return origins + dirs * along[:, None], rgb[rows, cols]


def _file_names(frames: list[Frame]) -> list[str]:
    """The source images' names without their suffix, or numbers when two of them clash."""
    stems = [f.image_path.stem for f in frames]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{k:05d}" for k in range(len(frames))]


def _check_out(out: Path, replace: bool) -> None:
    """`check_target`, and with `replace` only an empty folder or an earlier export is replaced (not,
    say, a dataset: its transforms.json has no `softnerf_export`)."""
    check_target(out, replace, kind="nerfstudio scene")
    tf = out / "transforms.json"
    if replace and tf.is_file():
        meta = read_json(tf, ValueError)
        if not (isinstance(meta, dict) and "softnerf_export" in meta):
            raise FileExistsError(
                f"{out}: exists and is not a softnerf export (its {tf.name} has no softnerf_export); "
                "not replacing it"
            )


def _empty_folder(path: Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def _id_ranges(ids: list[int]) -> str:
    """Sorted ids as runs: [0, 1, 2, 5, 7, 8] -> '0-2, 5, 7-8'."""
    runs: list[list[int]] = []
    for i in sorted(ids):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


def ns_train_command(out: Path, depth_unit: float | None) -> str:
    """The `ns-train` line for an export: nerfstudio's parser in our metric frame, nerfacto compositing
    on a random background, and, with depth, nerfstudio's own depth unit option (its default, 1e-3,
    reads millimetres; ours are 1e-4 m, so without it depths come out 10x too far)."""
    method = "depth-nerfacto" if depth_unit is not None else "nerfacto"
    line = (
        f"ns-train {method} --pipeline.model.background-color random nerfstudio-data --data {out} "
        "--center-method none --auto-scale-poses False"
    )
    return line + (f" --depth-unit-scale-factor {depth_unit:g}" if depth_unit is not None else "")


def export(
    target: Annotated[Literal["nerfstudio"], tyro.conf.Positional],
    data: Path,
    config: int,
    out: Path,
    eval_every: int = 8,
    overwrite: bool = False,
) -> None:
    """Export one configuration of a dataset for another tool.

    nerfstudio: the configuration's views as a static nerfstudio scene: RGBA images (alpha = the robot
    mask), transforms.json with nerfstudio's fields and splits, our metric frame. Prints the `ns-train`
    line that reads it right (also in transforms.json's nerfstudio_notes): `--center-method none
    --auto-scale-poses False` for metres, and with depth `--depth-unit-scale-factor 0.0001` (nerfstudio
    takes the depth unit only from that option; its default is millimetres).

    Args:
        target: the tool: nerfstudio.
        data: the dataset folder.
        config: the configuration id (transforms.json's `config`) to export.
        out: the folder to create.
        eval_every: every EVAL_EVERY-th view is nerfstudio's val and test view (0: all views everywhere).
        overwrite: replace an existing export at OUT.
    """
    del target  # one tool so far
    path = export_nerfstudio(data, config, out, eval_every=eval_every, overwrite=overwrite)
    meta = read_json(path / "transforms.json")
    print(
        f"wrote {path}: configuration {config} of {data}, {len(meta['frames'])} views "
        f"({len(meta['train_filenames'])} train, {len(meta['val_filenames'])} val/test)"
        + (f", {POINTS_FILE}" if "ply_file_path" in meta else "")
    )
    print(f"  train it with: {meta['nerfstudio_notes']['train_command']}")
