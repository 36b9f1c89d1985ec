"""Mesh extraction: a field (SDF or occupancy) on a grid, then marching cubes on its level set.

A dense 256^3 grid is 16.7 M field queries. Coarse-to-fine sampling queries the full-resolution
grid only in blocks near the surface: the field is first sampled on every `block`-th grid point (a
sub-grid of the fine grid, so those values are reused), a block is refined where its coarse corners
change sign or come closer to the surface than the block's diagonal (SDF mode), and refined blocks
are dilated by one block. Everywhere else the fine grid holds the coarse sign at a large magnitude,
so marching cubes produces the same triangles as the dense grid wherever the surface lies inside
refined blocks (always, for a field that is 1-Lipschitz, as an SDF is).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import trimesh
from scipy import ndimage

log = logging.getLogger(__name__)

FieldFn = Callable[[torch.Tensor], torch.Tensor]
Inside = Literal["negative", "positive"]


@dataclass
class SampledGrid:
    """A field sampled on a regular grid, signed so that the surface is `values == 0`, inside > 0.

    Attributes:
        values: (R, R, R) float32, indexed [ix, iy, iz]; positive inside the object.
        origin: (3,) world position of grid point (0, 0, 0), metres.
        spacing: (3,) distance between neighbouring grid points per axis, metres.
        n_queries: number of points the field was queried at.
        refined: (R, R, R) bool, where `values` are exact field values (all True for a dense grid).
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: np.ndarray
    n_queries: int
    refined: np.ndarray


def _check_bounds(bounds: np.ndarray | torch.Tensor) -> np.ndarray:
    b = np.asarray(bounds.detach().cpu() if isinstance(bounds, torch.Tensor) else bounds, dtype=np.float64)
    if b.shape != (2, 3) or not np.all(np.isfinite(b)):
        raise ValueError(f"bounds: expected a finite (2, 3) array [min, max], got shape {b.shape}")
    if np.any(b[1] <= b[0]):
        raise ValueError(f"bounds: max must exceed min on every axis, got {b.tolist()}")
    return b


def _query(
    field_fn: FieldFn, points: np.ndarray, chunk: int, device: torch.device | str
) -> tuple[np.ndarray, int]:
    """Evaluate the field at (N, 3) points in chunks; returns float32 (N,) and the query count."""
    out = np.empty(len(points), dtype=np.float32)
    with torch.no_grad():
        for start in range(0, len(points), chunk):
            p = torch.from_numpy(np.ascontiguousarray(points[start : start + chunk], dtype=np.float32))
            v = field_fn(p.to(device))
            v = torch.as_tensor(v).detach().reshape(-1)
            if v.numel() != len(p):
                raise ValueError(
                    f"sdf_fn: returned {v.numel()} values for {len(p)} points; expected shape (N,)"
                )
            out[start : start + len(p)] = v.float().cpu().numpy()
    return out, len(points)


def _grid_points(origin: np.ndarray, spacing: np.ndarray, idx: tuple[np.ndarray, ...]) -> np.ndarray:
    return np.stack([origin[a] + spacing[a] * idx[a] for a in range(3)], axis=-1)


def _to_inside_positive(raw: np.ndarray, level: float, inside: Inside) -> np.ndarray:
    return (level - raw) if inside == "negative" else (raw - level)


def _query_indices(
    field_fn: FieldFn,
    idx: tuple[np.ndarray, ...],
    origin: np.ndarray,
    spacing: np.ndarray,
    chunk: int,
    device: torch.device | str,
    level: float,
    inside: Inside,
) -> tuple[np.ndarray, int]:
    """Field at grid indices, signed inside-positive; points are built per chunk to bound memory."""
    n = len(idx[0])
    out = np.empty(n, dtype=np.float32)
    for start in range(0, n, chunk):
        sl = tuple(a[start : start + chunk] for a in idx)
        raw, _ = _query(field_fn, _grid_points(origin, spacing, sl), chunk, device)
        out[start : start + chunk] = _to_inside_positive(raw, level, inside)
    return out, n


def _block_edges(resolution: int, block: int) -> np.ndarray:
    """Fine-grid indices of the coarse grid: 0, block, 2 block, ..., and the last index."""
    edges = np.arange(0, resolution - 1, block)
    return np.append(edges, resolution - 1)


def sample_grid(
    sdf_fn: FieldFn,
    bounds: np.ndarray | torch.Tensor,
    resolution: int = 256,
    level: float = 0.0,
    chunk: int = 2**18,
    coarse_to_fine: bool = True,
    inside: Inside = "negative",
    device: torch.device | str = "cpu",
    coarse_resolution: int = 64,
) -> SampledGrid:
    """Sample a field on a `resolution`^3 grid spanning `bounds`, signed inside-positive.

    Args:
        sdf_fn: (N, 3) float32 points on `device` -> (N,) values.
        bounds: (2, 3) [min, max] corners of the grid, metres; grid points include both corners.
        resolution: grid points per axis.
        level: the surface is `field == level`.
        chunk: points per call of `sdf_fn`.
        coarse_to_fine: query the full grid only near the surface (see the module docstring).
        inside: "negative" for an SDF (inside < level), "positive" for occupancy (inside > level).
        device: where the query points are put.
        coarse_resolution: points per axis of the coarse pass (about; the block size is an integer).

    NaN field values count as outside (with a warning: a NaN is no evidence of surface); +-inf
    become large finite values of the same sign.
    """
    if inside not in ("negative", "positive"):
        raise ValueError(f"inside: expected 'negative' (SDF) or 'positive' (occupancy), got {inside!r}")
    if resolution < 2:
        raise ValueError(f"resolution: need at least 2 grid points per axis, got {resolution}")
    if chunk < 1:
        raise ValueError(f"chunk: must be positive, got {chunk}")
    b = _check_bounds(bounds)
    origin = b[0]
    spacing = (b[1] - b[0]) / (resolution - 1)
    r = resolution
    block = max(1, round((r - 1) / max(1, coarse_resolution - 1)))
    if not coarse_to_fine or block < 2:
        values = np.empty(r**3, dtype=np.float32)
        for start in range(0, r**3, chunk):
            idx = np.unravel_index(np.arange(start, min(start + chunk, r**3)), (r, r, r))
            raw, _ = _query(sdf_fn, _grid_points(origin, spacing, idx), chunk, device)
            values[start : start + chunk] = _to_inside_positive(raw, level, inside)
        values = values.reshape(r, r, r)
        n_queries = r**3
        _clean(values)
        return SampledGrid(values, origin, spacing, n_queries, np.ones((r, r, r), dtype=bool))

    # Coarse pass on the sub-grid of block corners.
    edges = _block_edges(r, block)
    nc = len(edges)
    cidx = tuple(edges[a].ravel() for a in np.indices((nc, nc, nc), dtype=np.int32))
    coarse, n_queries = _query_indices(sdf_fn, cidx, origin, spacing, chunk, device, level, inside)
    coarse = coarse.reshape(nc, nc, nc)
    _clean(coarse)

    # Blocks (coarse cells) that may hold surface: sign change among the 8 corners, or (SDF) a
    # corner nearer to the surface than the block's diagonal.
    corners = [
        coarse[i : nc - 1 + i, j : nc - 1 + j, k : nc - 1 + k] for i in (0, 1) for j in (0, 1) for k in (0, 1)
    ]
    cmin = np.minimum.reduce(corners)
    cmax = np.maximum.reduce(corners)
    hit = (cmin <= 0) & (cmax >= 0)
    if inside == "negative":
        diag = float(np.linalg.norm(spacing * block))
        hit |= np.minimum.reduce([np.abs(c) for c in corners]) < diag
    hit = ndimage.binary_dilation(hit, structure=np.ones((3, 3, 3), dtype=bool))

    # Fine cells of refined blocks -> fine points to query (a point belongs to up to 8 cells).
    cell_block = np.searchsorted(edges, np.arange(r - 1), side="right") - 1
    cells = hit[np.ix_(cell_block, cell_block, cell_block)]
    refined = np.zeros((r, r, r), dtype=bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                refined[i : r - 1 + i, j : r - 1 + j, k : r - 1 + k] |= cells

    # Fill: the nearest coarse value's sign at a large magnitude; then the exact refined values.
    nearest = np.abs(np.arange(r)[:, None] - edges[None, :]).argmin(axis=1)
    big = float(max(1.0, np.abs(coarse).max() * 10.0))
    values = np.where(coarse >= 0, big, -big).astype(np.float32)[np.ix_(nearest, nearest, nearest)]
    already = np.zeros((r, r, r), dtype=bool)
    already[np.ix_(edges, edges, edges)] = True
    values[np.ix_(edges, edges, edges)] = coarse
    todo = refined & ~already
    fidx = tuple(a.astype(np.int32) for a in np.nonzero(todo))
    fine, n_fine = _query_indices(sdf_fn, fidx, origin, spacing, chunk, device, level, inside)
    _clean(fine)
    values[fidx] = fine
    refined |= already
    return SampledGrid(values, origin, spacing, n_queries + n_fine, refined)


def _clean(values: np.ndarray) -> None:
    """In place: NaN -> outside (a large negative in inside-positive terms); +-inf -> +-large."""
    bad = ~np.isfinite(values)
    if not bad.any():
        return
    nan = np.isnan(values)
    if nan.any():
        log.warning("extract_mesh: %d NaN field values treated as outside", int(nan.sum()))
    finite = values[~bad]
    big = float(max(1.0, np.abs(finite).max() * 10.0)) if finite.size else 1.0
    values[nan] = -big
    values[np.isposinf(values)] = big
    values[np.isneginf(values)] = -big


def grid_to_mesh(grid: SampledGrid, largest_component: bool = False) -> trimesh.Trimesh:
    """Marching cubes on the zero level set of an inside-positive grid; normals point outward.

    Returns an empty Trimesh (and logs a warning) where the grid has no zero crossing.
    """
    v = grid.values
    if not (v.min() < 0 < v.max()):
        log.warning(
            "extract_mesh: the field is %s everywhere in the bounds (no level-set crossing); empty mesh",
            "outside" if v.max() <= 0 else "inside",
        )
        return trimesh.Trimesh()
    from skimage.measure import marching_cubes

    # skimage's "ascent": values grow toward the object (inside-positive), so normals point outward.
    verts, faces, _, _ = marching_cubes(
        v, level=0.0, spacing=tuple(grid.spacing), gradient_direction="ascent"
    )
    mesh = trimesh.Trimesh(vertices=verts + grid.origin, faces=faces, process=True)
    if largest_component and len(mesh.faces):
        mesh = largest_connected_component(mesh)
    return mesh


def largest_connected_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The connected component (faces joined by shared edges) with the largest surface area."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    if labels.max(initial=0) == 0:
        return mesh
    area = np.bincount(labels, weights=mesh.area_faces)
    keep = labels == int(area.argmax())
    out = mesh.submesh([np.nonzero(keep)[0]], append=True)
    return out


def extract_mesh(
    sdf_fn: FieldFn,
    bounds: np.ndarray | torch.Tensor,
    resolution: int = 256,
    level: float = 0.0,
    chunk: int = 2**18,
    coarse_to_fine: bool = True,
    inside: Inside = "negative",
    largest_component: bool = False,
    device: torch.device | str = "cpu",
    coarse_resolution: int = 64,
) -> trimesh.Trimesh:
    """Triangle mesh (metres) of the level set `sdf_fn(x) == level` inside `bounds`.

    Args:
        sdf_fn: field, (N, 3) float32 tensor on `device` -> (N,) tensor (any device, any float).
        bounds: (2, 3) [min, max] corners of the grid, metres.
        resolution: grid points per axis (voxel size = extent / (resolution - 1) per axis).
        level: the iso-value: 0 for an SDF; the threshold (e.g. 0.5) for an occupancy field.
        chunk: points per call of `sdf_fn`.
        coarse_to_fine: query the full-resolution grid only near the surface; same mesh as a dense
            grid for an SDF (1-Lipschitz), and for an occupancy field wherever the surface crosses the
            coarse grid (a part thinner than ~2 coarse cells can be missed: use a dense grid then).
        inside: "negative" for an SDF (inside where field < level), "positive" for an occupancy
            field such as TRBST's (inside where field > level).
        largest_component: keep only the connected component with the largest area.
        device: device of the query points.
        coarse_resolution: grid points per axis of the coarse pass (about).

    Returns:
        A Trimesh with outward normals; empty (no faces, a warning logged) where the field does not
        cross `level` inside the bounds. NaN field values count as outside.
    """
    grid = sample_grid(
        sdf_fn, bounds, resolution, level, chunk, coarse_to_fine, inside, device, coarse_resolution
    )
    return grid_to_mesh(grid, largest_component=largest_component)


def extract_mesh_occupancy(
    occupancy_fn: FieldFn,
    bounds: np.ndarray | torch.Tensor,
    resolution: int = 256,
    threshold: float = 0.5,
    **kwargs,
) -> trimesh.Trimesh:
    """`extract_mesh` for an occupancy field in [0, 1] (inside high), surface at `threshold`."""
    return extract_mesh(occupancy_fn, bounds, resolution, level=threshold, inside="positive", **kwargs)


def padded_bounds(points: np.ndarray, padding: float) -> np.ndarray:
    """(2, 3) axis-aligned bounds of (N, 3) points, grown by `padding` metres on every side."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(p):
        raise ValueError("points: need at least one point to compute bounds")
    return np.stack([p.min(0) - padding, p.max(0) + padding])


__all__ = [
    "SampledGrid",
    "extract_mesh",
    "extract_mesh_occupancy",
    "grid_to_mesh",
    "largest_connected_component",
    "padded_bounds",
    "sample_grid",
]
