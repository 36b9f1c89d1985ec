"""Pinhole cameras (OpenGL / nerfstudio convention), rays, projection and the multi-view rig.

Conventions (docs/design.md): `c2w` is the camera-to-world matrix with OpenGL camera axes, +X right, +Y up,
+Z back, so the camera looks along its -Z axis. Pixel (col, row) = (u, v) covers [u, u+1) x [v, v+1);
its centre is (u + 0.5, v + 0.5). Rows grow downwards. Lens distortion is OpenCV's radial-tangential
model (k1, k2, p1, p2, k3: the radial factor 1 + k1 r^2 + k2 r^4 + k3 r^6) on the normalised image
coordinates (x right, y down), as nerfstudio's `OPENCV` camera model and COLMAP's SIMPLE_RADIAL, RADIAL,
OPENCV and FULL_OPENCV (the latter with k4 = k5 = k6 = 0). Models and terms beyond it (fisheye,
OpenCV's rational k4..k6, nerfstudio's 8th-order k4, thin prism) are refused by name, never dropped:
`Camera.from_dict` for transforms.json fields, `colmap_intrinsics` for COLMAP cameras.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

_DISTORTION = ("k1", "k2", "p1", "p2", "k3")  # OpenCV's order of distCoeffs

# transforms.json `camera_model` values read (nerfstudio's perspective models; all use k1, k2, k3, p1, p2).
NERFSTUDIO_MODELS: tuple[str, ...] = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
# Every intrinsic field `Camera.from_dict` looks at (read, or refused when it is not zero): a reader that
# takes shared intrinsics from the top level of a transforms.json should pass all of these on.
NERFSTUDIO_INTRINSIC_KEYS: tuple[str, ...] = (
    "camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h",
    "k1", "k2", "k3", "p1", "p2", "k4", "k5", "k6", "distortion_params",
)  # fmt: skip
_UNMODELLED_KEYS = {
    "k4": "an r^8 radial term in nerfstudio's OPENCV model, a rational one in OpenCV's",
    "k5": "OpenCV's rational k5",
    "k6": "OpenCV's rational k6",
}
_NERFSTUDIO_OTHER_MODELS = {
    "OPENCV_FISHEYE": "a fisheye: k1..k4 act on the ray angle",
    "FISHEYE624": "a fisheye with 6 radial, 2 tangential and 4 thin-prism terms",
    "EQUIRECTANGULAR": "a 360-degree panorama",
}


class CameraError(ValueError):
    """A camera description that cannot be used (bad matrix, intrinsics or dictionary field)."""


def _as_pose(c2w: Any, name: str = "c2w") -> np.ndarray:
    """Check and return a rigid 4x4 camera-to-world matrix (float64, read-only)."""
    try:
        m = np.array(c2w, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CameraError(f"{name}: not a numeric 4x4 matrix ({exc})") from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise CameraError(f"{name}: expected a 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise CameraError(f"{name}: contains NaN or inf")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise CameraError(f"{name}: last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        raise CameraError(f"{name}: the rotation part is not a proper rotation (orthonormal, det +1)")
    m.setflags(write=False)
    return m


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera with optional OpenCV radial-tangential distortion.

    Attributes:
        c2w: (4, 4) camera-to-world, OpenGL axes (+X right, +Y up, +Z back; the camera looks along -Z).
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (the image centre is (width / 2, height / 2)).
        width, height: image size in pixels.
        k1, k2, p1, p2, k3: OpenCV distortion coefficients, in OpenCV's order (0 = ideal pinhole):
            radial factor 1 + k1 r^2 + k2 r^4 + k3 r^6, tangential p1, p2.
    """

    c2w: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "c2w", _as_pose(self.c2w))
        for name in ("fx", "fy", "cx", "cy", *_DISTORTION):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise CameraError(f"{name}: must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"fx, fy: focal lengths must be positive, got {self.fx}, {self.fy}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or int(value) <= 0:
                raise CameraError(f"{name}: must be a positive integer, got {value}")
            object.__setattr__(self, name, int(value))

    # ---------------------------------------------------------------- geometry
    @property
    def position(self) -> np.ndarray:
        """Camera centre in world coordinates, (3,)."""
        return self.c2w[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction in world coordinates (the camera's -Z axis), (3,)."""
        return -self.c2w[:3, 2].copy()

    @property
    def w2c(self) -> np.ndarray:
        """World-to-camera matrix (4, 4)."""
        r, t = self.c2w[:3, :3], self.c2w[:3, 3]
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ t
        return m

    @property
    def has_distortion(self) -> bool:
        return any(getattr(self, k) != 0.0 for k in _DISTORTION)

    def pixel_grid(self) -> np.ndarray:
        """All pixels as (H*W, 2) int (col, row), row-major."""
        rows, cols = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        return np.stack([cols.ravel(), rows.ravel()], axis=1)

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted (x, y) -> distorted, OpenCV's model (x right, y down)."""
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return xd, yd

    def _undistort(
        self, xd: np.ndarray, yd: np.ndarray, iterations: int = 20, tol: float = 1e-15
    ) -> tuple[np.ndarray, np.ndarray]:
        """Normalised distorted (xd, yd) -> undistorted: Newton's method on `_distort` from (xd, yd),
        stopping once every step is below `tol` (normalised units). Inside the lens's invertible zone it
        converges to rounding error in a few steps; beyond the fold of a strong distortion (where the
        model is no longer one-to-one) the result is whatever the iterations reach."""
        k1, k2, k3, p1, p2 = self.k1, self.k2, self.k3, self.p1, self.p2
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
            fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
            fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
            jxx = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
            jyy = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
            jxy = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y  # = jyx
            det = jxx * jyy - jxy * jxy
            ok = np.abs(det) > 1e-12
            det = np.where(ok, det, 1.0)
            step_x = np.where(ok, (fx * jyy - fy * jxy) / det, 0.0)
            step_y = np.where(ok, (fy * jxx - fx * jxy) / det, 0.0)
            x, y = x - step_x, y - step_y
            if not np.any(np.abs(step_x) > tol) and not np.any(np.abs(step_y) > tol):
                break
        return x, y

    def rays(self, pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays through pixel centres.

        Args:
            pixels: (N, 2) integer (col, row) pixel indices, or None for every pixel in row-major order.

        Returns:
            origins (N, 3) and unit directions (N, 3), float64.
        """
        if pixels is None:
            pixels = self.pixel_grid()
        pixels = np.asarray(pixels)
        if pixels.ndim != 2 or pixels.shape[1] != 2:
            raise ValueError(f"pixels: expected an (N, 2) array of (col, row), got shape {pixels.shape}")
        u = pixels[:, 0].astype(np.float64) + 0.5
        v = pixels[:, 1].astype(np.float64) + 0.5
        # Normalised image coordinates, OpenCV orientation (x right, y down).
        x = (u - self.cx) / self.fx
        y = (v - self.cy) / self.fy
        if self.has_distortion:
            x, y = self._undistort(x, y)
        # Camera-frame direction (x, -y, -1) in OpenGL axes, rotated to the world. Written out rather
        # than as an (N, 3) @ (3, 3) product, which multi-threaded BLAS makes slow for large N.
        r = self.c2w[:3, :3]
        d = x[:, None] * r[:, 0] - y[:, None] * r[:, 1] - r[:, 2]
        d /= np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]
        origins = np.broadcast_to(self.c2w[:3, 3], d.shape).copy()
        return origins, d

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to continuous pixel coordinates.

        Args:
            points: (N, 3) world points.

        Returns:
            uv (N, 2): (col, row) in pixels, pixel (i, j) spanning [i, i+1) x [j, j+1);
            depth (N,): distance along the viewing axis (positive in front of the camera).
            Points at or behind the camera plane get uv = NaN.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points: expected an (N, 3) array, got shape {points.shape}")
        rel = points - self.c2w[:3, 3]
        p_cam = np.stack([rel @ self.c2w[:3, k] for k in range(3)], axis=1)
        depth = -p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(depth > 0, p_cam[:, 0] / depth, np.nan)
            y = np.where(depth > 0, -p_cam[:, 1] / depth, np.nan)
        if self.has_distortion:
            x, y = self._distort(x, y)
        uv = np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=1)
        return uv, depth

    # ---------------------------------------------------------------- serialisation
    def intrinsics_dict(self) -> dict[str, Any]:
        """The nerfstudio intrinsic fields (camera_model, fl_x, fl_y, cx, cy, w, h, k1, k2, p1, p2, and
        k3 when it is not zero)."""
        out = {
            "camera_model": "OPENCV",
            "fl_x": self.fx,
            "fl_y": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "w": self.width,
            "h": self.height,
            **{k: getattr(self, k) for k in ("k1", "k2", "p1", "p2")},
        }
        if self.k3 != 0.0:
            out["k3"] = self.k3
        return out

    def to_dict(self) -> dict[str, Any]:
        """nerfstudio fields: intrinsics plus `transform_matrix` (camera-to-world, OpenGL)."""
        return {**self.intrinsics_dict(), "transform_matrix": self.c2w.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], defaults: dict[str, Any] | None = None) -> Camera:
        """Build a camera from nerfstudio fields; missing intrinsics are taken from `defaults` (the
        transforms.json top level; a frame's own field wins, one by one).

        Reads `camera_model` (one of NERFSTUDIO_MODELS), fl_x, fl_y, cx, cy, w, h, k1, k2, k3, p1, p2, and
        nerfstudio's `distortion_params` list [k1, k2, k3, k4, p1, p2]. Refuses, rather than drops, what
        this camera cannot model: another camera_model (fisheye, panorama), a non-zero k4 / k5 / k6, a
        `distortion_params` of another length, or one that contradicts k1..p2 given beside it.

        Raises:
            CameraError: a field is missing, invalid or not modelled (the message starts with its name).
        """
        frame = _expand_distortion_params(d, "")
        top = _expand_distortion_params(defaults or {}, " (top level)")
        merged = {**top, **frame}
        model = merged.get("camera_model", "OPENCV")
        if model not in NERFSTUDIO_MODELS:
            what = _NERFSTUDIO_OTHER_MODELS.get(model) if isinstance(model, str) else None
            raise CameraError(
                f"camera_model: {model!r}{f' ({what})' if what else ''} is not modelled; softnerf reads "
                f"{', '.join(NERFSTUDIO_MODELS)} (pinhole with k1, k2, k3, p1, p2): undistort the images "
                "onto a pinhole camera first"
            )
        missing = [k for k in ("fl_x", "cx", "cy", "w", "h", "transform_matrix") if k not in merged]
        if missing:
            raise CameraError(f"{', '.join(missing)}: missing")
        values: dict[str, float] = {}
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h", *_DISTORTION, *_UNMODELLED_KEYS):
            if key in merged:
                values[key] = _finite_number(merged[key], key if key in frame else f"{key} (top level)")
        for key, what in _UNMODELLED_KEYS.items():
            if values.get(key, 0.0) != 0.0:
                at = key if key in frame else f"{key} (top level)"
                raise CameraError(
                    f"{at}: {values[key]!r} is not modelled ({what}); softnerf's lens model is OpenCV's "
                    "k1, k2, k3, p1, p2: undistort the images onto a pinhole camera first"
                )
        return cls(
            c2w=_as_pose(merged["transform_matrix"], "transform_matrix"),
            fx=values["fl_x"],
            fy=values.get("fl_y", values["fl_x"]),
            cx=values["cx"],
            cy=values["cy"],
            width=values["w"],
            height=values["h"],
            **{k: values.get(k, 0.0) for k in _DISTORTION},
        )


def _finite_number(value: Any, name: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise CameraError(f"{name}: not a number ({value!r:.80})")
    out = float(value)
    if not math.isfinite(out):
        raise CameraError(f"{name}: must be finite, got {value!r}")
    return out


_DISTORTION_PARAMS_ORDER = ("k1", "k2", "k3", "k4", "p1", "p2")  # nerfstudio's get_distortion_params


def _expand_distortion_params(level: dict[str, Any], where: str) -> dict[str, Any]:
    """One level (a frame, or the top level) with nerfstudio's `distortion_params` [k1, k2, k3, k4, p1, p2]
    spelled out as keys; keys given beside it must agree with it."""
    if "distortion_params" not in level:
        return dict(level)
    name = f"distortion_params{where}"
    params = level["distortion_params"]
    if not isinstance(params, (list, tuple)):
        raise CameraError(f"{name}: expected a list [k1, k2, k3, k4, p1, p2], got {params!r:.80}")
    if len(params) != len(_DISTORTION_PARAMS_ORDER):
        raise CameraError(
            f"{name}: {len(params)} values; softnerf reads nerfstudio's 6 [k1, k2, k3, k4, p1, p2] of a "
            "perspective camera (other layouts, e.g. FISHEYE624's 12, are not modelled)"
        )
    out = {k: v for k, v in level.items() if k != "distortion_params"}
    for key, value in zip(_DISTORTION_PARAMS_ORDER, params):
        value = _finite_number(value, f"{name}[{_DISTORTION_PARAMS_ORDER.index(key)}] ({key})")
        if key in out and _finite_number(out[key], f"{key}{where}") != value:
            raise CameraError(f"{name}: its {key} = {value!r} contradicts {key}{where} = {out[key]!r}")
        out[key] = value
    return out


# COLMAP's camera models read, with their parameters in COLMAP's order (src/colmap/sensor/models.h;
# pycolmap's Camera.params_info lists the same).
COLMAP_PARAMS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}
_COLMAP_RATIONAL = ("k4", "k5", "k6")  # FULL_OPENCV's denominator 1 + k4 r^2 + k5 r^4 + k6 r^6
_COLMAP_NOT_MODELLED = {
    "OPENCV_FISHEYE": "a fisheye: k1..k4 act on the ray angle",
    "SIMPLE_RADIAL_FISHEYE": "an equidistant fisheye",
    "RADIAL_FISHEYE": "an equidistant fisheye",
    "SIMPLE_FISHEYE": "an equidistant fisheye",
    "FISHEYE": "an equidistant fisheye",
    "THIN_PRISM_FISHEYE": "a fisheye with thin-prism terms",
    "RAD_TAN_THIN_PRISM_FISHEYE": "a fisheye with thin-prism terms",
    "FOV": "the arctan field-of-view lens model",
    "SIMPLE_DIVISION": "the division distortion model",
    "DIVISION": "the division distortion model",
    "EUCM": "the extended unified fisheye model",
    "EQUIRECTANGULAR": "a 360-degree panorama",
}


def colmap_intrinsics(model: str, params: Sequence[float]) -> dict[str, float]:
    """`Camera` keyword arguments (fx, fy, cx, cy, k1, k2, p1, p2, k3) of a COLMAP camera.

    Reads the models of COLMAP_PARAMS (FULL_OPENCV only with k4 = k5 = k6 = 0: the rational model is not
    modelled) and refuses every other one by name. COLMAP and this module both put the centre of the
    top-left pixel at (0.5, 0.5), so cx, cy carry over unchanged.

    Raises:
        CameraError: the model, or a parameter of it, cannot be modelled (the message names it).
    """
    names = COLMAP_PARAMS.get(model)
    if names is None:
        what = _COLMAP_NOT_MODELLED.get(model, "not a COLMAP model softnerf knows")
        raise CameraError(
            f"model: {model!r} ({what}) is not modelled; softnerf reads COLMAP's {', '.join(COLMAP_PARAMS)} "
            "(FULL_OPENCV with k4 = k5 = k6 = 0): undistort the images with "
            "COLMAP's image_undistorter first, or run SfM with one of these"
        )
    values = [_finite_number(v, f"params[{i}]") for i, v in enumerate(params)]
    if len(values) != len(names):
        raise CameraError(
            f"params: COLMAP's {model} has {len(names)} parameters ({', '.join(names)}), got {len(values)}"
        )
    v = dict(zip(names, values))
    rational = {k: v[k] for k in _COLMAP_RATIONAL if v.get(k, 0.0) != 0.0}
    if rational:
        given = ", ".join(f"{k} = {x!r}" for k, x in rational.items())
        raise CameraError(
            f"params: {model}'s {given} is not modelled (the rational radial denominator "
            "1 + k4 r^2 + k5 r^4 + k6 r^6); softnerf's lens model is OpenCV's k1, k2, k3, p1, p2: undistort "
            "the images with COLMAP's image_undistorter first, or calibrate with OPENCV"
        )
    f = v.get("f")
    return {
        "fx": v.get("fx", f),
        "fy": v.get("fy", f),
        "cx": v["cx"],
        "cy": v["cy"],
        "k1": v.get("k1", v.get("k", 0.0)),
        "k2": v.get("k2", 0.0),
        "p1": v.get("p1", 0.0),
        "p2": v.get("p2", 0.0),
        "k3": v.get("k3", 0.0),
    }


def look_at(
    eye: Sequence[float] | np.ndarray,
    target: Sequence[float] | np.ndarray,
    up: Sequence[float] | np.ndarray = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """Camera-to-world matrix (OpenGL axes) of a camera at `eye` looking at `target`.

    The camera's +Y axis is as close to `up` as possible; when the view is parallel to `up`, the world
    +Y axis (or +X) is used instead.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    back = eye - target
    norm = np.linalg.norm(back)
    if norm < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    back /= norm
    for candidate in (np.asarray(up, dtype=np.float64), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])):
        right = np.cross(candidate, back)
        if np.linalg.norm(right) > 1e-6 * max(1.0, np.linalg.norm(candidate)):
            break
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, back, eye
    return c2w


def ring_layout(n_views: int, elevations_deg: Sequence[float]) -> list[tuple[float, float]]:
    """(elevation, azimuth) in degrees of `n_views` views on rings of a sphere.

    Views are shared among the rings in proportion to each ring's circumference (cos elevation), spread
    evenly in azimuth on each ring, and every other ring is rotated by half a step so that views of
    neighbouring rings interleave.
    """
    if n_views < 1:
        raise ValueError(f"n_views: must be >= 1, got {n_views}")
    elev = sorted(float(e) for e in elevations_deg)
    if not elev:
        raise ValueError("elevations: at least one ring is needed")
    if n_views < len(elev):  # too few views for every ring: keep those closest to the equator
        elev = sorted(sorted(elev, key=abs)[:n_views])
    weights = np.array([max(math.cos(math.radians(e)), 0.05) for e in elev])
    share = weights / weights.sum() * n_views
    counts = np.maximum(1, np.floor(share).astype(int))
    while counts.sum() < n_views:  # largest remainders first
        counts[np.argmax(share - counts)] += 1
    while counts.sum() > n_views:
        counts[np.argmax(counts)] -= 1
    views = []
    for ring, (e, count) in enumerate(zip(elev, counts)):
        offset = 0.5 if ring % 2 else 0.0
        views += [(e, 360.0 * (k + offset) / count) for k in range(count)]
    return views


DEFAULT_ELEVATIONS_DEG: tuple[float, ...] = (-60.0, -30.0, 0.0, 30.0, 60.0)


def camera_rig(
    center: Sequence[float] | np.ndarray,
    radius: float,
    n_views: int = 65,
    width: int = 200,
    height: int | None = None,
    fov_deg: float | None = None,
    box: np.ndarray | None = None,
    margin: float = 1.05,
    elevations_deg: Sequence[float] = DEFAULT_ELEVATIONS_DEG,
    azimuth_offset_deg: float = 0.0,
) -> list[Camera]:
    """Views on rings of a sphere around `center`, each looking at it, all with the same intrinsics.

    Args:
        center: (3,) the point looked at (the workspace centre), metres.
        radius: distance of every camera from `center`, metres.
        n_views: number of cameras (65 as the paper).
        width, height: image size in pixels (height defaults to width).
        fov_deg: the full horizontal field of view. None: the smallest one for which every corner of
            `box` lands inside every image (times `margin`).
        box: (2, 3) [[xmin, ymin, zmin], [xmax, ymax, zmax]], the scene box to fit (needed when
            fov_deg is None).
        margin: > 1 leaves a border around the fitted box.
        elevations_deg: ring elevations (negative = from below).
        azimuth_offset_deg: rotates the whole rig about the world Z axis.
    """
    height = width if height is None else height
    center = np.asarray(center, dtype=np.float64)
    if radius <= 0:
        raise ValueError(f"radius: must be positive, got {radius}")
    poses = []
    for elev, azim in ring_layout(n_views, elevations_deg):
        e, a = math.radians(elev), math.radians(azim + azimuth_offset_deg)
        eye = center + radius * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        poses.append(look_at(eye, center, up=(0.0, 0.0, 1.0)))
    aspect = width / height
    if fov_deg is not None:
        tan_x = math.tan(math.radians(fov_deg) / 2.0)
    else:
        if box is None:
            raise ValueError("camera_rig: give fov_deg or the scene box to fit")
        corners = _box_corners(np.asarray(box, dtype=np.float64))
        tan_x = 0.0
        for c2w in poses:
            p = (corners - c2w[:3, 3]) @ c2w[:3, :3]
            depth = -p[:, 2]
            if np.any(depth <= 1e-6):
                raise ValueError(f"radius: {radius} m puts cameras inside the scene box; use a larger radius")
            tan_x = max(
                tan_x, float(np.max(np.abs(p[:, 0]) / depth)), float(np.max(np.abs(p[:, 1]) / depth)) * aspect
            )
        tan_x *= margin
    fx = (width / 2.0) / tan_x
    return [Camera(c2w, fx, fx, width / 2.0, height / 2.0, width, height) for c2w in poses]


def _box_corners(box: np.ndarray) -> np.ndarray:
    if box.shape != (2, 3) or np.any(box[1] < box[0]):
        raise ValueError(f"box: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {box.tolist()}")
    idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return box[idx, [0, 1, 2]]


def rig_radius_for_box(box: np.ndarray, factor: float = 1.6) -> float:
    """A camera distance for a box: `factor` times the radius of the box's bounding sphere."""
    box = np.asarray(box, dtype=np.float64)
    return factor * 0.5 * float(np.linalg.norm(box[1] - box[0]))
