"""Frames from a phone video or a folder of photos: N evenly spaced, each the sharpest of its window.

A video is decoded twice with OpenCV (its bundled FFmpeg): once to score every frame's sharpness (the
variance of the Laplacian of the grey image, a standard focus measure that motion blur lowers), once to
keep the chosen frames, so that only N frames are ever held in memory. The N targets are the centres of N
equal slices of the video; around each, a window of +-`window` x the spacing is searched for the
sharpest frame.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softnerf.data.optional import optional_import

VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mts")
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class VideoError(ValueError):
    """A video or photo folder that cannot be read; the message names the file."""


@dataclass
class SelectedFrame:
    """One frame kept from a video (or photo folder).

    Attributes:
        index: frame number in the video (position in the sorted photo list).
        rgb: (H, W, 3) uint8.
        sharpness: the variance of the Laplacian (of the frame at its original size).
        source: the photo's path, or the video's.
    """

    index: int
    rgb: np.ndarray
    sharpness: float
    source: Path


def _cv2() -> Any:
    return optional_import("cv2", "reading videos and photos")


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image (higher = sharper)."""
    cv2 = _cv2()
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def choose_frames(scores: np.ndarray, n: int, window: float = 0.5) -> list[int]:
    """Indices of `n` evenly spaced frames, each the sharpest within +-`window` x spacing of its target.

    Args:
        scores: (T,) sharpness of every frame.
        n: frames wanted; n >= T keeps every frame.
        window: half-width of each search window, as a share of the spacing (0 = exact spacing).
    """
    scores = np.asarray(scores, dtype=np.float64)
    total = len(scores)
    if n <= 0:
        raise ValueError(f"frames: must be >= 1, got {n}")
    if n >= total:
        return list(range(total))
    spacing = total / n
    # Windows never overlap, so that no frame is chosen twice.
    half = max(0, min(int(np.floor(window * spacing)), (int(np.floor(spacing)) - 1) // 2))
    chosen = []
    for i in range(n):
        target = int(np.floor((i + 0.5) * spacing))
        lo, hi = max(0, target - half), min(total, target + half + 1)
        chosen.append(lo + int(np.argmax(scores[lo:hi])))
    return chosen


def _resize(rgb: np.ndarray, width: int | None) -> np.ndarray:
    if width is None or rgb.shape[1] == width:
        return rgb
    cv2 = _cv2()
    height = int(round(rgb.shape[0] * width / rgb.shape[1]))
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)


def _iter_video(path: Path) -> Iterator[np.ndarray]:
    cv2 = _cv2()
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(f"{path}: cannot open the video (unreadable file or unknown format)")
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


def read_video_frames(
    path: str | os.PathLike[str], n: int, width: int | None = None, window: float = 0.5
) -> list[SelectedFrame]:
    """N evenly spaced, sharp frames of a video, optionally resized to `width` pixels (aspect kept).

    Raises:
        VideoError: the file cannot be opened or holds no decodable frame.
    """
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"{path}: video not found")
    scores = np.array([sharpness(f) for f in _iter_video(path)])
    if len(scores) == 0:
        raise VideoError(f"{path}: no frame could be decoded (unreadable or empty video)")
    chosen = choose_frames(scores, n, window)
    wanted = set(chosen)
    frames: dict[int, np.ndarray] = {}
    for k, rgb in enumerate(_iter_video(path)):
        if k in wanted:
            frames[k] = _resize(rgb, width)
    missing = wanted - set(frames)
    if missing:
        raise VideoError(f"{path}: frames {sorted(missing)[:5]} could not be decoded on the second pass")
    return [SelectedFrame(k, frames[k], float(scores[k]), path) for k in chosen]


def list_photos(folder: str | os.PathLike[str]) -> list[Path]:
    """The images of a photo folder, sorted by name."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def read_photo(path: Path) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB."""
    cv2 = _cv2()
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise VideoError(f"{path}: cannot read the image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_photo_frames(
    folder: str | os.PathLike[str], n: int | None = None, width: int | None = None, window: float = 0.5
) -> list[SelectedFrame]:
    """The photos of a folder (all of them, or `n` evenly spaced sharp ones), optionally resized."""
    folder = Path(folder)
    photos = list_photos(folder)
    if not photos:
        raise VideoError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in the photo folder")
    images = [read_photo(p) for p in photos]
    sizes = {im.shape[:2] for im in images}
    if len(sizes) != 1:
        raise VideoError(f"{folder}: the photos differ in size ({sorted(sizes)}); one camera per folder")
    scores = np.array([sharpness(im) for im in images])
    chosen = choose_frames(scores, len(photos) if n is None else n, window)
    return [SelectedFrame(k, _resize(images[k], width), float(scores[k]), photos[k]) for k in chosen]


def read_frames(
    source: str | os.PathLike[str], n: int | None, width: int | None = None, window: float = 0.5
) -> list[SelectedFrame]:
    """Frames of a video file or of a photo folder (see `read_video_frames`, `read_photo_frames`)."""
    source = Path(source)
    if source.is_dir():
        return read_photo_frames(source, n, width, window)
    if n is None:
        raise ValueError(f"{source}: a video needs the number of frames to keep")
    return read_video_frames(source, n, width, window)
