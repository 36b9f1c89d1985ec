"""The end-to-end import of a real capture: videos (or photo folders) + cables.csv -> a dataset.

Steps: read cables.csv and match its rows to the videos; keep N evenly spaced sharp frames per video;
segment the robot; camera poses (pycolmap SfM over every frame of every video, the robot masked out --
or an existing COLMAP model, or a nerfstudio transforms.json); check that enough frames registered;
undistort onto pinhole cameras; normalise the world (up, centre, scale from the masks' visual hull);
write the dataset through `DatasetWriter` (a temporary folder renamed into place: nothing half-written).

For nerfstudio (nerfstudio 1.1.5, `Nerfstudio._generate_dataparser_outputs` in
nerfstudio/data/dataparsers/nerfstudio_dataparser.py) transforms.json also gets, as ns-process-data writes
them for COLMAP data:

- `applied_transform`: 3x4, the similarity this import applied to the pose source's world (COLMAP's, or the
  given transforms.json's): x_dataset = applied_transform @ [x_source, 1] (`Normalization.matrix`).
  nerfstudio applies it to nothing; it folds it into `dataparser_transform`, with which
  `transform_poses_to_original_space` (and `ns-export ... --save-world-frame`) maps positions back to
  the source's world. Our scale is inside the matrix, not in `applied_scale`: nerfstudio multiplies its
  `dataparser_scale` by `applied_scale` after scaling the poses, and that product then scales the point
  cloud (`_load_3D_points`) and depth maps a second time.
- `ply_file_path`: `sparse_pc.ply`, COLMAP's sparse points (SfM or the given COLMAP model; a
  transforms.json source has none, and then no file) with their colours, in the dataset's frame
  (nerfstudio, with `load_3D_points`, as splatfacto sets it, transforms them like the poses). They are
  mostly background: the robot is masked out of feature extraction.

cables.csv: a header `name,<cable name>,...[,split]`, then one row per actuation: the video's file name
(with or without its extension) or the photo folder's name, its cable lengths in metres, and optionally
its split (train / test). Example::

    name,cable0,cable1,cable2,cable3
    c000,0.2001,0.1944,0.1944,0.2049
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnerf.data.cameras import Camera
from softnerf.data.dataset import (
    DatasetWriter,
    check_target,
    view_name,
    write_compact_json,
    write_png,
    write_point_cloud,
)
from softnerf.data.real.colmap import SfMOptions, read_colmap_model, run_sfm
from softnerf.data.real.nerfstudio import read_nerfstudio_transforms
from softnerf.data.real.normalize import Normalization, normalize_world
from softnerf.data.real.poses import PoseResult, SfMError
from softnerf.data.real.segment import make_segmenter, mask_contact_sheet
from softnerf.data.real.undistort import undistort
from softnerf.data.real.video import (
    IMAGE_SUFFIXES,
    VIDEO_SUFFIXES,
    SelectedFrame,
    VideoError,
    list_photos,
    read_frames,
    read_photo,
    sharpness,
)

SPARSE_POINTS_FILE = "sparse_pc.ply"  # ns-process-data's name for COLMAP's points


class CaptureError(ValueError):
    """A capture folder or cables.csv that does not fit together; the message names the file and field."""


# ---------------------------------------------------------------- cables.csv
@dataclass
class CableTable:
    """The rows of cables.csv.

    Attributes:
        path: the file.
        names: actuation names (first column), in file order.
        cable_names: the header's cable columns.
        lengths: (A, C) metres.
        splits: per actuation "train" / "val" / "test" (val: held out for choosing settings), or None when the file has no split column.
    """

    path: Path
    names: list[str]
    cable_names: list[str]
    lengths: np.ndarray
    splits: list[str | None]


def read_cables_csv(path: str | os.PathLike[str]) -> CableTable:
    """Read and check cables.csv (module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: cables file not found (cables)")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise CaptureError(f"{path}: cannot read ({exc})") from None
    rows = [r for r in csv.reader(text.splitlines()) if any(c.strip() for c in r)]
    if len(rows) < 2:
        raise CaptureError(f"{path}: needs a header (name,<cable>,...) and at least one row")
    header = [c.strip() for c in rows[0]]
    split_col = header.index("split") if "split" in header else None
    cable_cols = [i for i in range(1, len(header)) if i != split_col]
    if not cable_cols:
        raise CaptureError(f"{path}: line 1: header has no cable columns (name,<cable>,...)")
    if _is_number(header[cable_cols[0]]):
        raise CaptureError(f"{path}: line 1: must be a header (name,<cable>,...), got {header}")
    names, lengths, splits = [], [], []
    for line, row in enumerate(rows[1:], start=2):
        cells = [c.strip() for c in row]
        if len(cells) != len(header):
            raise CaptureError(f"{path}: line {line}: {len(cells)} fields, the header has {len(header)}")
        name = cells[0]
        if not name:
            raise CaptureError(f"{path}: line {line}: {header[0]}: empty")
        if name in names:
            raise CaptureError(f"{path}: line {line}: {header[0]}: {name!r} appears twice")
        values = []
        for i in cable_cols:
            try:
                v = float(cells[i])
            except ValueError:
                raise CaptureError(f"{path}: line {line}: {header[i]}: not a number ({cells[i]!r})") from None
            if not math.isfinite(v) or v <= 0:
                raise CaptureError(
                    f"{path}: line {line}: {header[i]}: cable lengths are positive metres, got {v}"
                )
            values.append(v)
        split = None
        if split_col is not None:
            split = cells[split_col]
            if split not in ("train", "val", "test"):
                raise CaptureError(f"{path}: line {line}: split: expected train, val or test, got {split!r}")
        names.append(name)
        lengths.append(values)
        splits.append(split)
    return CableTable(path, names, [header[i] for i in cable_cols], np.array(lengths), splits)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def find_sources(videos: Path, table: CableTable) -> dict[str, Path]:
    """The video file or photo folder of every row of cables.csv.

    Raises:
        CaptureError: a row without its video, a video or photo folder without its row, or both a video
            and a photo folder for one row.
    """
    videos = Path(videos)
    if not videos.is_dir():
        raise FileNotFoundError(f"{videos}: videos folder not found (videos)")
    available: dict[str, list[Path]] = {}
    for p in sorted(videos.iterdir()):
        if p.name.startswith("."):
            continue
        is_video = p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES
        is_photos = p.is_dir() and any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.iterdir())
        if is_video or is_photos:
            available.setdefault(p.stem if is_video else p.name, []).append(p)
    sources: dict[str, Path] = {}
    missing = []
    for name in table.names:
        key = Path(name).stem if Path(name).suffix.lower() in VIDEO_SUFFIXES else name
        found = available.get(key, [])
        if len(found) > 1:
            raise CaptureError(
                f"{table.path}: row {name!r}: matches more than one source in {videos}: "
                f"{', '.join(p.name for p in found)}"
            )
        if not found:
            missing.append(name)
        else:
            sources[name] = found[0]
    if missing:
        raise CaptureError(
            f"{table.path}: rows without a video or photo folder in {videos}: {', '.join(missing)} "
            f"(looked for <name> with {', '.join(VIDEO_SUFFIXES)}, or a folder of images)"
        )
    used = {p for p in sources.values()}
    extra = [p.name for group in available.values() for p in group if p not in used]
    if extra:
        raise CaptureError(
            f"{videos}: videos / photo folders without a row in {table.path}: {', '.join(extra)} "
            "(add their cable lengths, or move them out of the folder)"
        )
    return sources


# ---------------------------------------------------------------- the import
@dataclass(frozen=True)
class ImportOptions:
    """Settings of `import_capture` (the `softnerf import-video` flags).

    Attributes:
        frames: frames kept per video (evenly spaced, the sharpest of each window); photo folders with
            more photos are thinned the same way.
        width: resize the frames to this width (pixels, aspect kept); None keeps them.
        segment: "color", "grabcut" or "sam".
        sam_checkpoint, sam_model: the SAM checkpoint file and its type (vit_h / vit_l / vit_b).
        hsv_low, hsv_high: the robot's colour range for colour keying (OpenCV HSV); None = automatic.
        test_configs: actuations held out for testing: names from cables.csv or 0-based row numbers.
        scale: a known distance in metres: the longest side of the robot's box at `scale_config`.
        scale_config: the actuation (name or row) that `scale` refers to; default the first.
        colmap_model: take the poses from this COLMAP model instead of running SfM.
        transforms: take the frames and poses from this nerfstudio transforms.json.
        sfm: pycolmap settings.
        min_registered: the share of each video's frames that must register.
        window: half-width of the sharp-frame search windows, share of the frame spacing.
        overwrite: replace an existing dataset at `out`.
    """

    frames: int = 22
    width: int | None = None
    segment: str = "color"
    sam_checkpoint: Path | None = None
    sam_model: str | None = None
    hsv_low: tuple[int, int, int] | None = None
    hsv_high: tuple[int, int, int] | None = None
    test_configs: tuple[str, ...] = ()
    scale: float | None = None
    scale_config: str | None = None
    colmap_model: Path | None = None
    transforms: Path | None = None
    sfm: SfMOptions = field(default_factory=SfMOptions)
    min_registered: float = 0.5
    window: float = 0.5
    overwrite: bool = False


@dataclass
class _Actuation:
    config: int
    name: str
    source: Path
    lengths: np.ndarray
    split: str
    frames: list[SelectedFrame] = field(default_factory=list)
    keys: list[str] = field(default_factory=list)  # image names "name/file" in the pose source
    masks: list[np.ndarray] = field(default_factory=list)


def _resolve_config(value: str, table: CableTable, what: str) -> int:
    if value in table.names:
        return table.names.index(value)
    try:
        k = int(value)
    except ValueError:
        raise ValueError(f"{what}: {value!r} is neither a name in {table.path} nor a row number") from None
    if not 0 <= k < len(table.names):
        raise ValueError(f"{what}: row {k} out of range (0..{len(table.names) - 1})")
    return k


def _splits(table: CableTable, test_configs: tuple[str, ...]) -> list[str]:
    test = {_resolve_config(v, table, "test_configs") for v in test_configs}
    splits = []
    for i, s in enumerate(table.splits):
        splits.append("test" if i in test else (s or "train"))
    if all(s != "train" for s in splits):
        raise ValueError("test_configs: every actuation is held out; at least one must be for training")
    return splits


def _frame_key(name: str, frame: SelectedFrame, is_video: bool) -> str:
    return f"{name}/{frame.index:06d}.png" if is_video else f"{name}/{frame.source.name}"


def _check_registered(acts: list[_Actuation], poses: PoseResult, min_registered: float, what: str) -> None:
    counts = {a.name: sum(k in poses.cameras for k in a.keys) for a in acts}
    bad = [a for a in acts if counts[a.name] < max(2, math.ceil(min_registered * len(a.keys)))]
    if bad:
        total = sum(counts.values())
        detail = ", ".join(f"{a.name}: {counts[a.name]} of {len(a.keys)}" for a in bad)
        extra = poses.info.get("reconstructions")
        models = f"; reconstructions (images each): {extra}" if extra else ""
        raise SfMError(
            f"{what} registered too few frames: {detail} (min_registered={min_registered:g} of each "
            f"video's frames; {total} of {sum(len(a.keys) for a in acts)} registered in all{models}). "
            "More texture in the background, more frames (--frames) or sharper video help."
        )


def _cable_range(lengths: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """[min, max] per cable of the recorded lengths; a cable that never changes gets +-1 mm."""
    rng = np.stack([lengths.min(axis=0), lengths.max(axis=0)], axis=1)
    flat = [int(i) for i in np.nonzero(rng[:, 1] - rng[:, 0] < 1e-9)[0]]
    rng[flat, 0] -= 1e-3
    rng[flat, 1] += 1e-3
    return rng, flat


def import_capture(
    out: str | os.PathLike[str],
    cables: str | os.PathLike[str],
    videos: str | os.PathLike[str] | None = None,
    options: ImportOptions = ImportOptions(),
    log: Callable[[str], None] | None = print,
) -> Path:
    """Import a real capture (videos or photo folders + cables.csv) as a dataset; see the module docstring.

    Args:
        out: the dataset folder to create.
        cables: cables.csv.
        videos: the folder of videos / photo folders (not needed with `options.transforms`).
        options: the settings.
        log: called with one line per stage (None = quiet).

    Returns:
        the dataset folder.

    Raises:
        CaptureError, VideoError, SfMError (ValueError): bad input; FileNotFoundError: a missing file.
        Nothing is written to `out` unless the import succeeds.
    """
    say = log or (lambda _msg: None)
    start = time.perf_counter()
    out = Path(out)
    check_target(out, options.overwrite)
    if options.frames < 2:
        raise ValueError(f"frames: keep at least 2 frames per video, got {options.frames}")
    if not 0.0 < options.min_registered <= 1.0:
        raise ValueError(f"min_registered: must be in (0, 1], got {options.min_registered}")
    if options.scale is not None and not (math.isfinite(options.scale) and options.scale > 0):
        raise ValueError(
            f"scale: the known distance must be a positive number of metres, got {options.scale}"
        )
    if options.colmap_model is not None and options.transforms is not None:
        raise ValueError("colmap_model, transforms: give at most one pose source")
    table = read_cables_csv(cables)
    splits = _splits(table, options.test_configs)
    scale_config = None
    if options.scale_config is not None:
        scale_config = _resolve_config(options.scale_config, table, "scale_config")
    segmenter = make_segmenter(
        options.segment, options.sam_checkpoint, options.hsv_low, options.hsv_high, options.sam_model
    )

    # Frames.
    acts: list[_Actuation]
    if options.transforms is not None:
        poses, files = read_nerfstudio_transforms(options.transforms)
        acts = _frames_from_transforms(table, splits, poses, files, options)
    else:
        if videos is None:
            raise ValueError("videos: the folder of videos or photo folders is needed (or give transforms)")
        sources = find_sources(Path(videos), table)
        acts = []
        for i, name in enumerate(table.names):
            src = sources[name]
            act = _Actuation(i, name, src, table.lengths[i], splits[i])
            act.frames = read_frames(src, options.frames, options.width, options.window)
            act.keys = [_frame_key(name, f, src.is_file()) for f in act.frames]
            acts.append(act)
            say(f"frames: {name}: {len(act.frames)} from {src.name}")
    sizes = {f.rgb.shape[:2] for a in acts for f in a.frames}
    if len(sizes) != 1:
        raise CaptureError(
            f"frames: the videos differ in size ({sorted(sizes)} as (h, w)); pass width=... to resize them"
        )

    # Masks.
    for act in acts:
        act.masks = [segmenter(f.rgb) for f in act.frames]
        empty = sum(not m.any() for m in act.masks)
        if empty == len(act.masks):
            raise CaptureError(
                f"segment: no robot found in any frame of {act.name} with {segmenter.name!r}; give the "
                "robot's colour (hsv_low, hsv_high), or use grabcut or sam"
            )
    say(f"masks: {sum(len(a.masks) for a in acts)} with {segmenter.name}")

    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".work", dir=out.parent))
    try:
        # Poses.
        if options.transforms is not None:
            what = "the transforms file"
        elif options.colmap_model is not None:
            poses = read_colmap_model(options.colmap_model)
            what = "the COLMAP model"
        else:
            images = {k: f.rgb for a in acts for k, f in zip(a.keys, a.frames)}
            masks = {k: m for a in acts for k, m in zip(a.keys, a.masks)}
            groups = {a.name: a.keys for a in acts}
            say(f"sfm: {len(images)} images ...")
            t0 = time.perf_counter()
            poses = run_sfm(work / "sfm", images, masks, groups, options.sfm)
            poses.info["seconds"] = round(time.perf_counter() - t0, 1)
            what = "structure from motion"
        _check_registered(acts, poses, options.min_registered, what)
        say(
            f"poses: {sum(k in poses.cameras for a in acts for k in a.keys)} of "
            f"{sum(len(a.keys) for a in acts)} frames registered ({poses.info.get('source', what)})"
        )

        # Undistort, normalise.
        views: dict[int, list[tuple[int, np.ndarray, np.ndarray, Camera]]] = {}
        distortion: dict[str, list[float]] = {}
        for act in acts:
            for k, (key, frame, mask) in enumerate(zip(act.keys, act.frames, act.masks)):
                cam = poses.cameras.get(key)
                if cam is None:
                    continue
                if (cam.width, cam.height) != (frame.rgb.shape[1], frame.rgb.shape[0]):
                    raise SfMError(
                        f"{key}: the pose source's camera is {cam.width}x{cam.height} but the frame is "
                        f"{frame.rgb.shape[1]}x{frame.rgb.shape[0]} (resized frames need a matching model)"
                    )
                if cam.has_distortion:
                    distortion[key] = [cam.k1, cam.k2, cam.p1, cam.p2, cam.k3]  # OpenCV's distCoeffs order
                rgb, m, pinhole = undistort(frame.rgb, mask, cam)
                views.setdefault(act.config, []).append((k, rgb, m, pinhole))
        norm = normalize_world(
            {c: [(cam, m) for _, _, m, cam in v] for c, v in views.items()},
            known_distance=options.scale,
            scale_config=scale_config,
        )
        units = "metres" if norm.metric else "unit box"
        say(f"world: scene box {np.round(norm.scene_box, 4).tolist()} ({units})")

        # Write.
        length_range, flat = _cable_range(table.lengths)
        meta = {
            "source": "real capture",
            "import": _import_record(table, options, poses, norm, distortion, flat, videos),
            "applied_transform": norm.matrix()[:3].tolist(),
        }
        if len(poses.points):
            meta["ply_file_path"] = SPARSE_POINTS_FILE
        writer = DatasetWriter(
            out,
            cable_names=table.cable_names,
            cable_length_range=length_range,
            scene_box=norm.scene_box,
            overwrite=options.overwrite,
            meta=meta,
        )
        with writer:
            sheet_rows = []
            n_views = max(len(a.frames) for a in acts)
            for act in acts:
                kept = views.get(act.config, [])
                for v, (_k, rgb, mask, cam) in enumerate(kept):
                    c2w = norm.apply_c2w(cam.c2w)
                    camera = Camera(c2w=c2w, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
                                    width=cam.width, height=cam.height)  # fmt: skip
                    writer.add_frame(
                        camera=camera, cable_lengths=act.lengths, config=act.config, split=act.split,
                        image=rgb, mask=mask, view=v, name=view_name(act.config, v, n_views),
                    )  # fmt: skip
                writer.add_config(
                    act.config,
                    name=act.name,
                    source=act.source.name,
                    frames=[act.frames[k].index for k, *_ in kept],
                    sharpness=[round(act.frames[k].sharpness, 2) for k, *_ in kept],
                    unregistered=[
                        act.frames[k].index
                        for k in range(len(act.frames))
                        if act.keys[k] not in poses.cameras
                    ],
                    robot_pixels=[int(m.sum()) for _, _, m, _ in kept],
                )
                if not act.source.is_file():  # photos: which file each view is
                    writer.add_config(act.config, files=[act.frames[k].source.name for k, *_ in kept])
                sheet_rows.append((act.name, [(rgb, m) for _, rgb, m, _ in kept]))
            write_png(writer.path("masks_preview.png"), mask_contact_sheet(sheet_rows))
            if len(poses.points):
                points = norm.apply_points(poses.points)
                write_point_cloud(writer.path(SPARSE_POINTS_FILE), points, poses.colors)
            if poses.model_dir is not None:
                shutil.copytree(poses.model_dir, writer.path("colmap"))
                write_compact_json(writer.path("colmap/frames.json"), _frames_index(acts, views, n_views))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    say(f"wrote {out} in {time.perf_counter() - start:.1f} s")
    return out


def _frames_from_transforms(
    table: CableTable, splits: list[str], poses: PoseResult, files: dict[str, Path], options: ImportOptions
) -> list[_Actuation]:
    """Actuations of a nerfstudio transforms.json: a frame belongs to the row named as its folder."""
    by_name: dict[str, list[str]] = {}
    for key in poses.cameras:
        by_name.setdefault(Path(key).parent.name, []).append(key)
    missing = [n for n in table.names if n not in by_name]
    if missing:
        raise CaptureError(
            f"{table.path}: rows without frames in {options.transforms}: {', '.join(missing)} (a frame "
            "belongs to the row named as the folder of its file_path)"
        )
    extra = sorted(set(by_name) - set(table.names))
    if extra:
        raise CaptureError(f"{options.transforms}: frames in folders without a row in {table.path}: {extra}")
    acts = []
    new_cameras: dict[str, Camera] = {}
    for i, name in enumerate(table.names):
        act = _Actuation(i, name, files[by_name[name][0]].parent, table.lengths[i], splits[i])
        for k, key in enumerate(sorted(by_name[name])):
            rgb = read_photo(files[key])
            if options.width is not None and rgb.shape[1] != options.width:
                raise ValueError("width: resizing is not supported with transforms (the poses fix the size)")
            act.frames.append(SelectedFrame(k, rgb, sharpness(rgb), files[key]))
            new_key = f"{name}/{files[key].name}"
            act.keys.append(new_key)
            new_cameras[new_key] = poses.cameras[key]
        acts.append(act)
    poses.cameras = new_cameras
    return acts


def _frames_index(acts: list[_Actuation], views: dict[int, list], n_views: int) -> dict[str, str]:
    """COLMAP image name -> dataset image file, for the model copied into colmap/."""
    index = {}
    for act in acts:
        for v, (k, *_rest) in enumerate(views.get(act.config, [])):
            index[act.keys[k]] = f"images/{view_name(act.config, v, n_views)}.png"
    return index


def _import_record(
    table: CableTable,
    options: ImportOptions,
    poses: PoseResult,
    norm: Normalization,
    distortion: dict[str, list[float]],
    flat: list[int],
    videos: Any,
) -> dict[str, Any]:
    settings = {
        "frames": options.frames,
        "width": options.width,
        "segment": options.segment,
        "sam_checkpoint": str(options.sam_checkpoint) if options.sam_checkpoint else None,
        "hsv_low": options.hsv_low,
        "hsv_high": options.hsv_high,
        "test_configs": list(options.test_configs),
        "scale": options.scale,
        "scale_config": options.scale_config,
        "min_registered": options.min_registered,
    }
    record: dict[str, Any] = {
        "cables_csv": str(table.path),
        "videos": str(videos) if videos is not None else None,
        "settings": settings,
        "poses": poses.info,
        "normalization": norm.to_dict(),
        "undistorted": bool(distortion),
        "cables_widened": [table.cable_names[i] for i in flat],
    }
    if distortion:
        first = next(iter(distortion.values()))
        # earlier imports wrote `distortion_k1_k2_p1_p2` (no k3); nothing in softnerf reads either key
        record["distortion_k1_k2_p1_p2_k3"] = first
    return record


__all__ = [
    "CableTable",
    "CaptureError",
    "ImportOptions",
    "VideoError",
    "find_sources",
    "import_capture",
    "list_photos",
    "read_cables_csv",
]
