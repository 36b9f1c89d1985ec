"""Real-robot importers: phone videos or photos + cables.csv -> a dataset (`softnerf import-video`).

- `video`: N evenly spaced, sharp frames per video (or photo folder).
- `segment`: robot masks behind one interface: colour keying, GrabCut, SAM.
- `poses`: COLMAP's pose and intrinsics conventions -> ours; `PoseResult`, what every pose source gives.
- `colmap`: camera poses from pycolmap SfM or an existing COLMAP model.
- `nerfstudio`: camera poses from a nerfstudio transforms.json.
- `undistort`: distorted frames resampled onto pinhole cameras.
- `normalize`: the world frame (up, centre, scale) from the cameras and the masks' visual hull.
- `importer`: `import_capture`, the end-to-end import.

Needs the `real` extra (pycolmap, opencv-python-headless, imageio-ffmpeg); importing this package does
not, its modules load them when used.
"""

from softnerf.data.real.importer import CaptureError, ImportOptions, import_capture, read_cables_csv

__all__ = ["CaptureError", "ImportOptions", "import_capture", "read_cables_csv"]
