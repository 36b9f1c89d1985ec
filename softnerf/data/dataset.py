"""The dataset on disk (DESIGN.md "Dataset on disk"): writing it atomically and reading it back, checked.

Layout::

    transforms.json   cameras and frames, nerfstudio field names plus ours
    images/           RGB PNGs, c000_v00.png = configuration 0, view 0
    masks/            8-bit PNGs, 255 = robot, 0 = background
    depth/            optional 16-bit PNGs, depth along the viewing axis * 1 / depth_unit_scale_factor
                      (0 = no surface), as nerfstudio reads depth
    meshes/           ground-truth surface per configuration, c000.ply, metres (simulated data)
    robot.json        the robot description that produced the data (simulated data)

`transforms.json` holds the shared intrinsics at the top level (`camera_model`, `fl_x`, `fl_y`, `cx`,
`cy`, `w`, `h`, `k1`, `k2`, `p1`, `p2`; a frame may override any of them), `cable_names`,
`cable_length_range` ([min, max] per cable, metres), `scene_box` ([[xmin, ymin, zmin], [xmax, ymax,
zmax]], metres), `configs` (one record per configuration: id, cable lengths, split, mesh path and
whatever else the producer knows), and `frames`, each with `file_path`, `mask_path`,
`transform_matrix` (camera-to-world, OpenGL axes), `cable_lengths`, `config`, `split` and optionally
`depth_path` and `view`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from softnerf.data.cameras import Camera, CameraError
from softnerf.utils import atomic_write_text, json_ready

FORMAT_VERSION = 1
SPLITS: tuple[str, ...] = ("train", "val", "test")
DEPTH_UNIT_SCALE = 1e-4  # metres per unit of the 16-bit depth PNGs (0.1 mm, up to 6.5 m)
INTRINSIC_KEYS = ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2")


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
    """

    index: int
    image_path: Path
    mask_path: Path | None
    camera: Camera
    cable_lengths: np.ndarray
    config: int
    split: str
    depth_path: Path | None = None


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
        """The frame's RGB image, (H, W, 3) uint8."""
        with Image.open(frame.image_path) as im:
            rgb = np.asarray(im.convert("RGB"))
        _check_shape(rgb.shape[:2], frame.camera, frame.image_path, "file_path")
        return rgb

    def load_mask(self, frame: Frame) -> np.ndarray:
        """The frame's robot mask, (H, W) bool (True = robot)."""
        if frame.mask_path is None:
            raise DatasetError(f"{self.root / 'transforms.json'}: frames[{frame.index}].mask_path: missing")
        with Image.open(frame.mask_path) as im:
            m = np.asarray(im.convert("L"))
        _check_shape(m.shape, frame.camera, frame.mask_path, "mask_path")
        return m > 127

    def load_depth(self, frame: Frame) -> np.ndarray | None:
        """The frame's depth along the viewing axis, (H, W) float32 metres, inf where empty; or None."""
        if frame.depth_path is None:
            return None
        scale = float(self.meta.get("depth_unit_scale_factor", DEPTH_UNIT_SCALE))
        with Image.open(frame.depth_path) as im:
            raw = np.asarray(im).astype(np.float32)
        _check_shape(raw.shape[:2], frame.camera, frame.depth_path, "depth_path")
        return np.where(raw > 0, raw * scale, np.inf).astype(np.float32)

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


def config_name(config: int) -> str:
    return f"c{config:03d}"


def view_name(config: int, view: int, n_views: int = 100) -> str:
    width = max(2, len(str(max(n_views - 1, 0))))
    return f"{config_name(config)}_v{view:0{width}d}"


# ---------------------------------------------------------------- reading
def _finite_array(value: Any, where: str, shape: tuple[int | None, ...] | None = None) -> np.ndarray:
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
    if not path.is_file():
        raise DatasetNotFoundError(f"{where}: file not found: {path}")
    try:
        with Image.open(path) as im:  # reads the header only
            return im.size
    except OSError as exc:
        raise DatasetError(f"{where}: cannot read image {path} ({exc})") from None


def load_dataset(root: str | os.PathLike[str], check_images: bool = True) -> Dataset:
    """Read and check a dataset folder.

    Args:
        root: the folder holding transforms.json.
        check_images: also check that every image and mask exists and has the camera's size (reads
            PNG headers only).

    Raises:
        DatasetError: anything missing or inconsistent; the message names the file and the field.
    """
    root = Path(root)
    tf_path = root / "transforms.json"
    if not tf_path.is_file():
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

    for i, rec in enumerate(raw_frames):
        where = f"{tf_path}: frames[{i}]"
        if not isinstance(rec, dict):
            raise DatasetError(f"{where}: expected a JSON object")
        if "file_path" not in rec:
            raise DatasetError(f"{where}.file_path: missing")
        try:
            camera = Camera.from_dict(rec, defaults)
        except CameraError as exc:
            raise DatasetError(f"{where}.{exc}") from None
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
        if isinstance(config, bool) or not isinstance(config, int):
            raise DatasetError(f"{where}.config: missing or not an integer ({config!r})")
        split = rec.get("split")
        if split not in SPLITS:
            raise DatasetError(f"{where}.split: unknown split {split!r}; expected one of {', '.join(SPLITS)}")
        if config in lengths_of_config:
            if not np.allclose(lengths_of_config[config], lengths, rtol=0.0, atol=1e-9):
                raise DatasetError(f"{where}.cable_lengths: differ from earlier frames of config {config}")
        else:
            lengths_of_config[config] = lengths

        image_path = root / str(rec["file_path"])
        mask_path = root / str(rec["mask_path"]) if rec.get("mask_path") else None
        depth_path = root / str(rec["depth_path"]) if rec.get("depth_path") else None
        if check_images:
            for key, path in (
                ("file_path", image_path),
                ("mask_path", mask_path),
                ("depth_path", depth_path),
            ):
                if path is None:
                    continue
                w, h = _image_size(path, f"{where}.{key}")
                if (w, h) != (camera.width, camera.height):
                    raise DatasetError(
                        f"{where}.{key}: {path.name} is {w}x{h} but the camera (w, h) is "
                        f"{camera.width}x{camera.height}"
                    )
        frames.append(Frame(i, image_path, mask_path, camera, lengths, config, split, depth_path))

    assert n_cables is not None
    cable_names = list(meta.get("cable_names") or [f"cable{k}" for k in range(n_cables)])
    if "cable_length_range" in meta:
        length_range = _finite_array(
            meta["cable_length_range"], f"{tf_path}: cable_length_range", (n_cables, 2)
        )
        if np.any(length_range[:, 1] < length_range[:, 0]):
            raise DatasetError(f"{tf_path}: cable_length_range: a [min, max] pair has max < min")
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

    robot_path = root / "robot.json"
    robot = read_json(robot_path) if robot_path.is_file() else None
    return Dataset(root, frames, cable_names, length_range, scene_box, robot, meta)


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


class DatasetWriter:
    """Writes a dataset into a temporary folder next to `out`, then renames it into place.

    Use as a context manager; on an exception the temporary folder is removed and `out` is untouched::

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
        check_target(self.out, overwrite)

    def __enter__(self) -> DatasetWriter:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", suffix=".tmp", dir=self.out.parent))
        for sub in ("images", "masks"):
            (self.tmp / sub).mkdir()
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
            record["depth_path"] = depth_rel
            self.meta.setdefault("depth_unit_scale_factor", DEPTH_UNIT_SCALE)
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
        top["configs"] = [self.configs[k] for k in sorted(self.configs)]
        top["frames"] = frames
        return top

    def commit(self) -> Path:
        """Write transforms.json and move the folder into place (replacing `out` if overwrite)."""
        root = self._root()
        if not self.frames:
            self.abort()
            raise ValueError("frames: the dataset has no frames")
        write_compact_json(root / "transforms.json", self.transforms())
        check_target(self.out, self.overwrite)
        move_into_place(root, self.out)
        self.tmp = None
        return self.out

    def abort(self) -> None:
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None


def check_target(
    out: Path, overwrite: bool, marker: str = "transforms.json", kind: str = "dataset folder"
) -> None:
    """Refuse an existing `out` unless overwrite, and even then anything but an empty folder or a folder
    holding `marker` (a `kind`): an arbitrary folder, or a file, is never replaced."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: already exists (pass overwrite=True / --overwrite to replace it)")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / marker).is_file():
        raise FileExistsError(f"{out}: exists and is not a {kind} (no {marker}); not replacing it")


def move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished folder `tmp` to `out`; an existing `out` is moved aside first, then removed."""
    out = Path(out)
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
        os.replace(out, old / "data")
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
