"""Optional dependencies (the `real` extra, SAM), imported when first used: simulated data and the
dataset format need none of them, and a missing one is an error that says how to install it."""

from __future__ import annotations

import importlib
from types import ModuleType

_NAMES = {
    "cv2": "OpenCV (opencv-python-headless)",
    "pycolmap": "pycolmap",
    "imageio_ffmpeg": "imageio-ffmpeg",
    "segment_anything": "the segment-anything package",
}


def optional_import(module: str, purpose: str, install: str = "pip install 'softnerf[real]'") -> ModuleType:
    """`module`, imported; an ImportError naming `purpose`, the package and `install` if it is missing."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"{purpose} needs {_NAMES.get(module, module)}: {install}") from exc
