"""The dataset on disk (docs/design.md "Dataset on disk"): writing it atomically and reading it back, checked.

Layout::

    transforms.json   cameras and frames, nerfstudio field names plus ours
    images/           RGB PNGs, c000_v00.png = configuration 0, view 0
    masks/            8-bit PNGs, 255 = robot, 0 = background
    depth/            optional 16-bit PNGs, depth along the viewing axis * 1 / depth_unit_scale_factor
                      (0 = no surface), as nerfstudio reads depth
    meshes/           ground-truth surface per configuration, c000.ply, metres (simulated data)
    robot.json        the robot description that produced the data (simulated data)

`transforms.json` holds the shared intrinsics at the top level (`camera_model`, `fl_x`, `fl_y`, `cx`,
`cy`, `w`, `h`, `k1`, `k2`, `p1`, `p2`, and `k3` when it is not zero; a frame may override any of them,
and both levels are read alike: `Camera.from_dict`, which refuses a lens it cannot model), `cable_names`,
`cable_length_range` ([min, max] per cable, metres), `scene_box` ([[xmin, ymin, zmin], [xmax, ymax,
zmax]], metres), `configs` (one record per configuration: id, cable lengths, split, mesh path and
whatever else the producer knows), and `frames`, each with `file_path`, `mask_path`,
`transform_matrix` (camera-to-world, OpenGL axes), `cable_lengths`, `config`, `split` and optionally
`depth_file_path` (datasets of format 1 called it `depth_path`; still read) and `view`.

For nerfstudio's own parser (`nerfstudio_keys`; nerfstudio 1.1.5, `Nerfstudio._generate_dataparser_outputs`
in nerfstudio/data/dataparsers/nerfstudio_dataparser.py) the top level also holds `train_filenames`,
`val_filenames`, `test_filenames` (it ignores a per-frame `split`), `orientation_override` ("none") and
`depth_unit_scale_factor` with its meaning in `depth_unit`; an imported capture adds `applied_transform`
and `ply_file_path` (softnerf.data.real.importer).

Masks are read in any of the common encodings (`decode_mask`): 0/255, 0/1, soft (thresholded at half
scale), 8- or 16-bit, grey, colour or alpha; a mask that looks inverted (most of the image border is
"robot") or whose values fit none of them stops the reader with a message naming the file.

Writing is crash-safe and exclusive: a writer holds the lock `.NAME.lock` next to the dataset, writes
into a hidden `.NAME.XXXXXXXX.tmp` folder, flushes it to the disk and renames it into place; an
overwrite first renames the old dataset to `.NAME.XXXXXXXX.old`, then the new one in, then deletes the
backup. The next writer into the same place restores or removes what a killed one left, and says so.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from softnerf.data.cameras import NERFSTUDIO_INTRINSIC_KEYS, Camera, CameraError
from softnerf.utils import (
    atomic_write_text,
    check_writable,
    fault_point,
    fsync_dir,
    fsync_file,
    hold_lock,
    json_ready,
    leftover_temps,
    make_temp_dir,
    temp_name,
)

log = logging.getLogger(__name__)

FORMAT_VERSION = 2  # 2: depth_file_path (was depth_path), the nerfstudio split lists, orientation_override
SPLITS: tuple[str, ...] = ("train", "val", "test")
DEPTH_UNIT_SCALE = 1e-4  # metres per unit of the 16-bit depth PNGs (0.1 mm, up to 6.5 m)
DEPTH_UNIT = (
    "depth_file_path PNGs: uint16, depth along the camera's viewing axis (z-depth, not ray length) in "
    "units of depth_unit_scale_factor metres; 0 = no surface. nerfstudio takes the unit from its own "
    "option (default 1e-3, millimetres): pass --depth-unit-scale-factor with this value"
)
DEPTH_KEYS = ("depth_file_path", "depth_path")  # nerfstudio's name first; format 1 wrote depth_path
# Top-level fields passed to every frame's camera: all that `Camera.from_dict` reads or refuses (k3, k4..k6,
# distortion_params included), so a shared lens term is never dropped unread.
INTRINSIC_KEYS = NERFSTUDIO_INTRINSIC_KEYS
CABLE_RANGE_TOLERANCE = 1e-6  # metres a frame's cable length may lie outside cable_length_range
INVERTED_BORDER_SHARE = 0.5  # a mask whose border is more "robot" than this is taken as inverted
# Sanity bounds on transforms.json (docs/reliability.md "Bad training data"): values past them are a unit
# or typing mistake, not a camera or a robot.
MAX_FOCAL_PER_WIDTH = 1e6  # a focal length over 1e6 x the image width (a 0.0001 degree field of view)
MIN_BOX_PIXELS = 1.0  # the scene box must span at least this many pixels in every camera that faces it
MAX_CAMERA_DISTANCE = 1000.0  # camera centres within this many scene-box diagonals of the box's centre
SCENE_BOX_SIZE_RANGE = (1e-4, 1e3)  # metres, each side of the scene box
# file_path / mask_path / depth_file_path / mesh_path absolute or leaving the dataset folder (..): refused
# unless this is "1" (or `load_dataset(..., allow_outside_paths=True)`)
ALLOW_OUTSIDE_ENV = "SOFTNERF_ALLOW_OUTSIDE_PATHS"


class DatasetError(ValueError):
    """A dataset folder that cannot be read; the message names the file and the field."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """A file the dataset needs does not exist."""


@dataclass(eq=False)
class Frame:
    """One image of one configuration.

    Attributes:
        index: position in `Dataset.frames` (and in transforms.json's `frames`).
        image_path: absolute path of the RGB image.
        mask_path: absolute path of the robot mask (255 = robot), or None.
        camera: the camera that took it.
        cable_lengths: (C,) the configuration's cable lengths, metres.
        config: integer id of the configuration (actuation).
        split: "train", "val" or "test".
        depth_path: absolute path of the 16-bit depth PNG, or None.
        depth_key: the transforms.json field it came from ("depth_file_path", or format 1's "depth_path").
    """

    index: int
    image_path: Path
    mask_path: Path | None
    camera: Camera
    cable_lengths: np.ndarray
    config: int
    split: str
    depth_path: Path | None = None
    depth_key: str = "depth_file_path"


@dataclass(eq=False)
class Dataset:
    """A dataset folder, read and checked by `load_dataset`.

    Attributes:
        root: the folder.
        frames: every frame, in file order.
        cable_names: one name per cable.
        cable_length_range: (C, 2) [min, max] per cable, metres.
        scene_box: (2, 3) [[xmin, ymin, zmin], [xmax, ymax, zmax]], metres.
        robot: the contents of robot.json, or None.
        meta: the top level of transforms.json (everything but `frames`).
    """

    root: Path
    frames: list[Frame]
    cable_names: list[str]
    cable_length_range: np.ndarray
    scene_box: np.ndarray
    robot: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_cables(self) -> int:
        return len(self.cable_names)

    def split(self, name: str) -> list[Frame]:
        """The frames of one split ("train", "val" or "test")."""
        if name not in SPLITS:
            raise ValueError(f"split: unknown split {name!r}; expected one of {', '.join(SPLITS)}")
        return [f for f in self.frames if f.split == name]

    def configs(self, split: str | None = None) -> dict[int, np.ndarray]:
        """Configuration id -> cable lengths (C,), sorted by id, optionally of one split only."""
        frames = self.frames if split is None else self.split(split)
        out: dict[int, np.ndarray] = {}
        for f in frames:
            out.setdefault(f.config, f.cable_lengths)
        return dict(sorted(out.items()))

    def frames_of(self, config: int) -> list[Frame]:
        """All frames (views) of one configuration."""
        return [f for f in self.frames if f.config == config]

    def load_image(self, frame: Frame) -> np.ndarray:
        """The frame's RGB image, (H, W, 3) uint8 (`decode_rgb`: 16-bit and float greyscale scaled)."""
        rgb = _read_image(frame.image_path, "file_path", decode_rgb)
        _check_shape(rgb.shape[:2], frame.camera, frame.image_path, "file_path")
        return rgb

    def load_mask(self, frame: Frame) -> np.ndarray:
        """The frame's robot mask, (H, W) bool (True = robot), from any encoding `decode_mask` reads."""
        if frame.mask_path is None:
            raise DatasetError(f"{self.root / 'transforms.json'}: frames[{frame.index}].mask_path: missing")
        path = frame.mask_path
        m = _read_image(path, "mask_path", lambda im: decode_mask(im, f"{path}: mask_path"))
        _check_shape(m.shape, frame.camera, path, "mask_path")
        return m

    def load_depth(self, frame: Frame) -> np.ndarray | None:
        """The frame's depth along the viewing axis, (H, W) float32 metres, inf where empty; or None."""
        if frame.depth_path is None:
            return None
        scale = float(self.meta.get("depth_unit_scale_factor", DEPTH_UNIT_SCALE))
        key = frame.depth_key
        raw = _read_image(frame.depth_path, key, lambda im: np.asarray(im).astype(np.float32))
        _check_shape(raw.shape[:2], frame.camera, frame.depth_path, key)
        return np.where(raw > 0, raw * scale, np.inf).astype(np.float32)

    def check_files(self, frames: list[Frame] | None = None) -> None:
        """Decode every image, mask and depth map of `frames` (default: all), as training and
        evaluation will: a truncated, unreadable or inverted file stops here, named, before long work.

        Raises:
            DatasetError: the first bad file (its path and field in the message).
        """
        frames = self.frames if frames is None else frames

        def check(frame: Frame) -> None:
            self.load_image(frame)
            if frame.mask_path is not None:
                self.load_mask(frame)
            self.load_depth(frame)

        with ThreadPoolExecutor(max_workers=4) as pool:
            list(pool.map(check, frames))

    def config_info(self, config: int) -> dict[str, Any]:
        """What transforms.json's `configs` records about a configuration (simulated data: achieved
        cable lengths, tensions, the backbone `centerline` (K, 3), ...); {} if nothing."""
        for record in self.meta.get("configs", []):
            if record.get("config") == config:
                return dict(record)
        return {}

    def mesh_path(self, config: int) -> Path | None:
        """The ground-truth mesh of a configuration (simulated data), or None."""
        record = self.config_info(config)
        if record.get("mesh_path"):
            path = self.root / record["mesh_path"]
            return path if path.is_file() else None
        path = self.root / "meshes" / f"{config_name(config)}.ply"
        return path if path.is_file() else None


def _check_shape(hw: tuple[int, ...], camera: Camera, path: Path, key: str) -> None:
    if tuple(hw) != (camera.height, camera.width):
        raise DatasetError(
            f"{path}: {key}: image is {hw[1]}x{hw[0]} (w x h), "
            f"but the camera says {camera.width}x{camera.height}"
        )


def _read_image(path: Path, key: str, decode: Any) -> Any:
    """`decode(im)` of the image at `path`; a DatasetError naming the file and field if it cannot be read
    (missing, a folder, truncated, not an image: Pillow raises many kinds of error on corrupt data)."""
    try:
        with Image.open(path) as im:
            if im.format == "PNG":
                im.verify()  # chunk CRCs: a damaged PNG stops here instead of decoding to wrong pixels
        with Image.open(path) as im:
            return decode(im)
    except DatasetError:
        raise
    except FileNotFoundError:
        raise DatasetNotFoundError(f"{path}: {key}: file not found") from None
    except IsADirectoryError:
        raise DatasetError(f"{path}: {key}: is a folder, not an image") from None
    except Exception as exc:  # noqa: BLE001 - OSError, SyntaxError, zlib.error, DecompressionBombError...
        raise DatasetError(f"{path}: {key}: cannot read the image ({type(exc).__name__}: {exc})") from None


_SIXTEEN_BIT_MODES = ("I;16", "I;16B", "I;16L", "I;16N")


def decode_rgb(im: Image.Image) -> np.ndarray:
    """An image -> (H, W, 3) uint8 RGB. Pillow's own `convert("RGB")` clips 16-bit (mode I;16) and 32-bit
    (I) greyscale at 255, which turns a 16-bit photo solid white: here 16-bit values are scaled to 8 bits
    (v / 257, rounded), as is mode I when it holds values above 255 (else it is taken as 8-bit values);
    a float image (F) is taken as 0..1 when its maximum is at most 1, else as 0..255."""
    if im.mode in _SIXTEEN_BIT_MODES or im.mode == "I":
        a = np.asarray(im).astype(np.int64)
        lo, hi = int(a.min(initial=0)), int(a.max(initial=0))
        if lo < 0 or hi > 65535:
            raise ValueError(f"{im.mode} values {lo}..{hi} out of the 16-bit range")
        grey = np.rint(a / 257.0) if im.mode in _SIXTEEN_BIT_MODES or hi > 255 else a
    elif im.mode == "F":
        f = np.asarray(im, dtype=np.float64)
        if not np.all(np.isfinite(f)):
            raise ValueError("float image holds NaN or inf")
        grey = np.rint(f * 255.0) if f.max(initial=0.0) <= 1.0 else np.rint(f)
    else:
        return np.asarray(im.convert("RGB"))
    grey = np.clip(grey, 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def decode_mask(im: Image.Image, where: str) -> np.ndarray:
    """A mask image -> (H, W) bool, True = robot, whatever its encoding:

    - 0/255 (this format), 0/1 (common elsewhere), 0/65535 (16 bit): read exactly;
    - soft masks (anti-aliased or probabilities over the full 0..255 / 0..65535 scale): robot where the
      value is above half scale;
    - grey, palette, RGB (the brightest channel) or the alpha channel when the colour is constant.

    Raises:
        DatasetError (naming `where`): values that fit none of these (e.g. labels 0/2, or a soft mask
        that never reaches half scale), or a mask that looks inverted: more than half of the image
        border is "robot" (the robot is in the middle of a view; masks must hold robot = 255 or 1).
    """
    a = _mask_values(im)
    full = 255 if a.dtype == np.uint8 else (65535 if a.max(initial=0) > 255 else 255)
    if a.dtype == np.uint8:
        counts = np.bincount(a.ravel(), minlength=256)
        present = np.flatnonzero(counts)
    else:
        present = np.unique(a)
    top = float(present.max(initial=0))
    if set(present.tolist()) <= {0, 1}:
        mask = a == 1
    elif set(present.tolist()) <= {0, full}:
        mask = a == full
    elif top > full / 2:
        mask = a > full / 2
    else:
        raise DatasetError(
            f"{where}: mask values {_value_list(present)} are neither 0/1, 0/{full} nor a soft mask over "
            f"0..{full}; store robot = 255 (or 1), background = 0"
        )
    h, w = mask.shape
    b = max(1, min(h, w) // 32)
    border = np.concatenate([mask[:b].ravel(), mask[-b:].ravel(), mask[:, :b].ravel(), mask[:, -b:].ravel()])
    share = float(border.mean()) if border.size else 0.0
    if share > INVERTED_BORDER_SHARE:
        raise DatasetError(
            f"{where}: the mask looks inverted ({share:.0%} of the image border is robot); masks must "
            "hold robot = 255 (or 1), background = 0"
        )
    return mask


def _mask_values(im: Image.Image) -> np.ndarray:
    """The one channel of a mask image that carries it: uint8, or uint16/int32 for 16-bit images."""
    if im.mode == "1":
        return np.asarray(im).astype(np.uint8)
    if im.mode in ("I", "I;16", "I;16B", "I;16L", "I;16N"):
        a = np.asarray(im)
        if a.min(initial=0) < 0 or a.max(initial=0) > 65535:
            raise ValueError(f"32-bit values {int(a.min())}..{int(a.max())} out of the 16-bit range")
        return a.astype(np.int32)
    if im.mode == "F":
        a = np.asarray(im, dtype=np.float64)
        a = a * 255.0 if a.max(initial=0.0) <= 1.0 else a
        return np.clip(np.rint(a), 0, 255).astype(np.uint8)
    rgba = np.asarray(im.convert("RGBA"))
    colour = rgba[..., :3].max(axis=-1)
    has_alpha = "A" in im.mode or "transparency" in im.info
    if has_alpha and colour.min() == colour.max() and rgba[..., 3].min() != rgba[..., 3].max():
        return np.ascontiguousarray(rgba[..., 3])
    return np.ascontiguousarray(colour)


def _value_list(values: np.ndarray, n: int = 6) -> str:
    vals = [int(v) for v in values[:n]]
    return "{" + ", ".join(map(str, vals)) + (", ...}" if len(values) > n else "}")


def config_name(config: int) -> str:
    return f"c{config:03d}"


def view_name(config: int, view: int, n_views: int = 100) -> str:
    width = max(2, len(str(max(n_views - 1, 0))))
    return f"{config_name(config)}_v{view:0{width}d}"


# ---------------------------------------------------------------- reading
def _is_number(value: Any) -> bool:
    """A JSON number: int or float, not a bool (JSON true / false) nor a string."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def _all_numbers(value: Any) -> bool:
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return _is_number(value)


def _finite_array(value: Any, where: str, shape: tuple[int | None, ...] | None = None) -> np.ndarray:
    if not isinstance(value, list) or not _all_numbers(value):
        raise DatasetError(f"{where}: not an array of numbers ({value!r:.80})")
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: not an array of numbers ({value!r:.80})") from None
    if shape is not None and (
        a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape))
    ):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise DatasetError(f"{where}: expected shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DatasetError(f"{where}: contains NaN or inf")
    return a


def _image_size(path: Path, where: str) -> tuple[int, int]:
    if path.is_dir():
        raise DatasetError(f"{where}: {path} is a folder, not an image")
    if not path.is_file():
        raise DatasetNotFoundError(f"{where}: file not found: {path}")
    try:
        with Image.open(path) as im:  # reads the header only
            return im.size
    except Exception as exc:  # noqa: BLE001 - Pillow raises many kinds of error on a corrupt header
        raise DatasetError(f"{where}: cannot read image {path} ({type(exc).__name__}: {exc})") from None


_NUMERIC_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "p1", "p2", "k4", "k5", "k6")


def _check_intrinsics(rec: dict[str, Any], defaults: dict[str, Any], where: str, tf_path: Path) -> None:
    """Strict JSON types and ranges of the intrinsics a frame uses (its own or the top level's): the
    camera itself would take "80", true or a negative size without a word."""
    for key in _NUMERIC_INTRINSICS:
        if key in rec:
            value, at = rec[key], f"{where}.{key}"
        elif key in defaults:
            value, at = defaults[key], f"{tf_path}: {key}"
        else:
            continue
        if not _is_number(value):
            raise DatasetError(f"{at}: not a number ({value!r:.80})")
        if not np.isfinite(value):
            raise DatasetError(f"{at}: must be finite, got {value!r}")
        if key in ("fl_x", "fl_y") and value <= 0:
            raise DatasetError(f"{at}: focal length must be positive, got {value!r}")
        if key in ("w", "h") and (value != int(value) or value < 1):
            raise DatasetError(f"{at}: image size must be a positive integer, got {value!r}")
    for key, size_key in (("fl_x", "w"), ("fl_y", "h")):
        value = rec.get(key, defaults.get(key))
        size = rec.get(size_key, defaults.get(size_key))
        if _is_number(value) and _is_number(size) and value > MAX_FOCAL_PER_WIDTH * size:
            at = f"{where}.{key}" if key in rec else f"{tf_path}: {key}"
            raise DatasetError(
                f"{at}: focal length {value:.6g} px is over {MAX_FOCAL_PER_WIDTH:g} x the image size "
                f"({size_key} = {size:g}); focal lengths are in pixels"
            )
    model = rec.get("camera_model", defaults.get("camera_model", "OPENCV"))
    if not isinstance(model, str):
        at = f"{where}.camera_model" if "camera_model" in rec else f"{tf_path}: camera_model"
        raise DatasetError(f"{at}: not a string ({model!r:.80})")
    pose = rec.get("transform_matrix")
    if "transform_matrix" in rec and not (isinstance(pose, list) and _all_numbers(pose)):
        raise DatasetError(f"{where}.transform_matrix: not a matrix of numbers ({pose!r:.80})")


def camera_error_at(exc: ValueError, tf_path: Path, where: str) -> str:
    """A `Camera.from_dict` error placed in its transforms.json: a top-level field's (the message starts
    "<field> (top level)") as `<tf_path>: <field>: ...`, a frame's own as `<where>.<field>: ...`."""
    message = str(exc)
    name, sep, rest = message.partition(": ")
    if sep and " (top level)" in name:
        return f"{tf_path}: {name.replace(' (top level)', '')}: {rest}"
    return f"{where}.{message}"


def _relative_path(
    rec: dict[str, Any], key: str, where: str, required: bool, allow_outside: bool = False
) -> str | None:
    value = rec.get(key)
    if value is None or (value == "" and not required):
        if required:
            raise DatasetError(f"{where}.{key}: missing")
        return None
    if not isinstance(value, str) or not value:
        raise DatasetError(f"{where}.{key}: expected a file path (a non-empty string), got {value!r:.80}")
    if not allow_outside:
        check_inside(value, f"{where}.{key}")
    return value


def outside_paths_allowed(allow: bool | None = None) -> bool:
    """`allow`, or where it is None whether SOFTNERF_ALLOW_OUTSIDE_PATHS is "1" (or "true", "yes")."""
    if allow is not None:
        return bool(allow)
    return os.environ.get(ALLOW_OUTSIDE_ENV, "").strip().lower() in ("1", "true", "yes")


def check_inside(value: str, where: str) -> None:
    """Refuse a dataset path (`value`, as written in transforms.json) that is absolute or leaves the
    dataset folder through `..`: a transforms.json from elsewhere must not make a command read, or show,
    any file the user can read. Checked on the text (a symlink inside the folder is followed)."""
    if os.path.isabs(value):
        why = "is an absolute path"
    elif os.path.normpath(value).split(os.sep)[0] == os.pardir:
        why = "leaves the dataset folder (..)"
    else:
        return
    raise DatasetError(
        f"{where}: {value!r:.120} {why}; paths are relative to the dataset folder "
        f"(set {ALLOW_OUTSIDE_ENV}=1 to read files outside it)"
    )


def load_dataset(
    root: str | os.PathLike[str], check_images: bool = True, allow_outside_paths: bool | None = None
) -> Dataset:
    """Read and check a dataset folder.

    Args:
        root: the folder holding transforms.json.
        check_images: also check that every image and mask exists and has the camera's size (reads
            PNG headers only), and that not every training mask is empty (decodes masks until one holds
            a robot pixel: usually the first).
        allow_outside_paths: read files that transforms.json names outside the folder (absolute paths,
            `..`); None: only when SOFTNERF_ALLOW_OUTSIDE_PATHS=1.

    Raises:
        DatasetError: anything missing or inconsistent; the message names the file and the field.
    """
    root = Path(root)
    allow_outside = outside_paths_allowed(allow_outside_paths)
    tf_path = root / "transforms.json"
    if not tf_path.is_file():
        backups = leftover_temps(root, (".old",))
        if not root.exists() and backups:
            raise DatasetNotFoundError(
                f"{root}: not found; an interrupted overwrite left the previous dataset in {backups[-1]} "
                "(the next `softnerf simulate` into this place restores it, or rename it back)"
            )
        raise DatasetNotFoundError(f"{tf_path}: transforms.json not found (is {root} a dataset folder?)")
    meta = read_json(tf_path)
    if not isinstance(meta, dict):
        raise DatasetError(f"{tf_path}: top level must be a JSON object")
    raw_frames = meta.pop("frames", None)
    if not isinstance(raw_frames, list) or not raw_frames:
        raise DatasetError(f"{tf_path}: frames: missing or empty")

    defaults = {k: meta[k] for k in INTRINSIC_KEYS if k in meta}
    frames: list[Frame] = []
    n_cables: int | None = None
    lengths_of_config: dict[int, np.ndarray] = {}
    if "cable_names" in meta:
        names = meta["cable_names"]
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise DatasetError(f"{tf_path}: cable_names: expected a non-empty list of strings")
        n_cables = len(names)

    image_of: dict[str, int] = {}  # normalised file_path -> the first frame that has it
    for i, rec in enumerate(raw_frames):
        where = f"{tf_path}: frames[{i}]"
        if not isinstance(rec, dict):
            raise DatasetError(f"{where}: expected a JSON object")
        file_rel = _relative_path(rec, "file_path", where, required=True, allow_outside=allow_outside)
        assert file_rel is not None
        mask_rel = _relative_path(rec, "mask_path", where, required=False, allow_outside=allow_outside)
        depth_key = next((k for k in DEPTH_KEYS if k in rec), DEPTH_KEYS[0])
        depth_rel = _relative_path(rec, depth_key, where, required=False, allow_outside=allow_outside)
        first = image_of.setdefault(os.path.normpath(file_rel), i)
        if first != i:
            raise DatasetError(
                f"{where}.file_path: {file_rel!r:.120} is also frames[{first}]'s file_path; one image "
                "cannot be two frames (give each its own file)"
            )
        _check_intrinsics(rec, defaults, where, tf_path)
        try:
            camera = Camera.from_dict(rec, defaults)
        except CameraError as exc:
            raise DatasetError(camera_error_at(exc, tf_path, where)) from None
        if not (0 <= camera.cx <= camera.width and 0 <= camera.cy <= camera.height):
            raise DatasetError(
                f"{where}: cx, cy: the principal point ({camera.cx:g}, {camera.cy:g}) lies outside the "
                f"{camera.width}x{camera.height} image"
            )
        if "cable_lengths" not in rec:
            raise DatasetError(f"{where}.cable_lengths: missing")
        lengths = _finite_array(rec["cable_lengths"], f"{where}.cable_lengths", (None,))
        if n_cables is None:
            n_cables = len(lengths)
        if len(lengths) != n_cables or n_cables == 0:
            raise DatasetError(
                f"{where}.cable_lengths: {len(lengths)} cables, but the dataset has {n_cables} "
                "(cable_names / earlier frames)"
            )
        config = rec.get("config")
        if isinstance(config, bool) or not isinstance(config, int) or config < 0:
            raise DatasetError(f"{where}.config: missing or not an integer >= 0 ({config!r:.80})")
        split = rec.get("split")
        if not isinstance(split, str) or split not in SPLITS:
            raise DatasetError(
                f"{where}.split: unknown split {split!r:.80}; expected one of {', '.join(SPLITS)}"
            )
        if config in lengths_of_config:
            if not np.allclose(lengths_of_config[config], lengths, rtol=0.0, atol=1e-9):
                raise DatasetError(f"{where}.cable_lengths: differ from earlier frames of config {config}")
        else:
            lengths_of_config[config] = lengths

        image_path = root / file_rel
        mask_path = root / mask_rel if mask_rel is not None else None
        depth_path = root / depth_rel if depth_rel is not None else None
        if check_images:
            for key, path in (
                ("file_path", image_path),
                ("mask_path", mask_path),
                (depth_key, depth_path),
            ):
                if path is None:
                    continue
                w, h = _image_size(path, f"{where}.{key}")
                if (w, h) != (camera.width, camera.height):
                    raise DatasetError(
                        f"{where}.{key}: {path.name} is {w}x{h} but the camera (w, h) is "
                        f"{camera.width}x{camera.height}"
                    )
        frames.append(Frame(i, image_path, mask_path, camera, lengths, config, split, depth_path, depth_key))

    assert n_cables is not None
    cable_names = list(meta.get("cable_names") or [f"cable{k}" for k in range(n_cables)])
    if "cable_length_range" in meta:
        length_range = _finite_array(
            meta["cable_length_range"], f"{tf_path}: cable_length_range", (n_cables, 2)
        )
        if np.any(length_range[:, 1] < length_range[:, 0]):
            raise DatasetError(f"{tf_path}: cable_length_range: a [min, max] pair has max < min")
        if np.any(length_range <= 0):
            raise DatasetError(f"{tf_path}: cable_length_range: cable lengths must be positive (metres)")
        for frame in frames:
            _check_in_range(frame, length_range, cable_names, tf_path)
    else:
        stacked = np.stack(list(lengths_of_config.values()))
        length_range = np.stack([stacked.min(axis=0), stacked.max(axis=0)], axis=1)
    if "scene_box" not in meta:
        raise DatasetError(
            f"{tf_path}: scene_box: missing ([[xmin, ymin, zmin], [xmax, ymax, zmax]], metres)"
        )
    scene_box = _finite_array(meta["scene_box"], f"{tf_path}: scene_box", (2, 3))
    if np.any(scene_box[1] <= scene_box[0]):
        raise DatasetError(
            f"{tf_path}: scene_box: max corner must exceed min corner, got {scene_box.tolist()}"
        )
    sides = scene_box[1] - scene_box[0]
    lo, hi = SCENE_BOX_SIZE_RANGE
    if sides.min() < lo or sides.max() > hi or not np.all(np.isfinite(sides)):
        raise DatasetError(
            f"{tf_path}: scene_box: sides {np.array2string(sides, precision=4)} m; each must lie in "
            f"[{lo:g}, {hi:g}] m (metres, around the robot)"
        )
    _check_cameras_see_box(frames, scene_box, tf_path)

    _check_meta(meta, tf_path, allow_outside)
    if check_images:
        _check_some_mask_has_robot(root, frames)
    robot_path = root / "robot.json"
    robot = read_json(robot_path) if robot_path.is_file() else None
    if robot is not None and not isinstance(robot, dict):
        raise DatasetError(f"{robot_path}: top level must be a JSON object")
    return Dataset(root, frames, cable_names, length_range, scene_box, robot, meta)


def _box_in_camera(camera: Camera, corners: np.ndarray) -> tuple[float, bool] | None:
    """How the 8 `corners` of the scene box project (pinhole, lens distortion left out): (the larger side
    of their bounding box in pixels, whether it overlaps the image): (inf, False) when the whole box lies
    behind the camera, None when only some corners do (it sits in or next to the box, which then fills
    much of the view)."""
    rot, eye = camera.c2w[:3, :3], camera.c2w[:3, 3]
    local = (corners - eye) @ rot  # camera frame, OpenGL axes: it looks along -Z
    depth = -local[:, 2]
    if np.all(depth <= 0):
        return float("inf"), False
    if np.any(depth <= 0):
        return None
    u = camera.cx + camera.fx * local[:, 0] / depth
    v = camera.cy - camera.fy * local[:, 1] / depth
    span = float(max(np.ptp(u), np.ptp(v)))
    overlaps = u.max() >= 0 and u.min() <= camera.width and v.max() >= 0 and v.min() <= camera.height
    return span, bool(overlaps)


def _check_cameras_see_box(frames: list[Frame], box: np.ndarray, tf_path: Path) -> None:
    """Every camera against the scene box: its centre within MAX_CAMERA_DISTANCE box diagonals of the
    box's centre, and the box at least MIN_BOX_PIXELS across in its image (else a focal length or a pose
    in the wrong units): errors. A camera whose image misses the box entirely still trains (its rays see
    background only): one warning for all such frames."""
    centre, diagonal = box.mean(axis=0), float(np.linalg.norm(box[1] - box[0]))
    corners = np.array([[box[i][0], box[j][1], box[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    blind: list[int] = []
    for f in frames:
        where = f"{tf_path}: frames[{f.index}]"
        offset = np.abs(f.camera.c2w[:3, 3] - centre)
        scale = float(offset.max())
        distance = scale * float(np.linalg.norm(offset / scale)) if scale > 0 else 0.0  # no overflow
        if not distance <= MAX_CAMERA_DISTANCE * diagonal:
            raise DatasetError(
                f"{where}.transform_matrix: the camera is {distance:.4g} m from the scene_box's centre, over "
                f"{MAX_CAMERA_DISTANCE:g} x the box's diagonal ({diagonal:.4g} m); poses and scene_box are "
                "in metres"
            )
        seen = _box_in_camera(f.camera, corners)
        if seen is None:
            continue
        span, overlaps = seen
        if span < MIN_BOX_PIXELS:
            raise DatasetError(
                f"{where}: fl_x, fl_y, transform_matrix: the scene_box spans {span:.3g} px of the "
                f"{f.camera.width}x{f.camera.height} image (focal {f.camera.fx:.4g} px, {distance:.4g} m "
                f"away); the camera cannot see the robot"
            )
        if not overlaps:
            blind.append(f.index)
    if blind:
        log.warning(
            "%s: frames%s: the scene_box lies outside the image of %d of %d cameras; those views show "
            "background only (check transform_matrix and scene_box)",
            tf_path, blind[:8], len(blind), len(frames),
        )  # fmt: skip


def _check_some_mask_has_robot(root: Path, frames: list[Frame]) -> None:
    """Refuse a dataset whose training masks are all empty (not one robot pixel): training on it learns
    nothing. Decodes masks in order until one holds the robot (usually the first); a mask that cannot be
    decoded is left to the reader that needs it, which names it."""
    train = [f for f in frames if f.split == "train" and f.mask_path is not None]
    if not train:
        return
    for f in train:
        path = f.mask_path
        assert path is not None
        try:
            mask = _read_image(path, "mask_path", lambda im, p=path: decode_mask(im, f"{p}: mask_path"))
        except DatasetError:
            return
        if mask.any():
            return
    raise DatasetError(
        f"{root}: mask_path: every training mask is empty ({len(train)} masks, e.g. {train[0].mask_path}, "
        "hold no robot pixel); masks must hold robot = 255 (or 1), background = 0"
    )


def _check_in_range(frame: Frame, length_range: np.ndarray, names: list[str], tf_path: Path) -> None:
    """A frame's cable lengths must lie in the dataset's own cable_length_range (an error, as `softnerf
    plan` refuses targets outside the robot's range: a model is normalised to that range)."""
    lo, hi = length_range[:, 0], length_range[:, 1]
    tol = CABLE_RANGE_TOLERANCE
    bad = np.flatnonzero((frame.cable_lengths < lo - tol) | (frame.cable_lengths > hi + tol))
    if bad.size:
        k = int(bad[0])
        raise DatasetError(
            f"{tf_path}: frames[{frame.index}].cable_lengths: cable {k} ({names[k]}) = "
            f"{frame.cable_lengths[k]:.6g} m is outside cable_length_range [{lo[k]:.6g}, {hi[k]:.6g}] m"
        )


def _check_meta(meta: dict[str, Any], tf_path: Path, allow_outside: bool = False) -> None:
    """The optional top-level fields the readers use later (configs, depth_unit_scale_factor)."""
    if "configs" in meta:
        configs = meta["configs"]
        if not isinstance(configs, list):
            raise DatasetError(f"{tf_path}: configs: expected a list of objects")
        for i, record in enumerate(configs):
            if not isinstance(record, dict):
                raise DatasetError(f"{tf_path}: configs[{i}]: expected a JSON object")
            cid = record.get("config")
            if isinstance(cid, bool) or not isinstance(cid, int):
                raise DatasetError(f"{tf_path}: configs[{i}].config: missing or not an integer ({cid!r:.80})")
            mesh = record.get("mesh_path")
            if mesh is not None and not isinstance(mesh, str):
                raise DatasetError(f"{tf_path}: configs[{i}].mesh_path: expected a string ({mesh!r:.80})")
            if mesh and not allow_outside:
                check_inside(mesh, f"{tf_path}: configs[{i}].mesh_path")
    if "depth_unit_scale_factor" in meta:
        scale = meta["depth_unit_scale_factor"]
        if not _is_number(scale) or not np.isfinite(scale) or scale <= 0:
            raise DatasetError(f"{tf_path}: depth_unit_scale_factor: expected a number > 0 ({scale!r:.80})")


def transforms_fingerprint(root: str | os.PathLike[str]) -> str:
    """The SHA-256 of a dataset's transforms.json: its identity for a run's --resume."""
    return hashlib.sha256((Path(root) / "transforms.json").read_bytes()).hexdigest()


def files_fingerprint(dataset: Dataset, splits: tuple[str, ...] = ("train", "val")) -> dict[str, str]:
    """{path relative to the dataset: SHA-256} of the images, masks and depths of the frames a training
    reads (`splits`): with transforms.json's, a run's dataset for --resume, so that a mask edited in
    place is noticed. A file outside the dataset (SOFTNERF_ALLOW_OUTSIDE_PATHS) keeps its absolute path."""
    hashes = {}
    root = Path(dataset.root).resolve()
    for frame in dataset.frames:
        if frame.split not in splits:
            continue
        for path in (frame.image_path, frame.mask_path, frame.depth_path):
            if path is None:
                continue
            path = Path(path).resolve()
            name = str(path.relative_to(root)) if path.is_relative_to(root) else str(path)
            if name not in hashes:
                hashes[name] = hashlib.sha256(path.read_bytes()).hexdigest()
    return hashes


# ---------------------------------------------------------------- writing
def write_png(path: Path, array: np.ndarray) -> None:
    """Write an 8-bit (H, W), (H, W, 3) or 16-bit (H, W) image as PNG."""
    Image.fromarray(np.ascontiguousarray(array)).save(path, format="PNG", compress_level=1)


def encode_mask(mask: np.ndarray) -> np.ndarray:
    return np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8)


def encode_depth(depth: np.ndarray, scale: float = DEPTH_UNIT_SCALE) -> np.ndarray:
    """Metres (inf / 0 / NaN = nothing) -> uint16 units of `scale` metres, 0 = nothing."""
    d = np.asarray(depth, dtype=np.float64)
    units = np.where(np.isfinite(d) & (d > 0), np.rint(d / scale), 0.0)
    return np.clip(units, 0, np.iinfo(np.uint16).max).astype(np.uint16)


def write_point_cloud(path: Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write (P, 3) points with (P, 3) uint8 colours (None or empty: grey) as a binary PLY: float x, y, z
    and uchar red, green, blue, the vertex properties nerfstudio's point loader reads (open3d)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if colors is None or len(colors) == 0:
        colors = np.full(points.shape, 128, dtype=np.uint8)
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    if len(colors) != len(points):
        raise ValueError(f"colors: {len(colors)} colours for {len(points)} points")
    if not np.all(np.isfinite(points)):
        raise ValueError("points: contain NaN or inf")
    vertex = np.empty(
        len(points), dtype=[(k, "<f4") for k in "xyz"] + [(k, "u1") for k in ("red", "green", "blue")]
    )
    for i, k in enumerate("xyz"):
        vertex[k] = points[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        vertex[k] = colors[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    Path(path).write_bytes(header.encode("ascii") + vertex.tobytes())


def _dumps(value: Any, indent: int = 0) -> str:
    """JSON with objects spread over lines but every list of numbers, and every element of a list of
    objects (e.g. a frame), on one line: readable and a fraction of `indent=2`'s size."""
    pad = "  " * (indent + 1)
    if isinstance(value, dict) and value:
        items = [f"{pad}{json.dumps(k)}: {_dumps(v, indent + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        lines = ",\n".join(pad + json.dumps(v, allow_nan=False) for v in value)
        return "[\n" + lines + "\n" + "  " * indent + "]"
    return json.dumps(value, allow_nan=False)


def write_compact_json(path: Path, data: Any) -> None:
    """Write `data` atomically as strict JSON in the compact layout of `_dumps` (non-finite numbers raise)."""
    atomic_write_text(Path(path), _dumps(json_ready(data, nonfinite="raise")) + "\n")


def read_json(path: Path, error: type[ValueError] = DatasetError) -> Any:
    """The parsed contents of a JSON file; `error`, naming the file, when it cannot be read or parsed."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from None


def dataset_lock(out: str | os.PathLike[str]) -> Any:
    """The exclusive lock of a dataset being written (`.NAME.lock` next to it), a context manager: a
    second writer into the same place is refused, naming the holder's PID (see `hold_lock`)."""
    out = Path(out)
    return hold_lock(out.parent / f".{out.name}.lock", f"dataset {out}")


def recover_target(out: str | os.PathLike[str]) -> list[str]:
    """Tidy what a killed writer left next to `out`, saying so (a warning each); call it holding
    `dataset_lock(out)`. A backup of an interrupted overwrite (`.NAME.XXXXXXXX.old`) is renamed back
    to `out` if `out` is missing (the previous dataset is restored), else deleted; unfinished
    `.NAME.XXXXXXXX.tmp` folders are deleted. Returns the messages."""
    out = Path(out)
    said = []
    for backup in leftover_temps(out, (".old",)):
        inner = backup / "data" if (backup / "data").is_dir() else backup  # older writers nested it
        if not out.exists() and (inner / "transforms.json").is_file():
            os.replace(inner, out)
            fsync_dir(out.parent)
            if inner is not backup:
                shutil.rmtree(backup, ignore_errors=True)
            said.append(
                f"{out}: restored the previous dataset from {backup.name}, left by an interrupted overwrite"
            )
        else:
            shutil.rmtree(backup, ignore_errors=True)
            said.append(f"{out}: removed {backup.name}, the backup left by an interrupted overwrite")
    for tmp in leftover_temps(out, (".tmp",)):
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        said.append(f"{out}: removed {tmp.name}, left unfinished by an interrupted run")
    for message in said:
        log.warning("%s", message)
    return said


def nerfstudio_keys(frames: list[dict[str, Any]]) -> dict[str, Any]:
    """The top-level transforms.json fields that make nerfstudio's own parser read a dataset right, from
    the frame records (`file_path`, `split`, `config`, in file order).

    What nerfstudio 1.1.5 does with them (`Nerfstudio._generate_dataparser_outputs`,
    nerfstudio/data/dataparsers/nerfstudio_dataparser.py):

    - `train_filenames`, `val_filenames`, `test_filenames`: it ignores a per-frame `split`, and without
      these lists splits 90/10 by sorted file name. With them it loads, for the split it is asked for
      ("train" to train, "val" for ns-train's evaluations, "test" for ns-eval), the frames whose
      `file_path` is in the list, both resolved against the dataset folder by `_get_fname`: the lists
      hold the frames' `file_path` strings as written. Once one list exists, a split without its list
      is a RuntimeError, so all three are written.
      train: every `split: train` frame. val: the `split: val` frames if any, else one view of each
      training configuration (the i-th configuration's i-th view, modulo its views, so the angles
      rotate); those frames stay in train and keep `split: train`: softnerf trains on every train frame,
      and the val list is only nerfstudio's view of the training progress. test: the `split: test`
      frames (held-out configurations), or the val list when there are none (an empty list would give
      nerfstudio an empty evaluation set).
    - `orientation_override: "none"`: replaces the parser's `orientation_method` (default "up", which
      rotates the mean camera up vector onto +Z): no rotation; our +Z is already up.

    nerfstudio still centres the cameras (`center_method`, default "poses": minus the mean camera
    position, in `camera_utils.auto_orient_and_center_poses`) and scales them into [-1, 1]
    (`auto_scale_poses`, default True); transforms.json cannot turn either off. To keep the metric
    frame (metres, the robot's base at the origin): `ns-train METHOD nerfstudio-data --data DATASET
    --center-method none --auto-scale-poses False` (`--scale-factor` stays 1.0). Its scene box is then
    [-scene_scale, scene_scale]^3 metres around our origin (`--scene-scale`, default 1.0, holds the trunk).
    Depth methods also need `--depth-unit-scale-factor` set to our `depth_unit_scale_factor` (see
    DEPTH_UNIT): nerfstudio takes the unit from that option only.

    A multi-configuration dataset is no static scene: nerfstudio reads it right, but a NeRF of it
    blurs the shapes together; `softnerf export nerfstudio` writes one configuration as a scene.
    """
    by_split = {name: [f for f in frames if f.get("split") == name] for name in SPLITS}
    train = [f["file_path"] for f in by_split["train"]]
    val = [f["file_path"] for f in by_split["val"]]
    if not val:
        views: dict[int, list[str]] = {}
        for f in by_split["train"]:
            views.setdefault(int(f["config"]), []).append(f["file_path"])
        val = [paths[i % len(paths)] for i, (_, paths) in enumerate(sorted(views.items()))]
    test = [f["file_path"] for f in by_split["test"]]
    val = val or test
    return {
        "orientation_override": "none",
        "train_filenames": train,
        "val_filenames": val,
        "test_filenames": test or val,
        "nerfstudio_notes": {
            "val_filenames": "split=val frames, else one view per training configuration, also in "
            "train_filenames (softnerf trains on every split=train frame)",
            "test_filenames": "split=test frames (held-out configurations), else val_filenames",
            "metric_frame": "ns-train ... nerfstudio-data --center-method none --auto-scale-poses False",
            "mask_path": "the robot's silhouette (255 = robot), not nerfstudio's pixels-to-use mask; "
            "softnerf export nerfstudio writes one configuration for nerfstudio",
        },
    }


class DatasetWriter:
    """Writes a dataset into a temporary folder next to `out`, then renames it into place.

    Holds `dataset_lock(out)` from `with` to the commit; a second writer into the same place is
    refused. On construction it tidies what a killed writer left there (`recover_target`), then checks
    the target. Use as a context manager; on an exception the temporary folder is removed and `out` is
    untouched::

        with DatasetWriter(out, cable_names=..., cable_length_range=..., scene_box=...) as w:
            w.add_frame(camera=cam, cable_lengths=l, config=0, split="train", view=0, image=rgb, mask=m)
            w.write_mesh(0, mesh)

    Files already written into `w.tmp` (e.g. by worker processes) are registered by passing their
    relative path as `image` / `mask` / `depth` instead of an array.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        cable_names: list[str],
        cable_length_range: np.ndarray,
        scene_box: np.ndarray,
        overwrite: bool = False,
        meta: dict[str, Any] | None = None,
    ) -> None:
        self.out = Path(out)
        self.overwrite = overwrite
        self.cable_names = list(cable_names)
        self.cable_length_range = np.asarray(cable_length_range, dtype=np.float64)
        self.scene_box = np.asarray(scene_box, dtype=np.float64)
        if self.cable_length_range.shape != (len(self.cable_names), 2):
            raise ValueError(
                f"cable_length_range: expected shape ({len(self.cable_names)}, 2), "
                f"got {self.cable_length_range.shape}"
            )
        if self.scene_box.shape != (2, 3):
            raise ValueError(f"scene_box: expected shape (2, 3), got {self.scene_box.shape}")
        self.meta = dict(meta or {})
        self.frames: list[dict[str, Any]] = []
        self.configs: dict[int, dict[str, Any]] = {}
        self.tmp: Path | None = None
        self._lock = ExitStack()
        check_target(self.out, overwrite)
        check_writable(self.out.parent, "folder")
        with dataset_lock(self.out):
            recover_target(self.out)
            check_target(self.out, overwrite)

    def __enter__(self) -> DatasetWriter:
        self._lock.enter_context(dataset_lock(self.out))
        try:
            self.tmp = make_temp_dir(self.out)
            for sub in ("images", "masks"):
                (self.tmp / sub).mkdir()
        except BaseException:
            self.abort()
            raise
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def _root(self) -> Path:
        if self.tmp is None:
            raise RuntimeError("DatasetWriter: use it inside a `with` block")
        return self.tmp

    def _store(self, value: np.ndarray | str | None, sub: str, name: str, encode: Any = None) -> str | None:
        if value is None:
            return None
        if isinstance(value, str | Path):
            rel = str(value)
            if not (self._root() / rel).is_file():
                raise FileNotFoundError(f"{self._root() / rel}: registered file does not exist")
            return rel
        (self._root() / sub).mkdir(exist_ok=True)
        rel = f"{sub}/{name}.png"
        write_png(self._root() / rel, encode(value) if encode else value)
        return rel

    def add_frame(
        self,
        *,
        camera: Camera,
        cable_lengths: np.ndarray,
        config: int,
        split: str,
        image: np.ndarray | str,
        mask: np.ndarray | str | None = None,
        depth: np.ndarray | str | None = None,
        view: int | None = None,
        name: str | None = None,
        per_frame_intrinsics: bool = False,
    ) -> dict[str, Any]:
        """Add one frame; arrays are written as PNGs (images/, masks/, depth/), strings are taken as
        paths (relative to the dataset root) of files already written."""
        if split not in SPLITS:
            raise ValueError(f"split: unknown split {split!r}; expected one of {', '.join(SPLITS)}")
        lengths = np.asarray(cable_lengths, dtype=np.float64)
        if lengths.shape != (len(self.cable_names),) or not np.all(np.isfinite(lengths)):
            raise ValueError(f"cable_lengths: expected {len(self.cable_names)} finite values, got {lengths}")
        if name is None:
            name = view_name(config, len(self.frames) if view is None else view)
        record: dict[str, Any] = {
            "file_path": self._store(image, "images", name),
            "mask_path": self._store(mask, "masks", name, encode_mask),
            "transform_matrix": camera.c2w.tolist(),
            "cable_lengths": lengths.tolist(),
            "config": int(config),
            "split": split,
        }
        if view is not None:
            record["view"] = int(view)
        depth_rel = self._store(depth, "depth", name, encode_depth)
        if depth_rel is not None:
            record["depth_file_path"] = depth_rel  # nerfstudio's name (format 1 wrote depth_path)
            self.meta.setdefault("depth_unit_scale_factor", DEPTH_UNIT_SCALE)
            self.meta.setdefault("depth_unit", DEPTH_UNIT)
        if per_frame_intrinsics:
            record.update(camera.intrinsics_dict())
        record["_intrinsics"] = camera.intrinsics_dict()
        self.frames.append(record)
        cfg = self.configs.setdefault(int(config), {"config": int(config)})
        cfg.setdefault("cable_lengths", lengths.tolist())
        cfg.setdefault("split", split)
        return record

    def add_config(self, config: int, **info: Any) -> None:
        """Attach information to a configuration's record (e.g. achieved cable lengths, tensions)."""
        self.configs.setdefault(int(config), {"config": int(config)}).update(info)

    def write_mesh(self, config: int, mesh: Any) -> str:
        """Write a configuration's ground-truth mesh (trimesh) as meshes/c000.ply."""
        (self._root() / "meshes").mkdir(exist_ok=True)
        rel = f"meshes/{config_name(config)}.ply"
        mesh.export(self._root() / rel)
        self.add_config(config, mesh_path=rel)
        return rel

    def write_robot(self, robot: dict[str, Any]) -> None:
        write_compact_json(self._root() / "robot.json", robot)

    def path(self, rel: str) -> Path:
        """Absolute path inside the temporary folder, for extra files (e.g. preview.png)."""
        return self._root() / rel

    def transforms(self) -> dict[str, Any]:
        """The transforms.json contents: shared intrinsics at the top level when all frames agree."""
        intrinsics = [f["_intrinsics"] for f in self.frames]
        shared = intrinsics[0] if intrinsics and all(i == intrinsics[0] for i in intrinsics) else None
        frames = []
        for f, intr in zip(self.frames, intrinsics):
            rec = {k: v for k, v in f.items() if k != "_intrinsics"}
            if shared is None:
                rec.update(intr)
            frames.append(rec)
        top: dict[str, Any] = {"softnerf_format": FORMAT_VERSION}
        if shared is not None:
            top.update(shared)
        top.update(
            {
                "cable_names": self.cable_names,
                "cable_length_range": self.cable_length_range.tolist(),
                "scene_box": self.scene_box.tolist(),
                "units": "m",
                "up": [0.0, 0.0, 1.0],
            }
        )
        top.update(self.meta)
        top.update(nerfstudio_keys(frames))
        top["configs"] = [self.configs[k] for k in sorted(self.configs)]
        top["frames"] = frames
        return top

    def commit(self) -> Path:
        """Write transforms.json and move the folder into place (replacing `out` if overwrite)."""
        root = self._root()
        try:
            if not self.frames:
                raise ValueError("frames: the dataset has no frames")
            write_compact_json(root / "transforms.json", self.transforms())
            fsync_tree(root)
            fault_point("dataset.commit")
            check_target(self.out, self.overwrite)
            move_into_place(root, self.out)
        except BaseException:
            self.abort()
            raise
        self.tmp = None
        self._lock.close()
        return self.out

    def abort(self) -> None:
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None
        self._lock.close()


def check_target(
    out: Path, overwrite: bool, marker: str = "transforms.json", kind: str = "dataset folder"
) -> None:
    """Refuse an existing `out` unless overwrite, and even then anything but an empty folder or a folder
    holding `marker` (a `kind`): an arbitrary folder, or a file, is never replaced."""
    out = Path(out)
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "is a file, not a folder", str(parent))
            break
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: already exists (pass overwrite=True / --overwrite to replace it)")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / marker).is_file():
        raise FileExistsError(f"{out}: exists and is not a {kind} (no {marker}); not replacing it")


def fsync_tree(root: Path) -> None:
    """Flush every file and folder under `root` to the disk (before it is renamed into place)."""
    files, folders = [], [Path(root)]
    for dirpath, dirnames, filenames in os.walk(root):
        files += [Path(dirpath) / f for f in filenames]
        folders += [Path(dirpath) / d for d in dirnames]
    with ThreadPoolExecutor(max_workers=8) as pool:
        list(pool.map(fsync_file, files))
    for folder in folders:
        fsync_dir(folder)


def move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished folder `tmp` to `out`, crash-safe. An existing `out` is first renamed to a
    backup next to it (`.NAME.XXXXXXXX.old`), then `tmp` is renamed in, then the backup deleted: a crash
    between the renames leaves the backup, which `recover_target` restores (fault point
    `dataset.swap` sits there)."""
    tmp, out = Path(tmp), Path(out)
    backup = None
    if out.exists():
        backup = temp_name(out, ".old")
        os.replace(out, backup)
        fsync_dir(out.parent)
        fault_point("dataset.swap")
    try:
        os.replace(tmp, out)
    except BaseException:
        if backup is not None and not out.exists():
            os.replace(backup, out)
        raise
    fsync_dir(out.parent)
    if backup is not None:
        shutil.rmtree(backup, ignore_errors=True)
