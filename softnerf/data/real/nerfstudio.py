"""Camera poses from a nerfstudio transforms.json (nerfstudio's fields, camera-to-world in OpenGL axes)."""

from __future__ import annotations

import os
from pathlib import Path

from softnerf.data.cameras import Camera
from softnerf.data.dataset import INTRINSIC_KEYS, camera_error_at, read_json
from softnerf.data.real.poses import PoseResult, SfMError


def read_nerfstudio_transforms(path: str | os.PathLike[str]) -> tuple[PoseResult, dict[str, Path]]:
    """A nerfstudio transforms.json: cameras keyed by each frame's `file_path`, and the image files.

    Intrinsics at the top level or per frame, both read by `Camera.from_dict` (camera_model, fl_x, fl_y,
    cx, cy, w, h, k1, k2, k3, p1, p2 or distortion_params; a lens it cannot model, e.g. a non-zero k4, is
    refused naming the file and the field); poses are camera-to-world with OpenGL axes, nerfstudio's
    convention (any world frame: it is normalised later).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: transforms.json not found (transforms)")
    meta = read_json(path, SfMError)
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise SfMError(f"{path}: frames: missing or empty")
    defaults = {k: meta[k] for k in INTRINSIC_KEYS if k in meta}
    cameras: dict[str, Camera] = {}
    files: dict[str, Path] = {}
    for i, rec in enumerate(frames):
        if not isinstance(rec, dict) or "file_path" not in rec:
            raise SfMError(f"{path}: frames[{i}].file_path: missing")
        try:
            cam = Camera.from_dict(rec, defaults)
        except ValueError as exc:
            raise SfMError(camera_error_at(exc, path, f"{path}: frames[{i}]")) from None
        name = str(rec["file_path"])
        cameras[name] = cam
        files[name] = (path.parent / name).resolve()
    return PoseResult(cameras, info={"source": f"nerfstudio transforms {path}"}), files
