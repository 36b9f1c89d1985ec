"""CPU ray-casting of triangle meshes with Embree (embreex): RGB, exact robot mask and depth.

A scene is a list of `Surface`s (a trimesh mesh, an albedo, and whether it is part of the robot).
One ray per pixel through the pixel centre, so masks are exact (no anti-aliasing) and the robot can
be told from the plain background by colour alone, as in the paper's simulated data: the robot is a
Lambert-shaded grey whose darkest value stays well above the background grey (`mask_from_colour`).

An optional textured backdrop (`make_backdrop`: an inward-facing room with a procedural checker and
noise texture on its walls and floor) gives image features for structure-from-motion; the mask still
holds the robot only. Other surfaces (a floor, a mount) are added the same way: a `Surface` whose
albedo is a constant or a function of the hit points.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import trimesh
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from softnerf.data.cameras import Camera

Albedo = Callable[[np.ndarray], np.ndarray] | tuple[float, float, float]
"""RGB albedo in [0, 1]: a constant, or a function of (N, 3) world hit points -> (N, 3)."""


@dataclass
class Surface:
    """A mesh in the scene.

    Attributes:
        mesh: the triangle mesh (metres, world frame).
        albedo: RGB in [0, 1], constant or a function of the world hit points (a procedural texture).
        is_robot: hits on this surface count in the mask.
        smooth: shade with interpolated vertex normals (else face normals).
    """

    mesh: trimesh.Trimesh
    albedo: Albedo = (0.78, 0.78, 0.78)
    is_robot: bool = False
    smooth: bool = True


@dataclass(frozen=True)
class Shading:
    """Lambert + ambient shading under fixed world-space directional lights (view-independent colour).

    Attributes:
        ambient: share of the albedo every lit or unlit point gets.
        lights: (direction towards the light, weight) pairs; the weights sum to 1 so that the brightest
            point gets exactly its albedo.
        background: RGB in [0, 1] of rays that hit nothing.
    """

    ambient: float = 0.35
    lights: tuple[tuple[tuple[float, float, float], float], ...] = (
        ((0.35, -0.45, 0.82), 0.7),
        ((-0.4, 0.55, -0.35), 0.3),
    )
    background: tuple[float, float, float] = (0.1, 0.1, 0.1)


ROBOT_GREY: tuple[float, float, float] = (0.78, 0.78, 0.78)
DEFAULT_SHADING = Shading()


@dataclass
class RenderResult:
    """One rendered view.

    Attributes:
        rgb: (H, W, 3) uint8.
        mask: (H, W) bool, True where the first hit is a robot surface.
        depth: (H, W) float32, distance along the camera's viewing axis to the first hit of any surface;
            inf where the ray hits nothing.
    """

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray


@dataclass
class Hits:
    """First hits of a batch of rays. `surface` is -1 for a miss (then t is inf)."""

    t: np.ndarray
    surface: np.ndarray
    face: np.ndarray
    u: np.ndarray
    v: np.ndarray


@dataclass
class RayCaster:
    """An Embree scene of surfaces, built once and cast against many times (e.g. all views of a shape)."""

    surfaces: Sequence[Surface]
    chunk: int = 1 << 16
    _scene: rtcore_scene.EmbreeScene = field(init=False, repr=False)
    _vertex_normals: list[np.ndarray] = field(init=False, repr=False)
    _face_normals: list[np.ndarray] = field(init=False, repr=False)
    _bounds: list[np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.surfaces:
            raise ValueError("surfaces: the scene needs at least one surface")
        self._scene = rtcore_scene.EmbreeScene()
        self._vertex_normals, self._face_normals, self._bounds = [], [], []
        for i, surface in enumerate(self.surfaces):
            mesh = surface.mesh
            if len(mesh.faces) == 0:
                raise ValueError(f"surfaces[{i}].mesh: has no faces")
            # Embree numbers geometries in insertion order: geomID == index in `surfaces`.
            TriangleMesh(
                self._scene,
                np.ascontiguousarray(mesh.vertices, dtype=np.float32),
                np.ascontiguousarray(mesh.faces, dtype=np.int32),
            )
            self._face_normals.append(np.asarray(mesh.face_normals, dtype=np.float64))
            self._bounds.append(np.asarray(mesh.bounds, dtype=np.float64))
            self._vertex_normals.append(np.asarray(mesh.vertex_normals, dtype=np.float64))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hit of each ray (directions need not be unit; t is in units of |direction|)."""
        origins = np.ascontiguousarray(origins, dtype=np.float32)
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        out = self._scene.run(origins, directions, output=1)
        surface = out["geomID"].astype(np.int64)
        hit = surface >= 0
        t = np.where(hit, out["tfar"].astype(np.float64), np.inf)
        return Hits(t=t, surface=surface, face=out["primID"].astype(np.int64), u=out["u"], v=out["v"])

    def _normals(self, hits: Hits, index: np.ndarray, k: int) -> np.ndarray:
        surface = self.surfaces[k]
        faces = hits.face[index]
        if not surface.smooth:
            return self._face_normals[k][faces]
        tri = np.asarray(surface.mesh.faces)[faces]
        vn = self._vertex_normals[k]
        u = hits.u[index, None].astype(np.float64)
        v = hits.v[index, None].astype(np.float64)
        # Embree's barycentrics: p = (1 - u - v) p0 + u p1 + v p2.
        n = (1.0 - u - v) * vn[tri[:, 0]] + u * vn[tri[:, 1]] + v * vn[tri[:, 2]]
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def footprint(self, camera: Camera, pad: int = 2) -> np.ndarray | None:
        """Flat indices (row-major) of the pixels that can see any surface, or None for all of them.

        The union of the image rectangles of every surface's bounding box (exact for a pinhole camera
        when the box is in front of it: the projection of a convex box is the hull of its projected
        corners). Surfaces around or behind the camera (a backdrop room) and distorted cameras give None.
        """
        if camera.has_distortion:
            return None
        lo, hi = np.array([np.inf, np.inf]), np.array([-np.inf, -np.inf])
        for bounds in self._bounds:
            corners = bounds[np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]), [0, 1, 2]]
            uv, depth = camera.project(corners)
            if np.any(depth <= 1e-9):
                return None
            lo, hi = np.minimum(lo, uv.min(axis=0)), np.maximum(hi, uv.max(axis=0))
        c0, r0 = np.maximum(np.floor(lo).astype(int) - pad, 0)
        c1, r1 = np.minimum(np.ceil(hi).astype(int) + pad, [camera.width, camera.height])
        if c0 == 0 and r0 == 0 and c1 == camera.width and r1 == camera.height:
            return None
        if c1 <= c0 or r1 <= r0:
            return np.zeros(0, dtype=np.int64)
        return (np.arange(r0, r1)[:, None] * camera.width + np.arange(c0, c1)[None, :]).ravel()

    def render(
        self,
        camera: Camera,
        shading: Shading = DEFAULT_SHADING,
        rays: tuple[np.ndarray, np.ndarray] | None = None,
        cull: bool = True,
    ) -> RenderResult:
        """Render one view: RGB, exact robot mask, depth along the viewing axis.

        With `cull`, only the pixels of the scene's image footprint are cast. `rays` may pass
        `camera.rays()` (all pixels) computed earlier, to reuse them for many shapes.
        """
        h, w = camera.height, camera.width
        sel = self.footprint(camera) if cull else None
        if sel is None:
            sel = np.arange(h * w)
        rgb = np.empty((h * w, 3), dtype=np.uint8)
        rgb[:] = np.clip(np.rint(np.asarray(shading.background) * 255.0), 0, 255).astype(np.uint8)
        mask = np.zeros(h * w, dtype=bool)
        depth = np.full(h * w, np.inf, dtype=np.float32)
        # In chunks: bounded memory and cache-sized temporaries for large images.
        for start in range(0, len(sel), self.chunk):
            idx = sel[start : start + self.chunk]
            if rays is None:
                origins, dirs = camera.rays(np.stack([idx % w, idx // w], axis=1))
            else:
                origins, dirs = rays[0][idx], rays[1][idx]
            rgb[idx], mask[idx], depth[idx] = self._shade(camera, origins, dirs, shading)
        return RenderResult(rgb=rgb.reshape(h, w, 3), mask=mask.reshape(h, w), depth=depth.reshape(h, w))

    def _shade(
        self, camera: Camera, origins: np.ndarray, dirs: np.ndarray, shading: Shading
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        hits = self.cast(origins, dirs)
        colour = np.empty((len(dirs), 3), dtype=np.float64)
        colour[:] = shading.background
        light_dirs = np.array([d for d, _ in shading.lights], dtype=np.float64)
        light_dirs /= np.linalg.norm(light_dirs, axis=1, keepdims=True)
        light_w = np.array([w for _, w in shading.lights], dtype=np.float64)
        for k, surface in enumerate(self.surfaces):
            index = np.nonzero(hits.surface == k)[0]
            if len(index) == 0:
                continue
            normals = self._normals(hits, index, k)
            # Face the normal towards the ray (robust to inverted or open meshes).
            flip = np.einsum("ij,ij->i", normals, dirs[index]) > 0
            normals[flip] *= -1.0
            lambert = np.clip(normals @ light_dirs.T, 0.0, None) @ light_w
            intensity = shading.ambient + (1.0 - shading.ambient) * lambert
            if callable(surface.albedo):
                points = origins[index] + hits.t[index, None] * dirs[index]
                albedo = np.asarray(surface.albedo(points), dtype=np.float64)
            else:
                albedo = np.asarray(surface.albedo, dtype=np.float64)[None, :]
            colour[index] = albedo * intensity[:, None]
        robot_ids = np.array([k for k, s in enumerate(self.surfaces) if s.is_robot], dtype=np.int64)
        mask = np.isin(hits.surface, robot_ids)
        depth = (hits.t * (dirs @ camera.forward)).astype(np.float32)
        rgb = np.clip(np.rint(colour * 255.0), 0, 255).astype(np.uint8)
        return rgb, mask, depth


def robot_surface(mesh: trimesh.Trimesh, albedo: Albedo = ROBOT_GREY) -> Surface:
    """The robot: a grey Lambertian surface that counts in the mask."""
    return Surface(mesh=mesh, albedo=albedo, is_robot=True)


def render_mesh(
    mesh: trimesh.Trimesh,
    camera: Camera,
    backdrop: Surface | None = None,
    shading: Shading = DEFAULT_SHADING,
) -> RenderResult:
    """Render a robot mesh from one camera (for many views build a `RayCaster` once instead)."""
    surfaces = [robot_surface(mesh)] + ([backdrop] if backdrop is not None else [])
    return RayCaster(surfaces).render(camera, shading)


def mask_threshold(shading: Shading = DEFAULT_SHADING, albedo: Sequence[float] = ROBOT_GREY) -> float:
    """A grey level (0-255) between the background and the darkest robot pixel."""
    darkest_robot = 255.0 * shading.ambient * min(albedo)
    background = 255.0 * max(shading.background)
    if darkest_robot <= background:
        raise ValueError("shading: the robot's darkest grey is not above the background grey")
    return 0.5 * (darkest_robot + background)


def mask_from_colour(rgb: np.ndarray, shading: Shading = DEFAULT_SHADING) -> np.ndarray:
    """Recover the robot mask of a plain-background render from its grey values (the paper's way)."""
    return np.asarray(rgb).max(axis=-1) > mask_threshold(shading)


# ---------------------------------------------------------------- textured backdrop
@functools.lru_cache(maxsize=16)
def _lattice(seed: int, size: int = 64) -> np.ndarray:
    return np.random.default_rng([seed, 12345]).random((size, size, size)).astype(np.float32)


def value_noise(points: np.ndarray, scale: float, seed: int = 0) -> np.ndarray:
    """Smooth 3D value noise in [0, 1]: a seeded random lattice with spacing `scale` (metres), trilinearly
    interpolated (it repeats every 64 lattice cells)."""
    lattice = _lattice(seed).ravel()
    n = round(len(lattice) ** (1 / 3))
    p = np.asarray(points, dtype=np.float32) / np.float32(scale)
    base = np.floor(p)
    f = p - base
    i0 = base.astype(np.int64) % n
    i1 = (i0 + 1) % n
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    out = np.zeros(len(p), dtype=np.float32)
    for ix, wx in ((i0[:, 0], 1.0 - fx), (i1[:, 0], fx)):
        for iy, wy in ((i0[:, 1], 1.0 - fy), (i1[:, 1], fy)):
            row = (ix * n + iy) * n
            wxy = wx * wy
            out += wxy * (1.0 - fz) * np.take(lattice, row + i0[:, 2])
            out += wxy * fz * np.take(lattice, row + i1[:, 2])
    return out.astype(np.float64)


def backdrop_texture(
    cell: float, seed: int = 0, origin: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)
) -> Callable[[np.ndarray], np.ndarray]:
    """A colourful checker (cells of `cell` metres, aligned on `origin` + a quarter cell) modulated by
    multi-octave noise, as a function of world points; RGB in [0, 1]."""
    origin = np.asarray(origin, dtype=np.float64)

    def albedo(points: np.ndarray) -> np.ndarray:
        local = np.asarray(points, dtype=np.float64) - origin
        # The quarter-cell shift keeps planes at whole multiples of `cell` (the room's walls) off the
        # checker's edges, where rounding would make the colour flicker.
        checker = (np.floor(local / cell + 0.25).astype(np.int64).sum(axis=1) % 2).astype(np.float64)
        noise = sum(value_noise(local, cell / 2**o, seed + o) / 2**o for o in range(1, 4)) / 0.875
        hue = value_noise(local, 2.0 * cell, seed + 17)
        base = np.stack([0.45 + 0.5 * hue, 0.75 - 0.3 * hue, 0.4 + 0.5 * (1.0 - hue)], axis=1)
        shade = 0.55 + 0.25 * checker + 0.35 * noise
        return np.clip(base * shade[:, None], 0.0, 1.0)

    return albedo


def make_backdrop(center: Sequence[float] | np.ndarray, half_size: float, seed: int = 0) -> Surface:
    """An inward-facing textured room (four walls, floor and ceiling) centred on `center`.

    Make `half_size` larger than the camera distance so that all cameras are inside the room.
    """
    room = trimesh.creation.box(extents=[2.0 * half_size] * 3)
    room.invert()  # normals point inwards, towards the cameras
    center = np.asarray(center, dtype=np.float64)
    room.apply_translation(center)
    texture = backdrop_texture(cell=half_size / 6.0, seed=seed, origin=center)
    return Surface(mesh=room, albedo=texture, smooth=False)
