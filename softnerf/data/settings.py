"""Which cable settings to film: the training design, and the held-out settings it is scored on.

A self-model is asked about commands it was never filmed in, so its held-out settings must be drawn
the way a user's next command is: uniformly over the cable range, independently of the training
settings. Designs (`SimulateConfig.settings`):
- "pool": the original one: one scrambled-Halton pool; test (and validation) settings are a random
  subset of it. Kept so that existing datasets regenerate unchanged.
- "halton": training settings scrambled Halton (space-filling); test and validation settings drawn
  independently and uniformly over the box (`uniform_settings`).

Measured and deleted: an "extremes" design that filmed the cable box's corners first (up to half the
budget, farthest-first from the relaxed pose), then a farthest-point fill, so that every later command
is an interpolation. On the 3-cable trunk (20 settings, `precise`) it put 100 % of the held-out
settings inside the training hull (Halton: 38 %) and was still worse on every figure, validation
included (F@2mm 58.5 against 71.6 %, tip median 23.7 against 16.9 mm): the corners are the hardest
shapes to fit and say little about the interior. docs/results/generalization/README.md.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.stats import qmc

Design = Literal["pool", "halton"]
DESIGNS: tuple[str, ...] = ("pool", "halton")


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
