"""The planner's score of a cable-length set c over the K target points p_1..p_K (metres; p_K is the
tip), from the model's SDF:

    score(c) = 1/K [ sum_{i<K} phi(sdf_c(p_i))  +  w |sdf_c(p_K)|  +  w sum_j max(-sdf_c(q_j), 0) ]
    phi(s) = s (s <= 0),  w s (s > 0),  w = outside_weight (10)

The body points should be inside, the tip point (the centre of the tip face) on the surface, and the J
points q_j past the tip (along the last centreline direction) outside: without the last two terms the
score pays a body that runs past the tip, since the tip point then lies deeper inside.

Why not the paper's plain sum of SDF? At a good plan every point is inside, and then the score is that
sum (divided by K). But the plain sum lets a plan leave some points outside to push others deeper, an
allowed trade for an imperfect model or an unreachable target; w makes a point outside w times as
costly as one equally deep inside, so plans first contain every point, then centre the body on them.
Why not sum max(sdf, 0)? Every shape that merely contains the centreline would score 0, with millimetres
of play and no gradient; the inside part pins the plan, since a tube's SDF over a cross-section is
lowest on its axis.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch


def plan_score(
    sdf: Any, outside_weight: float = 10.0, beyond: int = 0, inside_floor: float | None = None
) -> Any:
    """Score per cable set (metres, module docstring) from SDF values (..., K + beyond): the K target
    points, then `beyond` points past the tip. Torch in: a tensor, differentiable; numpy in: float64
    numpy out. `inside_floor` (m): a body point deeper inside than this gains nothing more (None: no
    floor)."""
    if not isinstance(sdf, torch.Tensor):
        score = plan_score(
            torch.as_tensor(np.asarray(sdf, dtype=np.float64)), outside_weight, beyond, inside_floor
        )
        return score.numpy()[()]
    w = outside_weight
    lo = -math.inf if inside_floor is None else -float(inside_floor)
    on, off = sdf[..., : sdf.shape[-1] - beyond], sdf[..., sdf.shape[-1] - beyond :]
    body, tip = on[..., :-1], on[..., -1]
    total = (body.clamp(min=lo, max=0.0) + w * body.clamp(min=0.0)).sum(dim=-1) + w * tip.abs()
    return (total + w * (-off).clamp(min=0.0).sum(dim=-1)) / on.shape[-1]


def beyond_tip_points(points: np.ndarray, clearance: float, n: int) -> np.ndarray:
    """(n, 3) points past the last point along the last segment's direction, at clearance * j / n."""
    t = points[-1] - points[-2]
    t = t / max(float(np.linalg.norm(t)), 1e-12)
    return points[-1] + clearance * (np.arange(1, n + 1) / max(n, 1))[:, None] * t
