"""Where cable settings lie against the settings a model was trained on.

A self-model interpolates between its training settings and extrapolates beyond them. Two measures say
which a query is, in the normalised cable space (each cable's length range mapped to [-1, 1], as the
model's encoders see it, so that cables weigh alike):
- the distance to the nearest training setting;
- whether the query lies in the convex hull of the training settings: a convex combination of them
  with non-negative weights summing to one exists (a linear feasibility problem).
A random held-out setting of a C-cable robot is often outside the hull: with C = 4 and a hundred training
settings, the hull holds a small part of the cube.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from softnerf.tasks.cables import to_unit


def in_convex_hull(points: np.ndarray, query: np.ndarray) -> bool:
    """Whether `query` (C,) is a convex combination of the rows of `points` (P, C)."""
    points = np.asarray(points, dtype=np.float64)
    a_eq = np.vstack([points.T, np.ones(len(points))])
    b_eq = np.append(np.asarray(query, dtype=np.float64), 1.0)
    result = linprog(np.zeros(len(points)), A_eq=a_eq, b_eq=b_eq, bounds=(0, None), method="highs")
    return result.status == 0


@dataclass
class Coverage:
    nearest: np.ndarray  # (Q,) distance to the nearest training setting, normalised units
    inside: np.ndarray  # (Q,) bool: inside the training settings' convex hull


def cable_coverage(train: np.ndarray, queries: np.ndarray, cable_length_range: np.ndarray) -> Coverage:
    """Nearest-setting distance and hull membership of each query (Q, C) against the training settings
    (P, C), both in metres, measured in the normalised cable space.

    Raises:
        ValueError: no training settings, or the cable counts differ.
    """
    train, queries = np.atleast_2d(train), np.atleast_2d(queries)
    if train.size == 0:
        raise ValueError("cable_coverage: no training settings")
    if train.shape[1] != queries.shape[1]:
        raise ValueError(
            f"cable_coverage: {train.shape[1]} cables in training, {queries.shape[1]} in the queries"
        )
    t = 2.0 * to_unit(train, cable_length_range) - 1.0
    q = 2.0 * to_unit(queries, cable_length_range) - 1.0
    nearest = np.linalg.norm(q[:, None, :] - t[None, :, :], axis=-1).min(axis=1)
    inside = np.array([in_convex_hull(t, p) for p in q], dtype=bool)
    return Coverage(nearest=nearest, inside=inside)
