"""Undistortion onto pinhole cameras: the trainer casts pinhole rays, so distorted frames are resampled
onto the pinhole camera with the same focal lengths, principal point, size and pose."""

from __future__ import annotations

import numpy as np

from softnerf.data.cameras import Camera
from softnerf.data.optional import optional_import


def undistort(
    rgb: np.ndarray, mask: np.ndarray | None, camera: Camera
) -> tuple[np.ndarray, np.ndarray | None, Camera]:
    """Images of a distorted camera resampled onto the pinhole camera with the same fx, fy, cx, cy, size
    and pose (bilinear for RGB; the mask resampled bilinearly and thresholded at one half)."""
    cv2 = optional_import("cv2", "undistortion")
    pinhole = Camera(c2w=camera.c2w, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy,
                     width=camera.width, height=camera.height)  # fmt: skip
    if not camera.has_distortion:
        return rgb, mask, pinhole
    # OpenCV pixel coordinates put the top-left pixel's centre at (0, 0), ours at (0.5, 0.5); its distCoeffs
    # are (k1, k2, p1, p2, k3), the model of `Camera`.
    k = np.array([[camera.fx, 0, camera.cx - 0.5], [0, camera.fy, camera.cy - 0.5], [0, 0, 1]])
    dist = np.array([camera.k1, camera.k2, camera.p1, camera.p2, camera.k3])
    map_x, map_y = cv2.initUndistortRectifyMap(k, dist, None, k, (camera.width, camera.height), cv2.CV_32FC1)
    out_rgb = cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out_mask = None
    if mask is not None:
        m = cv2.remap(mask.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        out_mask = m > 0.5
    return out_rgb, out_mask, pinhole
