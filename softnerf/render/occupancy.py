"""TRBST's occupancy rendering (Hu, Lin, Lipson), as PAPER.md describes it.

  alpha_i = 1 - exp(-relu(o1_i)),  pixel = sum_i alpha_i * sigmoid(o0_i)   (no transmittance)
with Q uniform samples per ray. The pixel is the predicted silhouette value, trained against the mask.
`density` replaces relu (the default is softplus; see `TRBSTConfig.density_activation`).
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
) -> RenderOutput:
    """`raw_fn(points (N,3), ray_index (N,)) -> (N, 2)` = (o0, o1)."""
    R = rays_o.shape[0]
    z, _ = uniform_samples(near, far, n_samples, jitter=training)
    pts = rays_o[:, None, :] + rays_d[:, None, :] * z[..., None]
    ray_index = torch.arange(R, device=z.device).repeat_interleave(n_samples)
    raw = raw_fn(pts.reshape(-1, 3), ray_index).reshape(R, n_samples, 2)
    alpha = 1.0 - torch.exp(-density(raw[..., 1]))
    value = torch.sigmoid(raw[..., 0])
    weights = alpha * value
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
