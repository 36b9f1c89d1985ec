"""The trunk's workspace box: the region it can reach over its cable-length range, found with the
mechanics (so it lives here, above `spec` and `mechanics`, not in the spec)."""

from __future__ import annotations

import functools

import numpy as np

from softnerf.robot.mechanics import simulate_shapes
from softnerf.robot.spec import TrunkSpec


def workspace_box(spec: TrunkSpec, margin: float = 0.01) -> np.ndarray:
    """A conservative axis-aligned box (2, 3) (m) holding the trunk for every cable setting in range.

    Found by simulating the extreme settings (each cable and each adjacent pair swept to its maximum
    contraction, opposite pairs, all slack) of the *intact* trunk, so damaged datasets share the box;
    `margin` is added on every side and the box is clipped to the reach of the free length. Cached per
    spec.
    """
    return _workspace_box(spec.intact(), float(margin)).copy()


@functools.lru_cache(maxsize=16)
def _workspace_box(spec: TrunkSpec, margin: float) -> np.ndarray:
    rng = spec.cable_length_range
    lo, hi = rng[:, 0], rng[:, 1]
    n = spec.n_cables
    settings: list[np.ndarray] = [hi.copy()]
    for frac in (0.5, 0.75, 1.0):
        for i in range(n):
            c = hi.copy()
            c[i] = hi[i] - frac * (hi[i] - lo[i])
            settings.append(c)
            c2 = c.copy()
            j = (i + 1) % n
            c2[j] = hi[j] - frac * (hi[j] - lo[j])
            settings.append(c2)
    settings.append(lo.copy())
    shapes = simulate_shapes(spec, np.stack(settings), workers=1)
    pts = np.concatenate([s.surface_points() for s in shapes])
    box = np.stack([pts.min(0) - margin, pts.max(0) + margin])
    # the free length cannot reach beyond a ball around the clamp end
    reach = spec.length - spec.clamp_length + spec.radius_base + margin
    c0 = np.array([spec.clamp_length, 0.0, 0.0])
    analytic = np.stack([c0 - reach, c0 + reach])
    analytic[0, 0] = min(analytic[0, 0], -margin)
    return np.stack([np.maximum(box[0], analytic[0]), np.minimum(box[1], analytic[1])])
