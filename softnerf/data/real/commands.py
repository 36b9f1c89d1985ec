"""`softnerf import-video` (and `simulate_capture`, the simulated phone capture it is tested on)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from softnerf.data.capture import CaptureSettings, HandheldPath, PhoneCamera
from softnerf.data.capture import simulate_capture as run_capture
from softnerf.data.real.colmap import SfMOptions
from softnerf.data.real.importer import ImportOptions, import_capture


def import_video(
    out: Path,
    cables: Path,
    videos: Path | None = None,
    frames: int = 22,
    segment: Literal["color", "grabcut", "sam"] = "color",
    sam_checkpoint: Path | None = None,
    sam_model: Literal["vit_h", "vit_l", "vit_b"] | None = None,
    hsv_low: tuple[int, int, int] | None = None,
    hsv_high: tuple[int, int, int] | None = None,
    test_configs: tuple[str, ...] = (),
    scale: float | None = None,
    scale_config: str | None = None,
    colmap_model: Path | None = None,
    transforms: Path | None = None,
    width: int | None = None,
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"] = "SIMPLE_RADIAL",
    intrinsics: Literal["dataset", "video"] = "dataset",
    matching: Literal["auto", "exhaustive", "reference"] = "auto",
    max_features: int = 8192,
    min_registered: float = 0.5,
    threads: int = -1,
    overwrite: bool = False,
) -> None:
    """Import a real robot capture (one video or photo folder per actuation + cables.csv) as a dataset.

    Frames are evenly spaced and sharp, the robot is segmented, camera poses come from pycolmap over all
    frames of all videos (robot masked out), images are undistorted onto pinhole cameras, and the world is
    normalised so the robot sits in the scene box (+Z up). Train and evaluate on the result as on
    simulated data.

    Args:
        out: the dataset folder to create (nothing is written there unless the import succeeds).
        cables: cables.csv: header `name,<cable>,...[,split]`, one row per video (file name with or
            without extension, or photo folder name) with its cable lengths in metres.
        videos: the folder holding the videos / photo folders (not needed with --transforms).
        frames: frames kept per video (evenly spaced, the sharpest of each window).
        segment: robot masks: color (keying against the background), grabcut (refined), sam.
        sam_checkpoint: SAM checkpoint file for --segment sam (never downloaded).
        sam_model: SAM model type (default: from the checkpoint's file name).
        hsv_low: the robot's colour range, low end (OpenCV HSV: H 0-179, S, V 0-255); default automatic.
        hsv_high: the robot's colour range, high end.
        test_configs: actuations held out for testing (names from cables.csv or 0-based rows).
        scale: a known distance in metres: the robot's largest dimension (e.g. its length when straight)
            in --scale-config; gives a metric world (3D metrics need it, 2D ones do not).
        scale_config: the actuation (name or row) that --scale measures; default the first.
        colmap_model: take the poses from an existing COLMAP model (image names `<row name>/<file>`, for
            videos `<row name>/<frame number:06d>.png`) instead of running SfM.
        transforms: take frames and poses from a nerfstudio transforms.json (a frame's folder = its row).
        width: resize frames to this width in pixels (aspect kept).
        camera_model: COLMAP camera model for SfM.
        intrinsics: one camera for the whole dataset, or one per video.
        matching: image pairs to match: exhaustive, reference (sequential + against the first video), or
            auto (exhaustive up to 150 images).
        max_features: SIFT features per image.
        min_registered: the share of each video's frames SfM must register.
        threads: CPU threads for SfM (-1 = all).
        overwrite: replace an existing dataset at --out.
    """
    options = ImportOptions(
        frames=frames, width=width, segment=segment, sam_checkpoint=sam_checkpoint, sam_model=sam_model,
        hsv_low=hsv_low, hsv_high=hsv_high, test_configs=tuple(test_configs), scale=scale,
        scale_config=scale_config, colmap_model=colmap_model, transforms=transforms,
        sfm=SfMOptions(camera_model=camera_model, shared_intrinsics=intrinsics, matching=matching,
                       max_features=max_features, threads=threads),
        min_registered=min_registered, overwrite=overwrite,
    )  # fmt: skip
    import_capture(out, cables, videos, options, log=lambda msg: print(msg, flush=True))


def simulate_capture(
    out: Path,
    actuations: int = 21,
    frames: int = 88,
    width: int = 1024,
    height: int = 576,
    k1: float = 0.0,
    seed: int = 0,
    photos: bool = False,
    overwrite: bool = False,
) -> None:
    """Simulate a hand-held phone capture of the trunk (videos + cables.csv + the truth kept aside).

    Args:
        out: the capture folder to create: videos/ (or photos/), cables.csv, truth/.
        actuations: videos, one per cable setting (the paper: 21).
        frames: video frames per actuation (the importer keeps --frames of them).
        width: frame width in pixels (even).
        height: frame height in pixels (even).
        k1: radial lens distortion of the phone (OpenCV model).
        seed: seed of the cable lengths, camera paths, blur and texture.
        photos: write a folder of PNG frames per actuation instead of an mp4.
        overwrite: replace an existing capture at --out.
    """
    settings = CaptureSettings(
        actuations=actuations, path=HandheldPath(frames=frames),
        phone=PhoneCamera(width=width, height=height, k1=k1), seed=seed, photos=photos,
    )  # fmt: skip
    path = run_capture(out, settings, overwrite=overwrite, progress=True)
    print(f"wrote {path}: {actuations} actuations x {frames} frames at {width}x{height}")
