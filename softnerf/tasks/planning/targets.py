"""Targets of the planner: a centreline (K, 3), metres, base to tip, from an array, a file or a mesh
(by slicing it), checked and resampled; and how far one centreline lies from another."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from trimesh.intersections import mesh_plane

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")
# The march's direction turns by at most this per step: a trunk bends by a few degrees per millimetre,
# whereas the direction from cuts through a tip cap can swing round and walk back down the body
_MAX_TURN_COS = float(np.cos(np.radians(20.0)))


def check_centerline(
    points: Any, scene_box: np.ndarray | None = None, source: str = "centerline"
) -> np.ndarray:
    """Validate a target centreline: (K, 3), K >= 2, finite, metres, inside `scene_box` (2, 3) if given.

    Raises:
        ValueError: the message names `source` and what is wrong (shape, NaN, a point outside the box).
    """
    try:
        p = np.array(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: not an array of numbers") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{source}: expected a (K, 3) array of points (metres), got shape {p.shape}")
    if p.shape[0] < 2:
        raise ValueError(f"{source}: need at least 2 points along the centreline, got {p.shape[0]}")
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{source}: point {i} (of {len(p)}) holds NaN or inf: {p[i].tolist()}")
    if np.linalg.norm(np.diff(p, axis=0), axis=1).sum() <= 0:
        raise ValueError(f"{source}: all points coincide; a centreline needs a length")
    if scene_box is not None:
        box = np.asarray(scene_box, dtype=np.float64)
        tol = 1e-3
        out = np.flatnonzero(((p < box[0] - tol) | (p > box[1] + tol)).any(axis=1))
        if out.size:
            i = int(out[0])
            raise ValueError(
                f"{source}: point {i} at {np.round(p[i], 4).tolist()} m lies outside the workspace "
                f"(the model's scene box {np.round(box, 4).tolist()}); {out.size} of {len(p)} points are "
                "outside (units must be metres, robot base at the origin)"
            )
    return p


def resample_centerline(points: np.ndarray, n: int) -> np.ndarray:
    """n points evenly spaced by arclength along the polyline, both ends included."""
    p = np.asarray(points, dtype=np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, p[:, k]) for k in range(3)], axis=1)


def centerline_from_mesh(
    mesh: Any,
    step: float = 0.001,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0),
    source: str = "mesh",
    max_eccentricity: float = 0.15,
    lookback: float = 0.006,
) -> np.ndarray:
    """The centreline of a trunk-like surface by slicing it, base to tip.

    From `start` (the base face centre; docs/design.md puts the base at the origin, the rest axis along +X)
    step `step` metres along the current direction and cut the mesh with the plane normal to it. A cut
    through walls nearly parallel to the axis that is round (the spread of its points' distances from
    their centroid, and the mean |cos| between the cut faces' normals and the plane's normal, both below
    `max_eccentricity`: a cut through a disc, not through a neck's steep V-shaped walls, which a slightly
    tilted plane cuts lopsidedly) gives a centreline point: its centroid; the direction is then taken
    from the accepted point `lookback` metres back. When a cut misses, the tip is the centre of
    the flat face farthest ahead (`_tip_centre`).

    Raises:
        ValueError: the mesh is empty or no cut near `start` meets it.
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{source}: not a triangle mesh with faces")
    t = np.asarray(direction, dtype=np.float64)
    t = t / np.linalg.norm(t)
    p = np.asarray(start, dtype=np.float64)
    first = _section(mesh, p + 0.5e-3 * t, t, radius=None)
    if first is None:
        raise ValueError(
            f"{source}: no cross-section just past {list(start)} along {list(direction)}: the mesh does not "
            "start at the robot base (world frame: metres, base at the origin, rest axis along +X)"
        )
    c0, r, _ = first
    good = [c0 - 0.5e-3 * t]  # the base face centre, then the centroids of round cuts
    trail = list(good)  # the centroids of all cuts
    origin = good[0]
    extent = float(np.max(np.ptp(mesh.vertices, axis=0)))
    for _ in range(int(3 * extent / step) + 10):
        found = _section(mesh, origin + step * t, t, radius=r)
        if found is None:
            break
        c, r_new, ecc = found
        if (c - origin) @ t <= 0.0:  # the cut's centroid lies behind: past the tip, cutting its cap
            break
        origin = c  # a lopsided cut's centroid still lies inside the body: march on from it
        trail.append(c)
        if ecc <= max_eccentricity:
            good.append(c)
            r = r_new
        # the direction from the round cuts, or from all cuts' centroids while none was round lately
        recent = [q for q in good if np.linalg.norm(c - q) <= 2 * lookback]
        path = good if len(recent) >= 2 else trail
        back = next((q for q in reversed(path[:-1]) if np.linalg.norm(path[-1] - q) >= lookback), path[0])
        if np.linalg.norm(path[-1] - back) > 0.5 * step:
            turned = (path[-1] - back) / np.linalg.norm(path[-1] - back)
            if turned @ t >= _MAX_TURN_COS:  # a sharper turn is a lopsided cut, not the body
                t = turned
    # the tip lies ahead of the round cuts' own end: the marching direction may have turned in the
    # lopsided cuts through the tip cap (it pointed 60 degrees sideways on a model's mesh)
    back = next((q for q in reversed(good[:-1]) if np.linalg.norm(good[-1] - q) >= lookback), good[0])
    if np.linalg.norm(good[-1] - back) > 0.5 * step:
        t = (good[-1] - back) / np.linalg.norm(good[-1] - back)
    tip = _tip_centre(mesh, good[-1], t, r)
    if tip is not None and np.linalg.norm(tip - good[-1]) > 1e-6:
        good.append(tip)
    return np.asarray(good)


def _tip_centre(mesh: Any, last: np.ndarray, t: np.ndarray, r: float) -> np.ndarray | None:
    """Centre of the tip face: the area-weighted centroid of the faces around the farthest face ahead of
    `last` (along t) that faces forward, and that share its normal (a flat end cap). Only faces near
    the axis count (within 2 r + 2 mm of the line from `last` along t): the body's side farther back can
    face forward too where it bends."""
    centres = np.asarray(mesh.triangles_center)
    normals = np.asarray(mesh.face_normals)
    rel = centres - last
    ahead = rel @ t
    lateral = np.linalg.norm(rel - ahead[:, None] * t, axis=1)
    near = (lateral < 2.0 * r + 0.002) & (np.linalg.norm(rel, axis=1) < max(0.05, 10 * r))
    cand = (normals @ t > 0.5) & (ahead > 0) & near
    if not cand.any():
        return None
    f = int(np.argmax(np.where(cand, ahead, -np.inf)))
    cap = cand & (normals @ normals[f] > 0.9) & (np.linalg.norm(centres - centres[f], axis=1) < 2.5 * r)
    area = np.asarray(mesh.area_faces)[cap]
    return (centres[cap] * area[:, None]).sum(axis=0) / area.sum()


def _section(mesh: Any, origin: np.ndarray, normal: np.ndarray, radius: float | None):
    """(centroid, mean radius, eccentricity) of the cut of `mesh` by a plane, near `origin`; None if the
    plane misses. Centroid: length-weighted mean of the cut's segment midpoints."""
    segments, faces = mesh_plane(mesh, normal, origin, return_faces=True)
    segments = np.asarray(segments)
    if segments.size == 0:
        return None
    mid = segments.mean(axis=1)
    keep_r = 0.03 if radius is None else 3.0 * radius + 0.005
    keep = np.linalg.norm(mid - origin, axis=1) < keep_r
    if not keep.any():
        return None
    length = np.linalg.norm(segments[keep, 1] - segments[keep, 0], axis=1)
    if length.sum() <= 0:
        return None
    wsum = length.sum()
    c = (mid[keep] * length[:, None]).sum(axis=0) / wsum
    dist = np.linalg.norm(mid[keep] - c, axis=1)
    r = float((dist * length).sum() / wsum)
    ecc = float(np.sqrt((((dist - r) ** 2) * length).sum() / wsum) / max(r, 1e-9))
    # how steeply the cut surface faces along the axis (0: a wall parallel to it, 1: a face across it)
    tilt = float((np.abs(mesh.face_normals[np.asarray(faces)[keep]] @ normal) * length).sum() / wsum)
    return c, max(r, 1e-4), max(ecc, tilt)


def load_centerline(path: str | Path) -> np.ndarray:
    """A target centreline from a file: .npy (K, 3), .csv (K rows of x, y, z, an optional header line),
    or a mesh (.ply, .obj, .stl, .off, .glb) whose centreline is taken by `centerline_from_mesh`.
    Metres, world frame. Not validated here: see `check_centerline`.

    Raises:
        FileNotFoundError: no such file. ValueError: the file cannot be read as one of those.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: target centreline file not found")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: cannot be read as a .npy array ({exc})") from None
    if suffix in (".csv", ".txt"):
        for skip in (0, 1):
            try:
                return np.loadtxt(path, delimiter=",", skiprows=skip, ndmin=2)
            except ValueError:
                continue
        raise ValueError(f"{path}: expected rows of 'x,y,z' numbers (metres), optionally one header line")
    if suffix in MESH_SUFFIXES:
        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many kinds
            raise ValueError(f"{path}: cannot be read as a mesh ({exc})") from None
        return centerline_from_mesh(mesh, source=str(path))
    raise ValueError(
        f"{path}: unknown target file type {suffix!r}; "
        f"expected .npy, .csv or a mesh ({', '.join(MESH_SUFFIXES)})"
    )


def polyline_distances(query: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance (Q,) from each query point to the nearest point of a polyline (its segments)."""
    q = np.asarray(query, dtype=np.float64)[:, None, :]
    a, b = polyline[:-1][None], polyline[1:][None]
    ab = b - a
    t = np.clip(((q - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(q - closest, axis=-1).min(axis=1)


def centerline_errors(achieved: np.ndarray, target: np.ndarray, n: int = 100) -> dict[str, float]:
    """How far an achieved centreline is from the target, in mm.

    mean/max_centerline_error_mm: over n points evenly spaced along the target, the distance to the
    nearest point of the achieved polyline; tip_error_mm: distance between the two last points (the tip
    face centres)."""
    achieved = np.asarray(achieved, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    d = polyline_distances(resample_centerline(target, n), achieved)
    return {
        "mean_centerline_error_mm": 1e3 * float(d.mean()),
        "max_centerline_error_mm": 1e3 * float(d.max()),
        "tip_error_mm": 1e3 * float(np.linalg.norm(achieved[-1] - target[-1])),
    }
