"""COLMAP camera poses: incremental structure from motion with pycolmap over every frame of a capture
(the robot masked out of feature extraction: only the background is static), or an existing COLMAP
model read from disk; both give a `PoseResult` in the dataset's convention (`poses`)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from softnerf.data.cameras import Camera, CameraError, colmap_intrinsics
from softnerf.data.optional import optional_import
from softnerf.data.real.poses import SUPPORTED_MODELS, PoseResult, SfMError, c2w_from_cam_from_world
from softnerf.data.real.segment import dilate


def _pycolmap() -> Any:
    return optional_import("pycolmap", "camera poses")


def poses_from_reconstruction(rec: Any, source: str = "COLMAP model") -> PoseResult:
    """Cameras and points of a pycolmap.Reconstruction; `source` names it in errors.

    Camera models are read by `colmap_intrinsics` (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV,
    FULL_OPENCV without its rational k4..k6); any other model or parameter stops with an SfMError naming
    the camera, the image and what cannot be modelled.
    """
    cameras: dict[str, Camera] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = image.camera
        try:
            intr = colmap_intrinsics(cam.model.name, cam.params)
        except CameraError as exc:
            raise SfMError(f"{source}: camera {cam.camera_id} (image {image.name}): {exc}") from None
        c2w = c2w_from_cam_from_world(image.cam_from_world().matrix())
        cameras[image.name] = Camera(c2w=c2w, width=cam.width, height=cam.height, **intr)
    points = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    colors = np.array([p.color for p in rec.points3D.values()], dtype=np.uint8).reshape(-1, 3)
    info = {
        "registered_images": len(cameras),
        "points3D": int(len(points)),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "camera_models": sorted({c.model.name for c in rec.cameras.values()}),
    }
    return PoseResult(cameras, points, info, colors=colors)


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
            cameras_file = folder / ("cameras.bin" if (folder / "cameras.bin").is_file() else "cameras.txt")
            result = poses_from_reconstruction(rec, source=str(cameras_file))
            result.model_dir = folder
            result.info["source"] = f"COLMAP model {folder}"
            return result
    raise SfMError(
        f"{path}: no COLMAP model (images.bin or images.txt) in it or its subfolders (colmap_model)"
    )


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
            small features; 0 is several times faster.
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
    h, w = robot.shape
    grown = dilate(np.asarray(robot, dtype=bool), max(1, int(round(dilation * math.hypot(h, w)))))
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
    result = poses_from_reconstruction(rec, source=f"structure from motion ({sparse})")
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
