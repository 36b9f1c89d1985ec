"""Which cable settings to film: the training design, and the held-out settings it is scored on.

A self-model is asked about commands it was never filmed in. With 20 settings in 3-6 cable dimensions,
a random or quasi-random draw leaves most of the cable box outside the convex hull of what was filmed,
and a learned cable-to-shape map extrapolates there. The `extremes` design films the box's corners
first (each cable at either end of its range, in a farthest-first order that starts from the relaxed
pose, all cables at their longest), up to half the budget, then fills the rest space-filling (greedy
farthest-point over a Halton cloud): later commands are then interpolations.

Designs (`SimulateConfig.settings`, `softnerf capture-plan --design`):
- "pool": the original one: one scrambled-Halton pool; test (and validation) settings are a random
  subset of it. Kept so that existing datasets regenerate unchanged.
- "halton": training settings scrambled Halton; test and validation settings drawn independently and
  uniformly over the box.
- "extremes": training settings as above (corners, then a farthest-point fill); test and validation
  settings as in "halton" (the same ones for the same seed, so the two designs are scored alike).

All work in the box normalised to [0, 1] per cable, so cables of other ranges weigh alike.
"""

from __future__ import annotations

import itertools
from typing import Literal

import numpy as np
from scipy.stats import qmc

Design = Literal["pool", "halton", "extremes"]
DESIGNS: tuple[str, ...] = ("pool", "halton", "extremes")
MAX_CORNER_CABLES = 12  # 2^12 corners at most are enumerated
FILL_CANDIDATES = 4096  # Halton points the fill chooses from


def _check(length_range: np.ndarray, n: int) -> np.ndarray:
    box = np.asarray(length_range, dtype=np.float64)
    if box.ndim != 2 or box.shape[1] != 2 or len(box) < 1:
        raise ValueError(f"cable_length_range: expected (cables, 2) [min, max], got shape {box.shape}")
    if not np.all(np.isfinite(box)) or not np.all(box[:, 1] > box[:, 0]):
        raise ValueError(f"cable_length_range: each cable needs finite min < max, got {box.tolist()}")
    if n < 0:
        raise ValueError(f"settings: must be >= 0, got {n}")
    return box


def _scale(box: np.ndarray, unit: np.ndarray) -> np.ndarray:
    return box[:, 0] + unit * (box[:, 1] - box[:, 0])


def halton_settings(length_range: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, C) cable lengths spread quasi-randomly (scrambled Halton) over [min, max] per cable."""
    box = _check(length_range, n)
    unit = qmc.Halton(d=len(box), scramble=True, seed=np.random.default_rng([seed, 0])).random(n)
    return _scale(box, unit)


def uniform_settings(length_range: np.ndarray, n: int, seed: int = 0, stream: int = 2) -> np.ndarray:
    """(n, C) cable lengths drawn independently and uniformly over the box: what a user may command
    next. Held-out settings (test, then validation) come from this stream."""
    box = _check(length_range, n)
    return _scale(box, np.random.default_rng([seed, stream]).random((n, len(box))))


def _farthest_first(candidates: np.ndarray, chosen: np.ndarray, k: int) -> np.ndarray:
    """Indices of `k` candidates picked greedily, each the farthest from all picked so far (and from
    `chosen`); ties go to the first candidate."""
    picked: list[int] = []
    if len(chosen):
        d = np.min(np.linalg.norm(candidates[:, None] - chosen[None], axis=-1), axis=1)
    else:
        d = np.full(len(candidates), np.inf)
    for _ in range(min(k, len(candidates))):
        i = int(np.argmax(d))
        picked.append(i)
        d = np.minimum(d, np.linalg.norm(candidates - candidates[i], axis=1))
        d[i] = -1.0
    return np.asarray(picked, dtype=int)


def extreme_settings(length_range: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, C) training settings: box corners first (at most n // 2, farthest-first from the relaxed
    corner, all cables longest), then a farthest-point fill over a seeded Halton cloud."""
    box = _check(length_range, n)
    c = len(box)
    if n == 0:
        return np.zeros((0, c))
    if c <= MAX_CORNER_CABLES:
        corners = np.array(list(itertools.product((1.0, 0.0), repeat=c)))  # row 0: all cables longest
    else:
        corners = np.ones((1, c))
    n_corners = min(len(corners), max(1, n // 2))
    order = [0, *(_farthest_first(corners[1:], corners[:1], n_corners - 1) + 1)]
    unit = corners[order]
    cloud = qmc.Halton(d=c, scramble=True, seed=np.random.default_rng([seed, 0])).random(FILL_CANDIDATES)
    fill = cloud[_farthest_first(cloud, unit, n - len(unit))]
    return _scale(box, np.vstack([unit, fill]))


def training_settings(
    length_range: np.ndarray, n: int, design: Design = "extremes", seed: int = 0
) -> np.ndarray:
    """(n, C) training settings of a design ("halton" or "extremes"; "pool" is `halton_settings`)."""
    if design not in DESIGNS:
        raise ValueError(f"design: unknown design {design!r}; expected one of {', '.join(DESIGNS)}")
    return (
        extreme_settings(length_range, n, seed)
        if design == "extremes"
        else halton_settings(length_range, n, seed)
    )


def in_hull_share(train: np.ndarray, queries: np.ndarray) -> float:
    """The share of `queries` inside the convex hull of `train` (0 where the hull is degenerate)."""
    from scipy.spatial import Delaunay, QhullError

    try:
        return float(np.mean(Delaunay(np.asarray(train)).find_simplex(np.asarray(queries)) >= 0))
    except (QhullError, ValueError):
        return 0.0
