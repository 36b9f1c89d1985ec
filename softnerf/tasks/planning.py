"""3D-aware motion planning (shape servoing) on a self-model (Sec. III-D of the paper).

Given a target shape as points along its centreline, find the cable lengths whose predicted body holds
those points. No kinematic model and no task-specific training: only `model.sdf(points, cables)`.

The score of a cable-length set c, over the K target points p_1..p_K (metres; p_K is the tip):

    score(c) = 1/K [ sum_{i<K} phi(sdf_c(p_i))  +  w |sdf_c(p_K)|  +  w sum_j max(-sdf_c(q_j), 0) ]
    phi(s) = s (s <= 0),  w s (s > 0),  w = outside_weight = 10

The body points should be inside; the tip point, the centre of the tip face, on the surface; the J
points q_j past the tip (along the last centreline direction, at tip_clearance * j / J) outside. Without
the last two terms the score pays a plan whose body runs past the tip (a longer or less compressed
trunk, or one that bends away just after it), since the tip point then lies deeper inside. On an
analytic stand-in model (tests/test_tasks.py): in early runs without either term (4 targets, one
elite) the plans ran 1-16 mm past the tip; on 12 random targets with the tip term alone 3 ended 8-18 mm
off; with both, all 12 under 0.1 mm (0.2 mm without the gradient refinement).

Why not the paper's plain sum of SDF? At a good plan every point is inside the body, and then the score
*is* the sum of SDF (divided by K). But with the plain sum a plan may leave some points outside (each
costing its distance) to push others deeper (each gaining as much): for an imperfect model, or an
unreachable target, that trade is allowed. w = 10 makes a point outside ten times as costly as a point
equally deep inside, so plans first contain every point, then centre the body on them. Why not
sum max(sdf, 0) (zero once every point is inside)? Because the trunk is 10-26 mm thick: every shape that
merely contains the centreline scores 0, which leaves millimetres of play and no gradient. The inside
part is what pins the plan: a tube's SDF over a cross-section is lowest on its axis, and it rises
linearly with the offset, so the plain sum is smallest when the predicted axis runs through the points.

The search (the paper's, batched: one `model.sdf(points, (samples, C))` call per round):
  round 0: `samples` cable-length sets drawn uniformly within the model's range;
  round k: `samples` Gaussian perturbations of the best `elites` sets so far (the paper keeps the single
           best; a few elites keep the search out of the first basin it finds: on the stand-in, 3 of 12
           targets ended 10-18 mm off with 1 elite, none with 8), with the standard deviation
           sigma_k = init_sigma * sigma_decay^(k-1) of each cable's range, clipped to the range; the
           elites themselves stay in;
  stop at `rounds`, when sigma_k < min_sigma, when the best score is below `threshold` (metres; none by
  default, since the score of a perfect plan, minus the mean depth of the centreline, depends on the
  robot's radii), or after `time_budget` seconds.
Then a gradient refinement: Adam on the cable lengths (normalised to [0, 1] over the range, clamped
after each step), cosine-decayed learning rate, keeping the best iterate.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")
INSIDE_TOLERANCE = 0.5e-3  # m: a plan holds the target when no point is farther outside than this


class SDFModel(Protocol):
    """What the planner needs of a self-model (the `SelfModel` plug-in API)."""

    @property
    def cable_length_range(self) -> np.ndarray: ...

    @property
    def num_cables(self) -> int: ...

    def sdf(self, points: Any, cable_lengths: Any) -> Any: ...


@dataclass
class PlanConfig:
    """Settings of the sampling search and the gradient refinement.

    Attributes:
        points: target points, evenly spaced by arclength along the centreline (ends included).
        samples: cable-length sets per round (the paper: 1,000).
        rounds: most rounds of sampling (round 0 is the uniform one).
        init_sigma: perturbation standard deviation of round 1, a fraction of each cable's range.
        sigma_decay: sigma is multiplied by this after every round.
        min_sigma: sampling stops once sigma falls below this fraction of the range.
        threshold: sampling stops once the best score (metres, see the module docstring) is below it.
        outside_weight: w of the score, the cost of a point outside the body relative to one inside.
        tip_clearance: the points beyond the tip, which should be outside the body, reach this far (m).
        tip_points: how many points beyond the tip (0: none, the paper's score).
        inside_floor: body points deeper inside than this (m) gain nothing more (None: no floor).
        elites: rounds >= 1 perturb each of the best `elites` sets found so far (samples / elites
            perturbations each); 1 is the paper's "keep the best, perturb it". A few elites keep the
            search from settling in the first basin it finds.
        refine_steps: Adam steps of the gradient refinement (0: none).
        refine_lr: Adam learning rate, in units of each cable's range (cosine-decayed to 1 %).
        time_budget: seconds for the sampling rounds (None: no limit).
        seed: seeds the random sets.
    """

    points: int = 32
    samples: int = 1000
    rounds: int = 15
    init_sigma: float = 0.15
    sigma_decay: float = 0.6
    min_sigma: float = 1e-3
    threshold: float | None = None
    outside_weight: float = 10.0
    tip_clearance: float = 0.002
    tip_points: int = 2
    inside_floor: float | None = None
    elites: int = 8
    refine_steps: int = 100
    refine_lr: float = 0.02
    time_budget: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.points < 2:
            raise ValueError(f"PlanConfig.points: need at least 2 target points, got {self.points}")
        if self.samples < 1 or self.rounds < 1:
            raise ValueError(f"PlanConfig.samples, rounds: must be >= 1, got {self.samples}, {self.rounds}")
        if not 1 <= self.elites <= self.samples:
            raise ValueError(f"PlanConfig.elites: must be in [1, samples], got {self.elites}")
        if not 0 < self.sigma_decay <= 1 or self.init_sigma <= 0 or self.min_sigma < 0:
            raise ValueError("PlanConfig: need init_sigma > 0, 0 < sigma_decay <= 1, min_sigma >= 0")
        if self.outside_weight < 1:
            raise ValueError(f"PlanConfig.outside_weight: must be >= 1, got {self.outside_weight}")
        if self.tip_points < 0 or self.tip_clearance <= 0:
            raise ValueError("PlanConfig: need tip_points >= 0 and tip_clearance > 0")
        if self.refine_steps < 0 or self.refine_lr <= 0:
            raise ValueError("PlanConfig: need refine_steps >= 0 and refine_lr > 0")


@dataclass
class PlanResult:
    """The outcome of `plan`.

    Attributes:
        cable_lengths: (C,) the plan (metres): the best of sampling and refinement.
        score: its score (metres, see the module docstring; lower is better).
        sdf_sum: the paper's objective at the plan: the plain sum of predicted SDF at the points (metres).
        max_sdf: the largest predicted SDF at a point; above INSIDE_TOLERANCE (0.5 mm) that point lies
            outside the predicted body (an unreachable target, or a plan that failed).
        sampling: the result of the sampling search alone: cable_lengths, score, sdf_sum, max_sdf,
            rounds, seconds.
        refined: the same after the gradient refinement (empty without one).
        history: one record per sampling round and refinement step: stage, step, score, sigma.
        snapshots: (label, cable_lengths) for a Fig. 6-like picture: start (best random set), an
            intermediate round, the sampling result, the final plan.
        points: (K, 3) the target points used.
        seconds: wall time of the whole plan.
        evaluations: number of (point set, cable set) SDF evaluations, i.e. cable sets scored.
    """

    cable_lengths: np.ndarray
    score: float
    sdf_sum: float
    max_sdf: float
    sampling: dict[str, Any]
    refined: dict[str, Any]
    history: list[dict[str, Any]]
    snapshots: list[tuple[str, np.ndarray]]
    points: np.ndarray
    seconds: float
    evaluations: int

    @property
    def inside(self) -> bool:
        """Every target point lies inside the predicted body, or within INSIDE_TOLERANCE of its surface
        (the tip point lies on it)."""
        return self.max_sdf <= INSIDE_TOLERANCE

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary (lists of floats)."""
        return {
            "cable_lengths": [float(v) for v in self.cable_lengths],
            "score": self.score,
            "sdf_sum": self.sdf_sum,
            "max_sdf": self.max_sdf,
            "all_points_inside": self.inside,
            "seconds": self.seconds,
            "evaluations": self.evaluations,
            "sampling": _json_ready(self.sampling),
            "refined": _json_ready(self.refined),
            "history": _json_ready(self.history),
            "snapshots": [{"label": k, "cable_lengths": [float(v) for v in c]} for k, c in self.snapshots],
            "points": self.points.tolist(),
        }


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


# ----------------------------------------------------------------------------------------- targets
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

    From `start` (the base face centre; DESIGN.md puts the base at the origin, the rest axis along +X)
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
    import trimesh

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
            t = (path[-1] - back) / np.linalg.norm(path[-1] - back)
    tip = _tip_centre(mesh, good[-1], t, r)
    if tip is not None and np.linalg.norm(tip - good[-1]) > 1e-6:
        good.append(tip)
    return np.asarray(good)


def _tip_centre(mesh: Any, last: np.ndarray, t: np.ndarray, r: float) -> np.ndarray | None:
    """Centre of the tip face: the area-weighted centroid of the faces around the farthest face ahead of
    `last` (along t) that faces forward, and that share its normal (a flat end cap)."""
    centres = np.asarray(mesh.triangles_center)
    normals = np.asarray(mesh.face_normals)
    ahead = (centres - last) @ t
    cand = (normals @ t > 0.5) & (ahead > 0) & (np.linalg.norm(centres - last, axis=1) < max(0.05, 10 * r))
    if not cand.any():
        return None
    f = int(np.argmax(np.where(cand, ahead, -np.inf)))
    cap = cand & (normals @ normals[f] > 0.9) & (np.linalg.norm(centres - centres[f], axis=1) < 2.5 * r)
    area = np.asarray(mesh.area_faces)[cap]
    return (centres[cap] * area[:, None]).sum(axis=0) / area.sum()


def _section(mesh: Any, origin: np.ndarray, normal: np.ndarray, radius: float | None):
    """(centroid, mean radius, eccentricity) of the cut of `mesh` by a plane, near `origin`; None if the
    plane misses. Centroid: length-weighted mean of the cut's segment midpoints."""
    from trimesh.intersections import mesh_plane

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
        import trimesh

        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many kinds
            raise ValueError(f"{path}: cannot be read as a mesh ({exc})") from None
        return centerline_from_mesh(mesh, source=str(path))
    raise ValueError(
        f"{path}: unknown target file type {suffix!r}; "
        f"expected .npy, .csv or a mesh ({', '.join(MESH_SUFFIXES)})"
    )


# ----------------------------------------------------------------------------------------- the score
def plan_score(
    sdf: Any, outside_weight: float = 10.0, beyond: int = 0, inside_floor: float | None = None
) -> Any:
    """Score per cable set (metres, module docstring) from SDF values (..., K + beyond): the K target
    points, then `beyond` points past the tip. Works on numpy arrays and torch tensors (differentiably).
    `inside_floor` (m): a body point deeper inside than this gains nothing more (None: no floor)."""
    w = outside_weight
    lo = -math.inf if inside_floor is None else -float(inside_floor)
    if isinstance(sdf, torch.Tensor):
        on, off = sdf[..., : sdf.shape[-1] - beyond], sdf[..., sdf.shape[-1] - beyond :]
        body, tip = on[..., :-1], on[..., -1]
        total = (body.clamp(min=lo, max=0.0) + w * body.clamp(min=0.0)).sum(dim=-1) + w * tip.abs()
        return (total + w * (-off).clamp(min=0.0).sum(dim=-1)) / on.shape[-1]
    s = np.asarray(sdf, dtype=np.float64)
    on, off = s[..., : s.shape[-1] - beyond], s[..., s.shape[-1] - beyond :]
    body, tip = on[..., :-1], on[..., -1]
    total = (np.clip(body, lo, 0.0) + w * np.maximum(body, 0.0)).sum(axis=-1) + w * np.abs(tip)
    return (total + w * np.maximum(-off, 0.0).sum(axis=-1)) / on.shape[-1]


def beyond_tip_points(points: np.ndarray, clearance: float, n: int) -> np.ndarray:
    """(n, 3) points past the last point along the last segment's direction, at clearance * j / n."""
    t = points[-1] - points[-2]
    t = t / max(float(np.linalg.norm(t)), 1e-12)
    return points[-1] + clearance * (np.arange(1, n + 1) / max(n, 1))[:, None] * t


def _stats(sdf: np.ndarray, cables: np.ndarray, cfg: PlanConfig) -> dict[str, Any]:
    on = sdf[: sdf.shape[-1] - cfg.tip_points]
    return {
        "cable_lengths": [float(v) for v in cables],
        "score": float(plan_score(sdf, cfg.outside_weight, cfg.tip_points, cfg.inside_floor)),
        "sdf_sum": float(np.sum(on)),
        "max_sdf": float(np.max(on)),
    }


# ----------------------------------------------------------------------------------------- the planner
def plan(
    model: SDFModel,
    target_centerline: Any,
    config: PlanConfig | None = None,
    check_workspace: bool = True,
) -> PlanResult:
    """Plan cable lengths whose predicted shape follows a target centreline (the module docstring).

    Args:
        model: a self-model (`SelfModel` or anything with `sdf`, `cable_length_range`, `num_cables`;
            `scene_box` (2, 3) is used for the workspace check when present).
        target_centerline: (K, 3) points, metres, base to tip (any K >= 2; resampled to config.points).
        config: search settings (default `PlanConfig()`).
        check_workspace: refuse targets outside the model's scene box.

    Returns:
        a `PlanResult`; for an unreachable target the best plan found, with `max_sdf` > 0 (and
        `inside` False).

    Raises:
        ValueError: a bad target (shape, NaN, outside the workspace) or a model without a cable range.
    """
    cfg = config or PlanConfig()
    t_start = time.perf_counter()
    box = getattr(model, "scene_box", None) if check_workspace else None
    box = None if box is None else np.asarray(box)
    target = check_centerline(target_centerline, box, "target_centerline")
    points = resample_centerline(target, cfg.points)
    # the target points, then the points past the tip: one SDF query holds both
    query = np.concatenate([points, beyond_tip_points(points, cfg.tip_clearance, cfg.tip_points)])
    rng_c = np.asarray(model.cable_length_range, dtype=np.float64)
    if rng_c.shape != (model.num_cables, 2) or np.any(rng_c[:, 1] <= rng_c[:, 0]):
        raise ValueError(
            f"model.cable_length_range: expected ({model.num_cables}, 2) [min, max], got {rng_c.tolist()}"
        )
    lo, width = rng_c[:, 0], rng_c[:, 1] - rng_c[:, 0]
    gen = np.random.default_rng(cfg.seed)

    history: list[dict[str, Any]] = []
    snapshots: list[tuple[str, np.ndarray]] = []
    best_u: np.ndarray | None = None
    best_sdf: np.ndarray | None = None
    best_score = math.inf
    elite_u = np.zeros((0, model.num_cables))
    sigma = cfg.init_sigma
    evaluations = 0
    rounds_done = 0
    for k in range(cfg.rounds):
        if k == 0:
            u = gen.random((cfg.samples, model.num_cables))
        else:
            parents = elite_u[np.arange(cfg.samples) % len(elite_u)]
            u = np.clip(parents + gen.normal(0.0, sigma, parents.shape), 0.0, 1.0)
            u[: len(elite_u)] = elite_u  # the elites themselves stay in every round
        sdf = np.asarray(model.sdf(query, lo + u * width), dtype=np.float64)  # (samples, K + J), one call
        evaluations += cfg.samples
        scores = plan_score(sdf, cfg.outside_weight, cfg.tip_points, cfg.inside_floor)
        order = np.argsort(scores, kind="stable")[: cfg.elites]
        elite_u = u[order].copy()
        i = int(order[0])
        if scores[i] < best_score:
            best_score, best_u, best_sdf = float(scores[i]), u[i].copy(), sdf[i].copy()
        rounds_done = k + 1
        history.append(
            {"stage": "sampling", "step": k, "score": best_score, "sigma": 1.0 if k == 0 else sigma}
        )
        if k == 0:
            snapshots.append(("start", lo + best_u * width))
        elif k == max(1, cfg.rounds // 4) or (k == 1 and cfg.rounds <= 4):
            snapshots.append((f"round {k}", lo + best_u * width))
        if k > 0:
            sigma *= cfg.sigma_decay
        if cfg.threshold is not None and best_score < cfg.threshold:
            break
        if sigma < cfg.min_sigma:
            break
        if cfg.time_budget is not None and time.perf_counter() - t_start > cfg.time_budget:
            break
    assert best_u is not None and best_sdf is not None
    t_sampling = time.perf_counter() - t_start
    sampling = {
        **_stats(best_sdf, lo + best_u * width, cfg),
        "rounds": rounds_done,
        "seconds": t_sampling,
    }
    snapshots.append(("sampling", lo + best_u * width))

    refined: dict[str, Any] = {}
    final_u, final_sdf = best_u, best_sdf
    if cfg.refine_steps > 0:
        t0 = time.perf_counter()
        ref_u, ref_sdf, ref_hist = refine(model, query, best_u, lo, width, cfg)
        evaluations += cfg.refine_steps
        history += ref_hist
        refined = {**_stats(ref_sdf, lo + ref_u * width, cfg), "steps": cfg.refine_steps}
        refined["seconds"] = time.perf_counter() - t0
        if refined["score"] <= sampling["score"]:
            final_u, final_sdf = ref_u, ref_sdf
    final = lo + final_u * width
    snapshots.append(("final", final))
    stats = _stats(final_sdf, final, cfg)
    return PlanResult(
        cable_lengths=final,
        score=stats["score"],
        sdf_sum=stats["sdf_sum"],
        max_sdf=stats["max_sdf"],
        sampling=sampling,
        refined=refined,
        history=history,
        snapshots=snapshots,
        points=points,
        seconds=time.perf_counter() - t_start,
        evaluations=evaluations,
    )


def refine(
    model: SDFModel,
    points: np.ndarray,
    u0: np.ndarray,
    lo: np.ndarray,
    width: np.ndarray,
    cfg: PlanConfig,
) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """Adam on the normalised cable lengths u in [0, 1] from u0, through the differentiable SDF at
    `points` (the K target points, then cfg.tip_points past the tip). Returns the best u, its SDF at
    the points and the history."""
    device = getattr(model, "device", torch.device("cpu"))
    p = torch.as_tensor(points, dtype=torch.float32, device=device)
    lo_t = torch.as_tensor(lo, dtype=torch.float32, device=device)
    width_t = torch.as_tensor(width, dtype=torch.float32, device=device)
    u = torch.tensor(u0, dtype=torch.float32, device=device, requires_grad=True)
    opt = torch.optim.Adam([u], lr=cfg.refine_lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=cfg.refine_steps, eta_min=0.01 * cfg.refine_lr
    )
    best_u, best_sdf, best_score = u0.copy(), None, math.inf
    history: list[dict[str, Any]] = []
    for step in range(cfg.refine_steps):
        with torch.enable_grad():
            sdf = model.sdf(p, (lo_t + u * width_t)[None])[0]
            score = plan_score(sdf, cfg.outside_weight, cfg.tip_points, cfg.inside_floor)
            if score.item() < best_score:
                best_score = score.item()
                best_u = u.detach().cpu().numpy().astype(np.float64)
                best_sdf = sdf.detach().cpu().numpy().astype(np.float64)
            opt.zero_grad(set_to_none=True)
            score.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            u.clamp_(0.0, 1.0)
        lr = float(sched.get_last_lr()[0])
        history.append({"stage": "refine", "step": step, "score": best_score, "sigma": lr})
    if best_sdf is None:  # refine_steps == 0 is handled by the caller; keep mypy calm
        best_sdf = np.asarray(model.sdf(points, lo + best_u * width), dtype=np.float64)
    return best_u, best_sdf, history


# ----------------------------------------------------------------------------------------- checking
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


def check_with_simulator(spec: Any, cable_lengths: np.ndarray, target: np.ndarray) -> dict[str, Any]:
    """Simulate the planned cable lengths on the robot `spec` (softnerf.robot.TrunkSpec) and measure the
    achieved centreline against the target: {tip_error_mm, mean/max_centerline_error_mm, converged,
    achieved_centerline}."""
    from softnerf.robot import simulate_shape

    shape = simulate_shape(spec, np.asarray(cable_lengths, dtype=np.float64))
    return {
        **centerline_errors(shape.centerline, target),
        "converged": bool(shape.converged),
        "achieved_centerline": shape.centerline,
    }


def predicted_centerline(model: Any, cable_lengths: np.ndarray, resolution: int = 96) -> np.ndarray | None:
    """The centreline of the model's own predicted mesh (`model.mesh`), or None where there is none."""
    try:
        mesh = model.mesh(np.asarray(cable_lengths), resolution=resolution)
        return centerline_from_mesh(mesh, source="predicted mesh")
    except (ValueError, AttributeError):
        return None


def plan_and_check(
    model: SDFModel,
    target_centerline: Any,
    spec: Any = None,
    config: PlanConfig | None = None,
    figure: str | Path | None = None,
    title: str = "",
) -> tuple[PlanResult, dict[str, Any]]:
    """`plan`, then, with a robot `spec` (the simulator), the achieved shape of the plan and of the
    sampling result against the target, and a Fig. 6-like picture if `figure` is a path.

    Returns:
        the plan and a JSON-ready report: the plan's fields plus tip_error_mm,
        mean_centerline_error_mm, max_centerline_error_mm (of the final plan; `sampling_check` for the
        sampling result alone) when a spec is given.
    """
    result = plan(model, target_centerline, config)
    target = np.asarray(target_centerline, dtype=np.float64)
    report = result.to_dict()
    shapes: list[tuple[str, np.ndarray]] = []
    if spec is not None:
        final = check_with_simulator(spec, result.cable_lengths, target)
        report.update({k: v for k, v in final.items() if k != "achieved_centerline"})
        report["achieved_centerline"] = final["achieved_centerline"].tolist()
        sampled = check_with_simulator(spec, np.asarray(result.sampling["cable_lengths"]), target)
        report["sampling_check"] = {k: v for k, v in sampled.items() if k != "achieved_centerline"}
        if figure is not None:
            from softnerf.robot import simulate_shape

            for label, cables in result.snapshots[:-2]:
                shapes.append((label, simulate_shape(spec, cables).centerline))
            shapes.append(("sampling", sampled["achieved_centerline"]))
            shapes.append(("final (simulated)", final["achieved_centerline"]))
    elif figure is not None:
        for label, cables in result.snapshots:
            c = predicted_centerline(model, cables)
            if c is not None:
                shapes.append((f"{label} (model)", c))
    if figure is not None:
        report["figure"] = str(plot_plan(figure, target, shapes, result.history, title))
    return result, report


# ----------------------------------------------------------------------------------------- picture
def plot_plan(
    path: str | Path,
    target: np.ndarray,
    shapes: list[tuple[str, np.ndarray]],
    history: list[dict[str, Any]] | None = None,
    title: str = "",
) -> Path:
    """A Fig. 6-like picture: the target centreline and the shapes (label, (K, 3) centreline) of the
    start, intermediate and final plans, in 3D and in two side views, plus the score history. PNG,
    written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softnerf.utils import atomic_write

    target = np.asarray(target)
    n_panels = 4 if history else 3
    fig = plt.figure(figsize=(4.2 * n_panels, 4.2))
    colors = plt.cm.viridis(np.linspace(0.15, 0.9, max(1, len(shapes))))
    ax3 = fig.add_subplot(1, n_panels, 1, projection="3d")
    ax3.plot(*(1e3 * target).T, "k--", lw=2.5, label="target")
    for (label, c), col in zip(shapes, colors):
        ax3.plot(*(1e3 * np.asarray(c)).T, color=col, lw=2, label=label)
    ax3.set_xlabel("x mm")
    ax3.set_ylabel("y mm")
    ax3.set_zlabel("z mm")
    ax3.legend(fontsize=7, loc="upper left")
    for j, (a, b, name) in enumerate([(0, 2, "side (x-z)"), (0, 1, "top (x-y)")]):
        ax = fig.add_subplot(1, n_panels, 2 + j)
        ax.plot(1e3 * target[:, a], 1e3 * target[:, b], "k--", lw=2.5, label="target")
        for (label, c), col in zip(shapes, colors):
            c = np.asarray(c)
            ax.plot(1e3 * c[:, a], 1e3 * c[:, b], color=col, lw=2, label=label)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel("xyz"[a] + " mm")
        ax.set_ylabel("xyz"[b] + " mm")
        ax.grid(alpha=0.3)
    if history:
        ax = fig.add_subplot(1, n_panels, n_panels)
        scores = [1e3 * h["score"] for h in history]
        stages = [h["stage"] for h in history]
        xs = np.arange(len(scores))
        for stage, marker in (("sampling", "o-"), ("refine", "-")):
            idx = [i for i, s in enumerate(stages) if s == stage]
            if idx:
                ax.plot(xs[idx], np.asarray(scores)[idx], marker, ms=3, label=stage)
        ax.set_xlabel("round / step")
        ax.set_ylabel("best score (mm)")
        ax.set_title("score history")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


__all__ = [
    "PlanConfig",
    "PlanResult",
    "centerline_errors",
    "centerline_from_mesh",
    "check_centerline",
    "check_with_simulator",
    "load_centerline",
    "plan",
    "plan_and_check",
    "predicted_centerline",
    "plan_score",
    "plot_plan",
    "polyline_distances",
    "refine",
    "resample_centerline",
]
