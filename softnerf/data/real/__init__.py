"""Real-robot importers: phone videos or photos + cables.csv -> a dataset (`softnerf import-video`).

- `video`: N evenly spaced, sharp frames per video (or photo folder).
- `segment`: robot masks behind one interface: colour keying, GrabCut, SAM.
- `colmap`: camera poses (pycolmap SfM, an existing COLMAP model, a nerfstudio transforms.json),
  undistortion, the world normalisation (up, centre, scale from the masks' visual hull).
- `importer`: `import_capture`, the end-to-end import.

Needs the `real` extra (pycolmap, opencv-python-headless, imageio-ffmpeg); importing this package does
not, its modules load them when used.
"""

from softnerf.data.real.importer import CaptureError, ImportOptions, import_capture, read_cables_csv

__all__ = ["CaptureError", "ImportOptions", "import_capture", "read_cables_csv"]
