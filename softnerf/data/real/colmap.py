"""Camera poses for real captures: pycolmap structure-from-motion, importing an existing COLMAP model or a
nerfstudio transforms.json, the conversion to our convention, undistortion, and the world normalisation.

Conventions. COLMAP stores world-to-camera poses (`cam_from_world`) with OpenCV camera axes (+X right,
+Y down, +Z forward); a dataset holds camera-to-world matrices with OpenGL axes (+X right, +Y up, +Z back):
c2w_gl = inverse(cam_from_world) @ diag(1, -1, -1, 1). Both put the centre of the top-left pixel at
(0.5, 0.5), so the principal point carries over unchanged (OpenCV's own functions put it at (0, 0),
hence the half-pixel shifts in `undistort`).

Distortion: images are undistorted onto a pinhole camera with the same focal lengths and principal
point (`undistort`), because the trainer casts pinhole rays; the distortion found is kept in the
dataset's metadata.

World frame (`normalize_world`): +Z up (from the cameras: a phone held upright keeps its +X axis level,
so up is the direction most orthogonal to every camera's +X axis), the origin at the centre of the box
around the robot (the union over actuations of the visual hulls of the masks), +X along the box's
longest horizontal side, and the scale chosen so the box fits in [-1, 1]^3 -- or metres when one
known distance is given (the robot's largest dimension in one actuation, e.g. its length when straight).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnerf.data.cameras import Camera

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
SUPPORTED_MODELS: tuple[str, ...] = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


class SfMError(ValueError):
    """Structure-from-motion failed or a camera model / pose file cannot be used."""


def _pycolmap():
    try:
        import pycolmap
    except ImportError as exc:
        raise ImportError("camera poses need pycolmap: pip install 'softnerf[real]'") from exc
    return pycolmap


# ---------------------------------------------------------------- conversions
def c2w_from_cam_from_world(cam_from_world: np.ndarray) -> np.ndarray:
    """COLMAP's world-to-camera (3x4 or 4x4, OpenCV axes) -> camera-to-world (4x4, OpenGL axes)."""
    m = np.eye(4)
    m[:3, :4] = np.asarray(cam_from_world, dtype=np.float64)[:3, :4]
    return np.linalg.inv(m) @ OPENCV_TO_OPENGL


def cam_from_world_from_c2w(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world (OpenGL) -> COLMAP's world-to-camera (3x4, OpenCV axes)."""
    return np.linalg.inv(np.asarray(c2w, dtype=np.float64) @ OPENCV_TO_OPENGL)[:3]


def intrinsics_from_colmap(model: str, params: Sequence[float], width: int, height: int) -> dict[str, float]:
    """fx, fy, cx, cy, k1, k2, p1, p2 of a COLMAP camera (models of SUPPORTED_MODELS)."""
    p = [float(v) for v in params]
    out = {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    if model == "SIMPLE_PINHOLE":
        out |= {"fx": p[0], "fy": p[0], "cx": p[1], "cy": p[2]}
    elif model == "PINHOLE":
        out |= {"fx": p[0], "fy": p[1], "cx": p[2], "cy": p[3]}
    elif model == "SIMPLE_RADIAL":
        out |= {"fx": p[0], "fy": p[0], "cx": p[1], "cy": p[2], "k1": p[3]}
    elif model == "RADIAL":
        out |= {"fx": p[0], "fy": p[0], "cx": p[1], "cy": p[2], "k1": p[3], "k2": p[4]}
    elif model == "OPENCV":
        out |= {
            "fx": p[0],
            "fy": p[1],
            "cx": p[2],
            "cy": p[3],
            "k1": p[4],
            "k2": p[5],
            "p1": p[6],
            "p2": p[7],
        }
    else:
        raise SfMError(
            f"camera model {model!r} is not supported ({', '.join(SUPPORTED_MODELS)}); undistort the images "
            "with COLMAP's image_undistorter first, or run SfM with one of these"
        )
    return out


def make_camera(c2w: np.ndarray, intrinsics: dict[str, float], width: int, height: int) -> Camera:
    keys = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
    return Camera(c2w=c2w, width=width, height=height, **{k: intrinsics.get(k, 0.0) for k in keys})


# ---------------------------------------------------------------- results
@dataclass
class PoseResult:
    """Cameras found for a set of images.

    Attributes:
        cameras: image name -> camera (camera-to-world OpenGL, with its distortion), registered ones only.
        points: (P, 3) sparse scene points (may be empty).
        info: what produced it (reprojection error, model counts, ...), for the dataset's metadata.
        model_dir: the COLMAP sparse model on disk, if any.
    """

    cameras: dict[str, Camera]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    info: dict[str, Any] = field(default_factory=dict)
    model_dir: Path | None = None


def poses_from_reconstruction(rec: Any) -> PoseResult:
    """Cameras and points of a pycolmap.Reconstruction."""
    cameras: dict[str, Camera] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = image.camera
        intr = intrinsics_from_colmap(cam.model.name, cam.params, cam.width, cam.height)
        c2w = c2w_from_cam_from_world(image.cam_from_world().matrix())
        cameras[image.name] = make_camera(c2w, intr, cam.width, cam.height)
    points = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    info = {
        "registered_images": len(cameras),
        "points3D": int(len(points)),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "camera_models": sorted({c.model.name for c in rec.cameras.values()}),
    }
    return PoseResult(cameras, points, info)


def read_colmap_model(path: str | os.PathLike[str]) -> PoseResult:
    """An existing COLMAP sparse model (cameras/images/points3D .bin or .txt); a folder holding one model
    in a subfolder (sparse/0) is accepted too."""
    pycolmap = _pycolmap()
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: COLMAP model folder not found (colmap_model)")
    candidates = [path] + sorted(p for p in path.iterdir() if p.is_dir())
    for folder in candidates:
        if any((folder / f"images.{ext}").is_file() for ext in ("bin", "txt")):
            try:
                rec = pycolmap.Reconstruction(str(folder))
            except Exception as exc:  # pycolmap raises its own error types
                raise SfMError(f"{folder}: cannot read the COLMAP model ({exc})") from None
            result = poses_from_reconstruction(rec)
            result.model_dir = folder
            result.info["source"] = f"COLMAP model {folder}"
            return result
    raise SfMError(
        f"{path}: no COLMAP model (images.bin or images.txt) in it or its subfolders (colmap_model)"
    )


def read_nerfstudio_transforms(path: str | os.PathLike[str]) -> tuple[PoseResult, dict[str, Path]]:
    """A nerfstudio transforms.json: cameras keyed by each frame's `file_path`, and the image files.

    Intrinsics at the top level or per frame (fl_x, fl_y, cx, cy, w, h, k1, k2, p1, p2); poses are
    camera-to-world with OpenGL axes, nerfstudio's convention (any world frame: it is normalised later).
    """
    import json

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: transforms.json not found (transforms)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SfMError(f"{path}: not valid JSON ({exc})") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise SfMError(f"{path}: frames: missing or empty")
    keys = ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2")
    defaults = {k: meta[k] for k in keys if k in meta}
    cameras: dict[str, Camera] = {}
    files: dict[str, Path] = {}
    for i, rec in enumerate(frames):
        if not isinstance(rec, dict) or "file_path" not in rec:
            raise SfMError(f"{path}: frames[{i}].file_path: missing")
        try:
            cam = Camera.from_dict(rec, defaults)
        except ValueError as exc:
            raise SfMError(f"{path}: frames[{i}].{exc}") from None
        name = str(rec["file_path"])
        cameras[name] = cam
        files[name] = (path.parent / name).resolve()
    return PoseResult(cameras, info={"source": f"nerfstudio transforms {path}"}), files


# ---------------------------------------------------------------- structure from motion
@dataclass(frozen=True)
class SfMOptions:
    """pycolmap settings.

    Attributes:
        camera_model: COLMAP camera model (one of SUPPORTED_MODELS).
        shared_intrinsics: "dataset" (one camera for every image) or "video" (one per video).
        matching: "exhaustive" (every pair), "reference" (each video in sequence with loop closure, plus
            every frame against every frame of the first video), or "auto" (exhaustive up to 150 images).
        max_features: SIFT features per image.
        max_image_size: images are downscaled for SIFT to at most this side (pixels).
        mask_dilation: the robot mask is dilated by this share of the image diagonal before it is blanked
            out of feature extraction (the robot moves between videos; only the background is static).
        threads: CPU threads (-1 = all).
        seed: COLMAP's random seed.
        min_num_matches: verified matches for an image pair to count.
        first_octave: SIFT's first octave: -1 (COLMAP's default) upsamples the image twice, finding more
            small features; 0 is about 3x faster.
        verbose: show COLMAP's own log (else only its warnings and errors).
    """

    camera_model: str = "SIMPLE_RADIAL"
    shared_intrinsics: str = "dataset"
    matching: str = "auto"
    max_features: int = 8192
    max_image_size: int = 2000
    mask_dilation: float = 0.01
    threads: int = -1
    seed: int = 0
    min_num_matches: int = 15
    first_octave: int = -1
    verbose: bool = False

    def __post_init__(self) -> None:
        if self.camera_model not in SUPPORTED_MODELS:
            raise ValueError(
                f"camera_model: {self.camera_model!r}; expected one of {', '.join(SUPPORTED_MODELS)}"
            )
        if self.shared_intrinsics not in ("dataset", "video"):
            raise ValueError(f"shared_intrinsics: {self.shared_intrinsics!r}; expected dataset or video")
        if self.matching not in ("auto", "exhaustive", "reference"):
            raise ValueError(f"matching: {self.matching!r}; expected auto, exhaustive or reference")


def feature_mask(robot: np.ndarray, dilation: float) -> np.ndarray:
    """COLMAP's mask image: 0 where no feature may be extracted (the dilated robot), 255 elsewhere."""
    import cv2

    h, w = robot.shape
    r = max(1, int(round(dilation * math.hypot(h, w))))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    grown = cv2.dilate(np.asarray(robot, dtype=np.uint8), kernel).astype(bool)
    return np.where(grown, 0, 255).astype(np.uint8)


def reference_pairs(groups: dict[str, list[str]], overlap: int = 4) -> list[tuple[str, str]]:
    """Image pairs for large captures: within each video its `overlap` next frames (the loop closed
    from the last frames to the first), and every frame of every other video against the first video."""
    pairs: set[tuple[str, str]] = set()
    for names in groups.values():
        n = len(names)
        for i in range(n):
            for d in range(1, min(overlap, n - 1) + 1):
                j = (i + d) % n
                pairs.add(tuple(sorted((names[i], names[j]))))  # type: ignore[arg-type]
    ordered = list(groups.values())
    for other in ordered[1:]:
        for a in ordered[0]:
            for b in other:
                pairs.add(tuple(sorted((a, b))))  # type: ignore[arg-type]
    return sorted(pairs)


def run_sfm(
    work: Path,
    images: dict[str, np.ndarray],
    robot_masks: dict[str, np.ndarray],
    groups: dict[str, list[str]],
    options: SfMOptions = SfMOptions(),
) -> PoseResult:
    """Incremental SfM (pycolmap) over all images jointly, the robot masked out of feature extraction.

    Args:
        work: an empty working folder (images, masks, database, sparse model are written there).
        images: name "video/frame.png" -> RGB.
        robot_masks: name -> robot mask (True = robot).
        groups: video -> its image names in order (for per-video intrinsics and the "reference" pairs).
        options: the settings.

    Returns:
        the cameras of the largest reconstruction; `info` also has `reconstructions` (the size of each).
    """
    pycolmap = _pycolmap()
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if options.verbose else 1
    try:
        return _run_sfm(pycolmap, Path(work), images, robot_masks, groups, options)
    finally:
        pycolmap.logging.minloglevel = level


def _run_sfm(
    pycolmap: Any,
    work: Path,
    images: dict[str, np.ndarray],
    robot_masks: dict[str, np.ndarray],
    groups: dict[str, list[str]],
    options: SfMOptions,
) -> PoseResult:
    from PIL import Image

    image_dir, mask_dir, sparse = work / "images", work / "masks", work / "sparse"
    for name, rgb in images.items():
        (image_dir / name).parent.mkdir(parents=True, exist_ok=True)
        (mask_dir / name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rgb).save(image_dir / name)
        Image.fromarray(feature_mask(robot_masks[name], options.mask_dilation)).save(mask_dir / f"{name}.png")
    sparse.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    pycolmap.set_random_seed(options.seed)

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    reader.mask_path = str(mask_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.threads
    extraction.max_image_size = options.max_image_size
    extraction.sift.max_num_features = options.max_features
    extraction.sift.first_octave = options.first_octave
    extraction.use_gpu = False
    mode = (
        pycolmap.CameraMode.SINGLE
        if options.shared_intrinsics == "dataset"
        else pycolmap.CameraMode.PER_FOLDER
    )
    names = sorted(images)
    pycolmap.extract_features(
        database, image_dir, image_names=names, camera_mode=mode, reader_options=reader,
        extraction_options=extraction, device=pycolmap.Device.cpu,
    )  # fmt: skip

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.threads
    matching.use_gpu = False
    how = options.matching
    if how == "auto":
        how = "exhaustive" if len(names) <= 150 else "reference"
    if how == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    else:
        pairs_file = work / "pairs.txt"
        pairs_file.write_text("".join(f"{a} {b}\n" for a, b in reference_pairs(groups)))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pairs_file)
        pycolmap.match_image_pairs(
            database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
        )

    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = options.threads
    mapping.min_num_matches = options.min_num_matches
    mapping.random_seed = options.seed
    recs = pycolmap.incremental_mapping(database, image_dir, sparse, options=mapping)
    if not recs:
        raise SfMError(
            f"structure from motion registered no images ({len(names)} given): too little texture in the "
            "background, too few frames, or too little overlap between them"
        )
    best_id = max(recs, key=lambda k: recs[k].num_reg_images())
    rec = recs[best_id]
    result = poses_from_reconstruction(rec)
    model_dir = sparse / "model"
    model_dir.mkdir(exist_ok=True)
    rec.write(str(model_dir))
    result.model_dir = model_dir
    result.info |= {
        "source": "pycolmap incremental SfM",
        "pycolmap": str(pycolmap.__version__),
        "reconstructions": sorted((r.num_reg_images() for r in recs.values()), reverse=True),
        "matching": how,
        "images": len(names),
        "options": {k: getattr(options, k) for k in options.__dataclass_fields__},
    }
    return result


# ---------------------------------------------------------------- undistortion
def undistort(
    rgb: np.ndarray, mask: np.ndarray | None, camera: Camera
) -> tuple[np.ndarray, np.ndarray | None, Camera]:
    """Images of a distorted camera resampled onto the pinhole camera with the same fx, fy, cx, cy, size
    and pose (bilinear for RGB; the mask resampled bilinearly and thresholded at one half)."""
    import cv2

    pinhole = Camera(c2w=camera.c2w, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy,
                     width=camera.width, height=camera.height)  # fmt: skip
    if not camera.has_distortion:
        return rgb, mask, pinhole
    # OpenCV pixel coordinates put the top-left pixel's centre at (0, 0), ours at (0.5, 0.5).
    k = np.array([[camera.fx, 0, camera.cx - 0.5], [0, camera.fy, camera.cy - 0.5], [0, 0, 1]])
    dist = np.array([camera.k1, camera.k2, camera.p1, camera.p2])
    map_x, map_y = cv2.initUndistortRectifyMap(k, dist, None, k, (camera.width, camera.height), cv2.CV_32FC1)
    out_rgb = cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out_mask = None
    if mask is not None:
        m = cv2.remap(mask.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        out_mask = m > 0.5
    return out_rgb, out_mask, pinhole


# ---------------------------------------------------------------- world normalisation
def up_direction(c2ws: Sequence[np.ndarray]) -> np.ndarray:
    """World up from camera-to-world matrices (OpenGL): the unit vector most orthogonal to every camera's
    +X axis (a phone held upright keeps it level), signed to agree with the cameras' mean +Y axis; the
    mean +Y axis itself when the +X axes do not span a plane (all cameras parallel)."""
    m = np.asarray(c2ws, dtype=np.float64)
    xs, ys = m[:, :3, 0], m[:, :3, 1]
    mean_up = ys.mean(axis=0)
    mean_up /= max(np.linalg.norm(mean_up), 1e-12)
    _, s, vt = np.linalg.svd(xs, full_matrices=True)
    if len(s) < 2 or s[1] < 0.1 * s[0]:
        return mean_up
    up = vt[-1]
    return up if up @ mean_up >= 0 else -up


def focus_point(c2ws: Sequence[np.ndarray]) -> np.ndarray:
    """The point closest (least squares) to every camera's optical axis: what the cameras look at."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for c2w in np.asarray(c2ws, dtype=np.float64):
        d = -c2w[:3, 2]
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ c2w[:3, 3]
    return np.linalg.lstsq(a, b, rcond=None)[0]


def visual_hull(
    views: Sequence[tuple[Camera, np.ndarray]],
    center: np.ndarray,
    half_size: float,
    resolution: int = 64,
    misses: int = 0,
) -> np.ndarray:
    """Voxel centres (N, 3) inside the visual hull of masks: inside the mask in every view that sees them,
    up to `misses` views excepted, and seen by at least half of the views. The grid is a cube (center,
    half_size) of resolution^3 voxels."""
    lin = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    grid = np.stack(np.meshgrid(lin, lin, lin, indexing="ij"), axis=-1).reshape(-1, 3)
    points = np.asarray(center) + half_size * grid
    missed = np.zeros(len(points), dtype=np.int64)
    seen_by = np.zeros(len(points), dtype=np.int64)
    for camera, mask in views:
        uv, depth = camera.project(points)
        inside = np.zeros(len(points), dtype=bool)
        with np.errstate(invalid="ignore"):
            col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            seen = (depth > 0) & (col >= 0) & (row >= 0) & (col < camera.width) & (row < camera.height)
        idx = np.nonzero(seen)[0]
        inside[idx] = mask[row[idx].astype(np.int64), col[idx].astype(np.int64)]
        missed += seen & ~inside
        seen_by += seen
        keep = missed <= misses
        points, missed, seen_by = points[keep], missed[keep], seen_by[keep]
        if len(points) == 0:
            break
    return points[seen_by >= max(1, math.ceil(0.5 * len(views)))]


def _dilate(mask: np.ndarray, radius_px: float) -> np.ndarray:
    import cv2

    r = int(math.ceil(radius_px))
    if r <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def point_set_diameter(points: np.ndarray) -> float:
    """The greatest distance between two of the points (over their convex hull's vertices)."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(points, dtype=np.float64)
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):  # flat or tiny sets: all points
        pass
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    return float(d.max())


@dataclass
class Normalization:
    """The similarity from the SfM world to the dataset world: x_new = scale * rotation @ (x - origin).

    Attributes:
        rotation: (3, 3).
        origin: (3,) in the SfM world.
        scale: new units per SfM unit.
        scene_box: (2, 3) the box around the robot, in the new frame.
        metric: whether the new units are metres (a known distance was given).
        hull_extent: (3,) size of the robot's box (union of the hulls) along the new axes, new units.
    """

    rotation: np.ndarray
    origin: np.ndarray
    scale: float
    scene_box: np.ndarray
    metric: bool
    hull_extent: np.ndarray

    def apply_c2w(self, c2w: np.ndarray) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.rotation @ np.asarray(c2w)[:3, :3]
        out[:3, 3] = self.scale * self.rotation @ (np.asarray(c2w)[:3, 3] - self.origin)
        return out

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(points) - self.origin) @ self.rotation.T

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous similarity."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = -self.scale * self.rotation @ self.origin
        return m

    def to_dict(self) -> dict[str, Any]:
        return {
            "transform": self.matrix().tolist(),
            "scale": self.scale,
            "metric": self.metric,
            "robot_extent": self.hull_extent.tolist(),
        }


def normalize_world(
    views_by_config: dict[int, list[tuple[Camera, np.ndarray]]],
    known_distance: float | None = None,
    scale_config: int | None = None,
    padding: float = 0.15,
    resolution: int = 64,
) -> Normalization:
    """The world frame of an imported dataset (module docstring), from the cameras and the robot masks.

    Args:
        views_by_config: configuration -> [(camera, robot mask)], cameras in the SfM world.
        known_distance: metres: the robot's largest dimension (the greatest distance between two of its
            points, e.g. its length when straight) in configuration `scale_config`, measured on its
            visual hull; None = no metric scale (the box around all configurations fits in [-1, 1]^3).
        scale_config: the configuration of `known_distance` (default: the first).
        padding: the scene box is the robot's box grown by this share of its size on every side.
        resolution: voxels per side of the visual hull grids.

    Raises:
        SfMError: the masks' hull is empty (masks and cameras do not agree).
    """
    all_c2w = [cam.c2w for views in views_by_config.values() for cam, _ in views]
    up = up_direction(all_c2w)
    center = focus_point(all_c2w)
    dists = [np.linalg.norm(c[:3, 3] - center) for c in all_c2w]
    cam0 = views_by_config[next(iter(views_by_config))][0][0]
    half_fov = math.atan(0.5 * max(cam0.width / cam0.fx, cam0.height / cam0.fy))
    half = float(np.median(dists)) * math.tan(half_fov) * 1.2
    hulls: dict[int, np.ndarray] = {}
    step = 2 * half / resolution
    for config, views in views_by_config.items():
        misses = 1 if len(views) >= 8 else 0
        # The coarse pass dilates the masks by a voxel's image size, so that thin parts (the tip) cannot
        # fall between the voxel centres and be cut from the box of the fine pass.
        coarse_views = [(cam, _dilate(m, cam.fx * step / float(np.median(dists)))) for cam, m in views]
        coarse = visual_hull(coarse_views, center, half, resolution, misses)
        if len(coarse) == 0:
            raise SfMError(
                f"configuration {config}: the visual hull of its masks is empty: the masks and the camera "
                "poses do not agree (bad segmentation or poses)"
            )
        lo, hi = coarse.min(axis=0), coarse.max(axis=0)
        c2, h2 = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) + 2 * step
        fine = visual_hull(views, c2, h2, resolution, misses)
        hulls[config] = fine if len(fine) else coarse
    # x along the longest horizontal spread of the robot's voxels, y = up x x.
    points = np.concatenate(list(hulls.values()))
    flat = points - points.mean(axis=0)
    flat -= np.outer(flat @ up, up)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    x_axis = vt[0] - (vt[0] @ up) * up
    x_axis /= np.linalg.norm(x_axis)
    if x_axis @ (all_c2w[0][:3, 3] - center) < 0:  # deterministic sign: the first camera at +x
        x_axis = -x_axis
    rotation = np.stack([x_axis, np.cross(up, x_axis), up])
    rotated = points @ rotation.T
    lo, hi = rotated.min(axis=0), rotated.max(axis=0)
    origin = rotation.T @ (0.5 * (lo + hi))
    extent = hi - lo
    box = np.stack([lo - padding * extent - 0.5 * (lo + hi), hi + padding * extent - 0.5 * (lo + hi)])
    if known_distance is not None:
        if not known_distance > 0:
            raise ValueError(f"scale: the known distance must be positive (metres), got {known_distance}")
        ref = next(iter(hulls)) if scale_config is None else scale_config
        if ref not in hulls:
            raise ValueError(f"scale_config: no configuration {ref} (have {sorted(hulls)})")
        scale = known_distance / point_set_diameter(hulls[ref])
    else:
        scale = 1.0 / float(np.max(np.abs(box)))
    return Normalization(rotation, origin, scale, box * scale, known_distance is not None, extent * scale)
