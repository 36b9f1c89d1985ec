"""The planner (Sec. III-D of the paper): cable lengths whose predicted body holds a target centreline.
No kinematic model and no task-specific training: only `model.sdf(points, cables)`.

The search is the paper's, batched (one `model.sdf(points, (samples, C))` call per round), in unit
cable coordinates u (`softnerf.tasks.cables`):
  round 0: `samples` sets drawn uniformly within the model's range;
  round k: `samples` Gaussian perturbations of the best `elites` sets so far (the paper keeps the single
           best; a few elites keep the search out of the first basin it finds), with the standard
           deviation sigma_k = init_sigma * sigma_decay^(k-1), clipped to the range; the elites stay in;
  stop at `rounds`, when sigma_k < min_sigma, when the best score is below `threshold`, or after
  `time_budget` seconds.
Then a gradient refinement: Adam on u (clamped to [0, 1] after each step), cosine-decayed learning
rate, keeping the best iterate. The score is `softnerf.tasks.planning.score.plan_score`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from softnerf.tasks.cables import from_unit
from softnerf.tasks.planning.score import beyond_tip_points, plan_score
from softnerf.tasks.planning.targets import check_centerline, resample_centerline
from softnerf.utils import json_ready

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
        threshold: sampling stops once the best score (metres, a mean over the points; `plan_score`) is
            below it (None: no threshold; a perfect plan's score depends on the robot's radii).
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
        score: its score (metres, `plan_score`; lower is better).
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
            "sampling": json_ready(self.sampling),
            "refined": json_ready(self.refined),
            "history": json_ready(self.history),
            "snapshots": [{"label": k, "cable_lengths": [float(v) for v in c]} for k, c in self.snapshots],
            "points": self.points.tolist(),
        }


def query_points(points: np.ndarray, cfg: PlanConfig) -> np.ndarray:
    """The target points, then cfg.tip_points points past the tip: one SDF query holds both."""
    return np.concatenate([points, beyond_tip_points(points, cfg.tip_clearance, cfg.tip_points)])


def config_score(sdf: Any, cfg: PlanConfig) -> Any:
    """`plan_score` with the config's weights, of SDF values at `query_points`."""
    return plan_score(sdf, cfg.outside_weight, cfg.tip_points, cfg.inside_floor)


def _stats(sdf: np.ndarray, cables: np.ndarray, cfg: PlanConfig) -> dict[str, Any]:
    on = sdf[: sdf.shape[-1] - cfg.tip_points]
    return {
        "cable_lengths": [float(v) for v in cables],
        "score": float(config_score(sdf, cfg)),
        "sdf_sum": float(np.sum(on)),
        "max_sdf": float(np.max(on)),
    }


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
    query = query_points(points, cfg)
    rng_c = np.asarray(model.cable_length_range, dtype=np.float64)
    if rng_c.shape != (model.num_cables, 2) or np.any(rng_c[:, 1] <= rng_c[:, 0]):
        raise ValueError(
            f"model.cable_length_range: expected ({model.num_cables}, 2) [min, max], got {rng_c.tolist()}"
        )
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
        sdf = np.asarray(model.sdf(query, from_unit(u, rng_c)), dtype=np.float64)  # (samples, K + J)
        evaluations += cfg.samples
        scores = config_score(sdf, cfg)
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
            snapshots.append(("start", from_unit(best_u, rng_c)))
        elif k == max(1, cfg.rounds // 4) or (k == 1 and cfg.rounds <= 4):
            snapshots.append((f"round {k}", from_unit(best_u, rng_c)))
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
        **_stats(best_sdf, from_unit(best_u, rng_c), cfg),
        "rounds": rounds_done,
        "seconds": t_sampling,
    }
    snapshots.append(("sampling", from_unit(best_u, rng_c)))

    refined: dict[str, Any] = {}
    final_u, final_sdf = best_u, best_sdf
    if cfg.refine_steps > 0:
        t0 = time.perf_counter()
        ref_u, ref_sdf, ref_hist = refine(model, query, best_u, rng_c, cfg)
        evaluations += cfg.refine_steps
        history += ref_hist
        refined = {**_stats(ref_sdf, from_unit(ref_u, rng_c), cfg), "steps": cfg.refine_steps}
        refined["seconds"] = time.perf_counter() - t0
        if refined["score"] <= sampling["score"]:
            final_u, final_sdf = ref_u, ref_sdf
    final = from_unit(final_u, rng_c)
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
    cable_range: np.ndarray,
    cfg: PlanConfig,
) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """Adam on the unit cable coordinates u in [0, 1] (over `cable_range`) from u0, through the
    differentiable SDF at `points` (`query_points`). Returns the best u, its SDF at the points and the
    history."""
    device = getattr(model, "device", torch.device("cpu"))
    p = torch.as_tensor(points, dtype=torch.float32, device=device)
    u = torch.tensor(u0, dtype=torch.float32, device=device, requires_grad=True)
    opt = torch.optim.Adam([u], lr=cfg.refine_lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=cfg.refine_steps, eta_min=0.01 * cfg.refine_lr
    )
    best_u, best_sdf, best_score = u0.copy(), None, math.inf
    history: list[dict[str, Any]] = []
    for step in range(cfg.refine_steps):
        with torch.enable_grad():
            sdf = model.sdf(p, from_unit(u, cable_range)[None])[0]
            score = config_score(sdf, cfg)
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
        best_sdf = np.asarray(model.sdf(points, from_unit(best_u, cable_range)), dtype=np.float64)
    return best_u, best_sdf, history
