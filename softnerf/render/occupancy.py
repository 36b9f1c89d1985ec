"""TRBST's occupancy rendering (Hu, Lin, Lipson).

  alpha_i = 1 - exp(-density(o1_i)),  pixel = sum_i alpha_i * value(o0_i)   (no transmittance)
with Q samples per ray. The pixel is the predicted silhouette value, trained against the mask. The
released code (github.com/H-Y-H-Y-H/SelfSimRobot, func.py raw2outputs / OM_rendering) has density =
relu, value = the identity (o0 itself) and its own sample placement (`released_samples`); our defaults
are softplus, sigmoid and section midpoints (see `TRBSTConfig`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from softnerf.render.neus import RenderOutput


def uniform_samples(
    near: torch.Tensor, far: torch.Tensor, n: int, jitter: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """n section midpoints in [near, far] (stratified when `jitter`) and the section length."""
    t = (torch.arange(n, device=near.device, dtype=near.dtype) + 0.5) / n
    z = near[:, None] + (far - near)[:, None] * t[None, :]
    step = (far - near)[:, None] / n
    if jitter:
        z = z + (torch.rand_like(z) - 0.5) * step
    return z, step.expand_as(z)


def released_samples(near: torch.Tensor, far: torch.Tensor, n: int, jitter: bool) -> torch.Tensor:
    """The released code's placement (func.py sample_stratified): n points from near to far, both ends
    included; with `jitter`, each moved to a uniform place in its bin (between the midpoints to its
    neighbours, the end bins half as long) by one random offset per sample index, shared by all rays."""
    t = torch.linspace(0.0, 1.0, n, device=near.device, dtype=near.dtype)
    if jitter and n > 1:
        mids = 0.5 * (t[1:] + t[:-1])
        upper = torch.cat([mids, t[-1:]])
        lower = torch.cat([t[:1], mids])
        t = lower + (upper - lower) * torch.rand(n, device=near.device, dtype=near.dtype)
    return near[:, None] + (far - near)[:, None] * t[None, :]


def render_occupancy(
    raw_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    n_samples: int,
    training: bool,
    inside_box: Callable[[torch.Tensor], torch.Tensor],
    density: Callable[[torch.Tensor], torch.Tensor] = torch.relu,
    value: Callable[[torch.Tensor], torch.Tensor] = torch.sigmoid,
    sampling: str = "midpoints",
) -> RenderOutput:
    """`raw_fn(points (N,3), ray_index (N,)) -> (N, 2)` = (o0, o1). `sampling`: "midpoints" (jittered
    per ray in training only) or "released" (`released_samples`, jittered in training and inference,
    as the released code's model_forward always does)."""
    R = rays_o.shape[0]
    if sampling == "midpoints":
        z, _ = uniform_samples(near, far, n_samples, jitter=training)
    elif sampling == "released":
        z = released_samples(near, far, n_samples, jitter=True)
    else:
        raise ValueError(f"trbst.sampling: expected 'midpoints' or 'released', got {sampling!r}")
    pts = rays_o[:, None, :] + rays_d[:, None, :] * z[..., None]
    ray_index = torch.arange(R, device=z.device).repeat_interleave(n_samples)
    raw = raw_fn(pts.reshape(-1, 3), ray_index).reshape(R, n_samples, 2)
    alpha = 1.0 - torch.exp(-density(raw[..., 1]))
    weights = alpha * value(raw[..., 0])
    pixel = weights.sum(dim=-1)
    depth = (weights * z).sum(dim=-1) / pixel.clamp_min(1e-6)
    inside = inside_box(pts.reshape(-1, 3)).reshape(R, n_samples)
    return RenderOutput(
        rgb=pixel[:, None].expand(R, 3),
        mask=pixel,
        depth=depth,
        weights=weights,
        gradients=None,
        inside=inside,
    )
