"""Mesh extraction: a field (SDF or occupancy) on a grid, then marching cubes on its level set.

A dense 256^3 grid is 16.7 M field queries. Coarse-to-fine sampling queries the full-resolution
grid only in cells near the surface, level by level: the field is first sampled on every `block`-th
grid point (a sub-grid of the fine grid, so those values are reused); a block is split into halves
(the corners of its sub-blocks queried) where its corners change sign or (SDF mode) where every
corner lies within L times the block's diagonal of the surface, L the bound on the gradient norm. A
block that fails both tests holds no surface if the SDF is L-Lipschitz (a surface point in it would be
within one diagonal of each corner), so its points take its corners' sign at a large magnitude, and
marching cubes produces the triangles of the dense grid. Occupancy fields have no distance to test:
blocks next to a sign change are split too, and a part thinner than about two coarse cells can be
missed.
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
        surface_box: (2, 3) int, a [min, max) index box outside which `values` has one sign (no
            surface); None: the whole grid.
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: np.ndarray
    n_queries: int
    refined: np.ndarray
    surface_box: np.ndarray | None = None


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
    """Fine-grid indices of the grid of one level: 0, block, 2 block, ..., and the last index."""
    edges = np.arange(0, resolution - 1, block)
    return np.append(edges, resolution - 1)


def _children(edges: np.ndarray, sub_edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per axis, for each block of `edges`: the index of its first sub-block in `sub_edges` and how
    many there are (a level's grid points are a subset of the next level's)."""
    parent = np.searchsorted(edges, sub_edges[:-1], side="right") - 1
    first = np.searchsorted(parent, np.arange(len(edges) - 1), side="left")
    count = np.bincount(parent, minlength=len(edges) - 1)
    return first, count


def _block_points(blocks: np.ndarray, edges: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat fine-grid indices of the points that (n, 3) blocks own, block by block, and how many each
    owns: e[b] <= i < e[b + 1] per axis, and the last index too for the last block (so every point has
    exactly one owner per level)."""
    lo = edges[blocks]
    hi = edges[blocks + 1] + (blocks == len(edges) - 2)
    size = int((hi - lo).max(initial=0))
    offsets = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = lo[:, None, :] + offsets[None]
    inside = (pts < hi[:, None, :]).all(-1)
    return np.ravel_multi_index(tuple(pts[inside].T), (resolution,) * 3), inside.sum(1)


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def sample_grid(
    sdf_fn: FieldFn,
    bounds: np.ndarray | torch.Tensor,
    resolution: int = 256,
    level: float = 0.0,
    chunk: int = 2**16,
    coarse_to_fine: bool = True,
    inside: Inside = "negative",
    device: torch.device | str = "cpu",
    coarse_resolution: int = 32,
    lipschitz: float = 1.5,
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
        coarse_resolution: points per axis of the coarsest level (about; the block size is an integer).
        lipschitz: the bound L on the SDF's gradient norm the block test assumes (SDF mode): a block
            is refined when all its corners are within L x its diagonal of the surface.

    NaN field values count as outside (with a warning: a NaN is no evidence of surface); +-inf
    become large finite values of the same sign.
    """
    if inside not in ("negative", "positive"):
        raise ValueError(f"inside: expected 'negative' (SDF) or 'positive' (occupancy), got {inside!r}")
    if resolution < 2:
        raise ValueError(f"resolution: need at least 2 grid points per axis, got {resolution}")
    if chunk < 1:
        raise ValueError(f"chunk: must be positive, got {chunk}")
    if not lipschitz >= 1.0:
        raise ValueError(f"lipschitz: an SDF's gradient bound is at least 1, got {lipschitz}")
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

    shape = (r, r, r)
    known = np.zeros(r**3, dtype=bool)  # exact field values (the rest: a filled sign)
    values = np.zeros(r**3, dtype=np.float32)

    def query(flat: np.ndarray) -> int:
        idx = np.unravel_index(flat, shape)
        fine, n = _query_indices(sdf_fn, idx, origin, spacing, chunk, device, level, inside)
        _clean(fine)
        values[flat] = fine
        known[flat] = True
        return n

    # The coarsest level: every block corner, and every point filled with its block's sign (correct
    # for the blocks found empty below; the points of the others are queried or filled later).
    edges = _block_edges(r, block)
    nb = len(edges) - 1
    n_queries = query(np.ravel_multi_index(np.ix_(edges, edges, edges), shape).ravel())
    big = float(max(1.0, np.abs(values[known]).max() * 10.0))
    blocks = np.stack(np.nonzero(np.ones((nb,) * 3, dtype=bool)), -1)
    first = True
    while True:
        # Blocks that may hold surface: a sign change among the 8 corners or (SDF) every corner within
        # L x the block's diagonal of the surface; the others are on one side, their points filled.
        corner_idx = edges[blocks[:, None, :] + _CORNERS[None]]  # (n, 8, 3)
        corners = values[np.ravel_multi_index(tuple(corner_idx.transpose(2, 0, 1)), shape)]
        cmin, cmax = corners.min(1), corners.max(1)
        hit = (cmin <= 0) & (cmax >= 0)
        if inside == "negative":
            hit |= np.abs(corners).max(1) < lipschitz * float(np.linalg.norm(spacing * block))
        else:  # occupancy has no distance to test: a block next to a crossing is refined too
            grid = np.zeros((nb,) * 3, dtype=bool)
            grid[tuple(blocks[hit].T)] = True
            grid = ndimage.binary_dilation(grid, structure=np.ones((3, 3, 3), dtype=bool))
            hit = grid[tuple(blocks.T)]
        sign = np.where(cmax > 0, big, -big).astype(np.float32)
        if first:
            # every sign change lies in the box of the refined coarse blocks
            surface_box = (
                np.stack([edges[blocks[hit].min(0)], edges[blocks[hit].max(0) + 1] + 1])
                if hit.any()
                else np.zeros((2, 3), dtype=int)
            )
            counts = np.diff(edges)
            counts[-1] += 1
            per_block = np.zeros((nb,) * 3, dtype=np.float32)
            per_block[tuple(blocks.T)] = sign
            for axis in range(3):
                per_block = np.repeat(per_block, counts, axis=axis)
            coarse = np.flatnonzero(known)
            per_block = per_block.reshape(-1)
            per_block[coarse] = values[coarse]
            values = per_block
            first = False
        else:
            owned, per_block = _block_points(blocks[~hit], edges, r)
            fill = np.repeat(sign[~hit], per_block)
            free = ~known[owned]
            values[owned[free]] = fill[free]
        # The next level: halve the blocks (or go to single cells) and query the new corners of the
        # sub-blocks of refined blocks.
        finer = block // 2 if block % 2 == 0 else 1
        sub_edges = _block_edges(r, finer)
        child_first, child_count = _children(edges, sub_edges)
        parents = blocks[hit]
        ratio = int(child_count.max())
        offsets = np.stack(np.meshgrid(*[np.arange(ratio)] * 3, indexing="ij"), -1).reshape(-1, 3)
        kids = child_first[parents][:, None, :] + offsets[None]
        valid = (offsets[None] < child_count[parents][:, None, :]).all(-1)
        blocks = kids[valid]
        corner_idx = sub_edges[blocks[:, None, :] + _CORNERS[None]]
        todo = np.zeros(r**3, dtype=bool)
        todo[np.ravel_multi_index(tuple(corner_idx.reshape(-1, 3).T), shape)] = True
        n_queries += query(np.flatnonzero(todo & ~known))
        if finer == 1:  # every corner of a refined cell is exact
            break
        block, edges, nb = finer, sub_edges, len(sub_edges) - 1
    values = values.reshape(shape)
    known = known.reshape(shape)
    return SampledGrid(values, origin, spacing, n_queries, known, surface_box)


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

    lo, hi = (np.zeros(3, dtype=int), np.array(v.shape)) if grid.surface_box is None else grid.surface_box
    v = v[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]  # the rest has no sign change
    # skimage's "ascent": values grow toward the object (inside-positive), so normals point outward.
    verts, faces, _, _ = marching_cubes(
        v, level=0.0, spacing=tuple(grid.spacing), gradient_direction="ascent"
    )
    origin = grid.origin + lo * grid.spacing
    mesh = trimesh.Trimesh(vertices=verts + origin, faces=faces, process=True)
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
    chunk: int = 2**16,
    coarse_to_fine: bool = True,
    inside: Inside = "negative",
    largest_component: bool = False,
    device: torch.device | str = "cpu",
    coarse_resolution: int = 32,
    lipschitz: float = 1.5,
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
        coarse_resolution: grid points per axis of the coarsest level (about).
        lipschitz: the gradient bound of the SDF the coarse-to-fine test assumes (`sample_grid`).

    Returns:
        A Trimesh with outward normals; empty (no faces, a warning logged) where the field does not
        cross `level` inside the bounds. NaN field values count as outside.
    """
    grid = sample_grid(
        sdf_fn, bounds, resolution, level, chunk, coarse_to_fine, inside, device, coarse_resolution, lipschitz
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
