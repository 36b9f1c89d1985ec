"""The trunk's surface: its radius profile swept along the backbone frames (watertight, metres)."""

from __future__ import annotations

import numpy as np
import trimesh


def ring_vertices(centerline: np.ndarray, frames: np.ndarray, radii: np.ndarray, n_around: int) -> np.ndarray:
    """Vertices (K, n_around, 3) of the circular cross-sections: c_k + r_k (cos t d1_k + sin t d2_k)."""
    theta = np.linspace(0.0, 2.0 * np.pi, n_around, endpoint=False)
    d1, d2 = frames[:, :, 0], frames[:, :, 1]
    radial = np.cos(theta)[None, :, None] * d1[:, None, :] + np.sin(theta)[None, :, None] * d2[:, None, :]
    return centerline[:, None, :] + radii[:, None, None] * radial


def sweep_mesh(
    centerline: np.ndarray, frames: np.ndarray, radii: np.ndarray, n_around: int = 48
) -> trimesh.Trimesh:
    """Watertight tube through the rings at the centreline points, closed by flat end caps.

    Args:
        centerline: (K, 3) points base to tip.
        frames: (K, 3, 3) material frames, columns (d1, d2, tangent).
        radii: (K,) outer radius at each point.
        n_around: vertices per ring.
    """
    K = len(centerline)
    if K < 2 or n_around < 3:
        raise ValueError("sweep_mesh needs at least 2 rings of at least 3 vertices")
    rings = ring_vertices(centerline, frames, radii, n_around).reshape(-1, 3)
    verts = np.concatenate([rings, centerline[:1], centerline[-1:]])
    base_c, tip_c = K * n_around, K * n_around + 1
    k = np.arange(K - 1)[:, None]
    i = np.arange(n_around)[None, :]
    a = k * n_around + i
    b = k * n_around + (i + 1) % n_around
    c = b + n_around
    d = a + n_around
    side = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    i1 = np.arange(n_around)
    i2 = (i1 + 1) % n_around
    base = np.stack([np.full(n_around, base_c), i2, i1], -1)
    off = (K - 1) * n_around
    tip = np.stack([np.full(n_around, tip_c), off + i1, off + i2], -1)
    faces = np.concatenate([side, base, tip])
    return trimesh.Trimesh(vertices=verts, faces=faces, process=False)
