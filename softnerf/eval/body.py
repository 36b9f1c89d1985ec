"""The body's own coordinate, from a surface point cloud alone: a backbone, an arclength per point, a tip.

Real data has no simulator backbone, so the tip error and the errors along the arclength
(`softnerf.eval.metrics`) use this, which needs only surface samples of one mesh and the dataset's
convention that the robot's base sits at the world origin with its rest axis along +X (docs/data.md,
"World frame"). Definitions also in docs/results/metrics.md.

Algorithm (`fit_body`), on n area-weighted surface samples:

1. **Base and surface geodesic.** A k-nearest-neighbour graph of the samples (k = 10; edges longer than
   twice the median 10th-neighbour distance dropped, so that only touching surface is joined). The
   *base* is the patch of samples within `base_band` (2 mm) of the base plane ((p - base) . axis <=
   2 mm) that the graph joins, inside that band, to the band's sample nearest the base point (so a body
   part that comes back near the base plane elsewhere is not base). Dijkstra from the base gives each
   sample its distance over the surface; samples it does not reach (a floater of a prediction) are not
   part of the body.
2. **Slabs.** Given a position `lam` of every body sample along the body (first the surface geodesic),
   the body is cut into slabs 2.5 mm wide in `lam`; the slabs' centroids, after the base patch's
   centroid, are the backbone. A slab that is a whole ring of the tube has its centroid on the axis even
   when it is cut a little obliquely; slabs within one body radius of either end are cut by the end face
   and are left out.
3. **Tip.** The backbone is continued past its last kept slab by a quadratic in arclength fitted to its
   last `fit_length` (5 cm, at least 4 end radii), and stops where the samples of the end piece stop:
   at the largest arclength of their nearest points on that continuation. The tip is that end point:
   for a tube with a flat end, its end face's centre; with a rounded end, its pole.
4. **Refinement** (`iterations`, 2): the backbone is smoothed (a Gaussian of one median body radius of
   arclength, at least 4 mm; ends kept by point reflection), extended straight at both ends, every body
   sample is projected onto its nearest point, and steps 2-3 are run again with that arclength as
   `lam` (a principal curve). The surface geodesic alone is skewed by bends (the inner side is shorter
   than the outer by about 2 r theta) and by the necks' grooves; the projected arclength is not.
5. **Arclength of a sample** (`arclength`): the final backbone is smoothed over 2 mm (its ends kept);
   a sample's arclength is that of its nearest point on it (base 0, tip `length`). Its **body
   coordinate** (`coordinate`) is that over `length`, in [0, 1].

Accuracy on analytic tubes (tests/test_eval.py) and on our trunk's meshes, 50k samples: the tip within
about 0.5 mm of the true centreline end (1 mm for a 13 mm thick tube bent by 120 degrees), varying by
0.2-0.4 mm from one sampling to another; the body coordinate within about 0.005 of the normalised
arclength on average. Costs about 1 s per 50k samples on one CPU core.

Limits: body parts closer to each other than about twice the sample spacing (about 1 mm at 50k samples
on our trunk), i.e. touching, are joined by the graph, so a trunk curled until it touches itself is not
measured right. Curls short of that are, even a tip pointing back past the base plane (240 degrees of
bend): nothing here uses the Euclidean distance from the base. A body that is not a tube (a prediction
that is one blob, or one with a side lobe) gets a backbone through the middle of its slabs, a tip where
its farthest slabs end; its errors are large, as they should be, but not "the tip" of anything.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from softnerf.utils import keep_denormals

BASE_POINT = (0.0, 0.0, 0.0)  # the robot's base: the world origin (docs/data.md)
REST_AXIS = (1.0, 0.0, 0.0)  # the robot's rest axis: +X
BASE_BAND_M = 0.002
ITERATIONS = 2
NEIGHBOURS = 10
STEP_M = 0.0005  # resampling step of the backbone for projections
SMOOTH_M = 0.004
FINAL_SMOOTH_M = 0.002
BIN_M = 0.0025
FIT_M = 0.05
EXTEND_M = 0.05


@dataclass(frozen=True)
class Body:
    """The backbone, tip and body coordinate of a surface point cloud (metres); see the module docstring.

    Attributes:
        backbone: (K, 3) polyline from the base patch's centroid to the tip.
        backbone_arclength: (K,) cumulative arclength along `backbone`, from 0.
        tip: (3,) the tip point (the backbone's last point).
        arclength: (n,) arclength along the backbone of each input sample's nearest point on it.
        coordinate: (n,) `arclength / length`, in [0, 1].
        connected: (n,) whether the sample is reached from the base over the surface graph.
        geodesic: (n,) graph distance over the surface from the base (inf where not reached).
    """

    backbone: np.ndarray
    backbone_arclength: np.ndarray
    tip: np.ndarray
    arclength: np.ndarray
    coordinate: np.ndarray
    connected: np.ndarray
    geodesic: np.ndarray

    @property
    def length(self) -> float:
        """Arclength of the backbone, base to tip (metres)."""
        return float(self.backbone_arclength[-1])


def _graph(points: np.ndarray, neighbours: int) -> csr_matrix:
    """k-NN graph of the points (stored one way, read undirected); edges longer than twice the median
    k-th neighbour distance are dropped (only touching surface is joined)."""
    n = len(points)
    k = min(neighbours, n - 1)
    with keep_denormals():
        d, idx = cKDTree(points).query(points, k=k + 1)
    d, idx = d[:, 1:], idx[:, 1:]
    keep = d <= 2.0 * float(np.median(d[:, -1]))
    rows = np.repeat(np.arange(n), k)[keep.ravel()]
    graph = coo_matrix((np.maximum(d[keep], 1e-12), (rows, idx[keep])), shape=(n, n)).tocsr()
    return graph  # dijkstra(directed=False) reads it both ways


def base_points(
    points: np.ndarray,
    graph: csr_matrix,
    base: np.ndarray | tuple[float, float, float] = BASE_POINT,
    axis: np.ndarray | tuple[float, float, float] = REST_AXIS,
    base_band: float = BASE_BAND_M,
) -> np.ndarray:
    """Indices of the base: the samples within `base_band` of the base plane that the graph joins, inside
    that band, to the band's sample nearest the base point; the sample nearest the plane if none is in it."""
    a = np.asarray(axis, dtype=np.float64)
    rel = points - np.asarray(base, dtype=np.float64)
    along = rel @ (a / np.linalg.norm(a))
    band = np.flatnonzero(along <= base_band)
    if band.size == 0:
        return np.array([int(np.argmin(along))])
    _, label = connected_components(graph[band][:, band], directed=False)
    seed = int(np.argmin(np.linalg.norm(rel[band], axis=1)))
    return band[label == label[seed]]


def resample_polyline(line: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """(points (m, 3), their arclengths (m,)): the polyline resampled at about `step` spacing."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s = np.linspace(0.0, cum[-1], max(2, int(np.ceil(cum[-1] / step)) + 1))
    return np.stack([np.interp(s, cum, line[:, j]) for j in range(3)], -1), s


def project_onto_polyline(points: np.ndarray, line: np.ndarray, step: float = STEP_M) -> np.ndarray:
    """(n,) arclength along the polyline `line` (K, 3) of each point's nearest point on it (to within
    `step` / 2: the nearest of its points resampled every `step`)."""
    p = np.asarray(points, dtype=np.float64)
    if len(line) < 2:
        return np.zeros(len(p))
    dense, s = resample_polyline(line, step)
    with keep_denormals():
        _, i = cKDTree(dense).query(p)
    return s[i]


def smooth_polyline(line: np.ndarray, sigma: float, step: float = STEP_M) -> np.ndarray:
    """The polyline resampled every `step` and smoothed by a Gaussian of `sigma` metres of arclength.
    The ends are padded by point reflection (2 x_end - x), so they stay in place and keep their tangent."""
    if len(line) < 3 or sigma <= 0:
        return line
    dense, _ = resample_polyline(line, step)
    pad = min(len(dense) - 1, int(np.ceil(4 * sigma / step)))
    head = 2 * dense[0] - dense[pad:0:-1]
    tail = 2 * dense[-1] - dense[-2 : -pad - 2 : -1]
    out = gaussian_filter1d(np.vstack([head, dense, tail]), sigma / step, axis=0, mode="nearest")
    return out[pad : pad + len(dense)]


def _end_direction(line: np.ndarray, length: float) -> np.ndarray:
    """Unit vector from the polyline's point `length` (arclength) before its end to its end."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    back = np.array([np.interp(arc[-1] - length, arc, line[:, j]) for j in range(3)])
    d = line[-1] - back
    n = float(np.linalg.norm(d))
    return d / n if n > 0 else np.zeros(3)


def extend_polyline(line: np.ndarray, length: float, tangent: float = SMOOTH_M) -> np.ndarray:
    """The polyline with straight pieces of `length` added at both ends, along its directions over the
    last `tangent` metres (so that points past an end project onto the extension, not onto the end)."""
    if len(line) < 2:
        return line
    head = line[0] + length * _end_direction(line[::-1], tangent)
    tail = line[-1] + length * _end_direction(line, tangent)
    return np.vstack([head, line, tail])


def _slabs(points: np.ndarray, lam: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroids (K, 3), mean distance of their points to them (K,), upper edges (K,)) of the non-empty
    slabs [lo + k width, lo + (k + 1) width) of `lam`, in order."""
    lo = float(lam.min())
    b = ((lam - lo) / width).astype(int)
    n = int(b.max()) + 1
    counts = np.bincount(b, minlength=n)
    sums = np.stack([np.bincount(b, weights=points[:, j], minlength=n) for j in range(3)], -1)
    full = counts > 0
    centroids = sums[full] / counts[full, None]
    dist = np.linalg.norm(points - (sums / np.maximum(counts, 1)[:, None])[b], axis=1)
    radius = np.bincount(b, weights=dist, minlength=n)[full] / counts[full]
    return centroids, radius, lo + (np.flatnonzero(full) + 1) * width


def _extrapolate(line: np.ndarray, fit_length: float, length: float, step: float = STEP_M) -> np.ndarray:
    """(m, 3) points continuing `line` past its end for `length` metres, every `step`: a quadratic in
    arclength fitted to its last `fit_length` (a line when that holds fewer than 4 points)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    use = arc >= arc[-1] - fit_length
    use[-2:] = True
    s = arc[use] - arc[-1]
    t = np.arange(1, int(np.ceil(length / step)) + 1) * step
    coef = [np.polyfit(s, line[use, j], 2 if use.sum() >= 4 else 1) for j in range(3)]
    shift = np.array([np.polyval(c, 0.0) for c in coef]) - line[-1]  # start at the end point
    return np.stack([np.polyval(c, t) for c in coef], -1) - shift


def _backbone(
    body: np.ndarray, lam: np.ndarray, start: np.ndarray, width: float, fit_length: float, radius: float
) -> np.ndarray:
    """The backbone (K, 3), from `start` (the base points' centroid) to the tip, from the body's samples
    and their positions `lam` along the body (module docstring, steps 2-3)."""
    lo, end = float(lam.min()), float(lam.max())
    centroids, radii, upper = _slabs(body, lam, width)
    near = (upper > end - 4 * radius) & (upper <= end - 2 * radius)
    r_end = float(radii[near].mean()) if near.any() else radius
    # Slabs cut by an end (the base face, the tip's end) are not rings: their centroids are off the axis.
    keep = (upper <= end - r_end) & (upper - width >= lo + radius)
    if keep.sum() < 2:
        return np.vstack([start, centroids])
    line = np.vstack([start, centroids[keep]])
    cut = float(upper[keep][-1])
    ahead = _extrapolate(line, max(fit_length, 4 * r_end), end - cut + 2 * r_end + width)
    curve = np.vstack([line[-1:], ahead])
    t = project_onto_polyline(body[lam >= cut - width], curve)
    dense, s = resample_polyline(curve, STEP_M)
    stop = int(np.searchsorted(s, float(t.max())))
    return np.vstack([line, dense[1 : stop + 1]])


def fit_body(
    points: np.ndarray,
    base: np.ndarray | tuple[float, float, float] = BASE_POINT,
    axis: np.ndarray | tuple[float, float, float] = REST_AXIS,
    base_band: float = BASE_BAND_M,
    iterations: int = ITERATIONS,
    bin_width: float = BIN_M,
    smooth: float = SMOOTH_M,
    fit_length: float = FIT_M,
) -> Body:
    """Backbone, body coordinate and tip of a surface point cloud (see the module docstring).

    Args:
        points: (n, 3) surface samples in metres (area-weighted, e.g. `metrics.sample_surface`), n >= 2.
        base: the robot's base point; axis: its rest axis (the base plane is normal to it).
        base_band: samples within this distance of the base plane can be the base (metres).
        iterations: principal-curve refinements of the backbone.
        bin_width: width of the slabs along the body whose centroids make the backbone (metres).
        smooth: the least Gaussian smoothing of the guide curve (metres of arclength); the body's median
            radius when that is larger.
        fit_length: the backbone's last stretch that is extrapolated to the tip (metres; at least four
            end radii).

    Raises:
        ValueError: fewer than 2 points, or non-finite points.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
        raise ValueError(f"points: expected (n >= 2, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points: must be finite")
    graph = _graph(p, NEIGHBOURS)
    sources = base_points(p, graph, base, axis, base_band)
    geodesic = dijkstra(graph, directed=False, indices=sources, min_only=True)
    start = p[sources].mean(axis=0)
    connected = np.isfinite(geodesic)
    body = p[connected]
    lam = geodesic[connected]
    if len(body) < 2 or not float(lam.max()) > 0:
        line = start[None]
        return Body(line, np.zeros(1), start.copy(), np.zeros(len(p)), np.zeros(len(p)), connected, geodesic)
    _, radii, _ = _slabs(body, lam, bin_width)
    radius = float(np.median(radii))
    sigma = max(smooth, radius)
    line = _backbone(body, lam, start, bin_width, fit_length, radius)
    for _ in range(iterations):
        if len(line) < 2:
            break
        guide = extend_polyline(smooth_polyline(line, sigma), EXTEND_M, tangent=sigma)
        line = _backbone(body, project_onto_polyline(body, guide), start, bin_width, fit_length, radius)
    line = smooth_polyline(line, FINAL_SMOOTH_M)  # the centroids' jitter out; both ends stay
    tip = line[-1].copy()
    arc_line = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    arclength = project_onto_polyline(p, line)
    total = float(arc_line[-1])
    coordinate = np.clip(arclength / total, 0.0, 1.0) if total > 0 else np.zeros(len(p))
    return Body(line, arc_line, tip, arclength, coordinate, connected, geodesic)


__all__ = ["BASE_POINT", "REST_AXIS", "Body", "base_points", "fit_body", "project_onto_polyline"]
