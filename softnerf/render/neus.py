"""NeuS volume rendering of an SDF field (Sec. II-A, II-D of the paper; Wang et al. 2021).

Read against the paper:
  ray            r(h) = o + h d, Q uniform + Q importance samples h_i              (Sec. II-A)
  opacity        alpha_i = max(0, (Phi_s(s_i) - Phi_s(s_{i+1})) / Phi_s(s_i))        (Eq. 6)
  transmittance  T_i = prod_{j<i} (1 - alpha_j)                                      (Eq. 2)
  colour         C(r) = sum_i T_i alpha_i c_i                                        (Eq. 1)
  mask           O(r) = sum_i T_i alpha_i   (accumulated weight, supervised by Eq. 8)
The SDF at a section's two ends is estimated from its midpoint value and the cosine between the ray and
the SDF gradient, with NeuS's cos-annealing (`cos_anneal_ratio` goes 0 -> 1 early in training).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from softnerf.config import RenderConfig

# sdf_fn(points (N, 3), ray_index (N,)) -> sdf (N,) ; ray_index selects the ray's kinematic features
SDFFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class RenderOutput:
    rgb: torch.Tensor  # (R, 3), composited over the background
    mask: torch.Tensor  # (R,) accumulated weight O(r)
    depth: torch.Tensor  # (R,) expected ray distance over the surface weights
    weights: torch.Tensor  # (R, S)
    gradients: torch.Tensor | None  # (R, S, 3) SDF gradients at the samples (for Eq. 7)
    inside: torch.Tensor  # (R, S) samples inside the scene box (Eikonal is averaged over these)
    sdf: torch.Tensor | None = None  # (R, S) the SDF at the samples (the silhouette SDF loss)


def transmittance_weights(alpha: torch.Tensor) -> torch.Tensor:
    """w_i = T_i alpha_i with T_i = prod_{j<i} (1 - alpha_j)  (Eq. 1, 2)."""
    ones = torch.ones_like(alpha[:, :1])
    trans = torch.cumprod(torch.cat([ones, 1.0 - alpha + 1e-7], dim=-1), dim=-1)[:, :-1]
    return alpha * trans


def sample_pdf(bins: torch.Tensor, weights: torch.Tensor, n: int, deterministic: bool) -> torch.Tensor:
    """Inverse-CDF sampling of n distances per ray from piecewise-constant weights on the sections
    between consecutive `bins` (R, S+1) with `weights` (R, S)."""
    pdf = (weights + 1e-5) / (weights + 1e-5).sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=-1)], dim=-1)
    if deterministic:
        u = torch.linspace(0.5 / n, 1.0 - 0.5 / n, n, device=bins.device).expand(bins.shape[0], n)
    else:
        u = torch.rand(bins.shape[0], n, device=bins.device)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True)
    lo = (idx - 1).clamp(0, cdf.shape[-1] - 1)
    hi = idx.clamp(0, cdf.shape[-1] - 1)
    cdf_lo, cdf_hi = cdf.gather(-1, lo), cdf.gather(-1, hi)
    bin_lo, bin_hi = bins.gather(-1, lo), bins.gather(-1, hi)
    denom = torch.where(cdf_hi - cdf_lo < 1e-5, torch.ones_like(cdf_lo), cdf_hi - cdf_lo)
    return bin_lo + (u - cdf_lo) / denom * (bin_hi - bin_lo)


def section_alpha(
    sdf_prev: torch.Tensor, sdf_next: torch.Tensor, inv_s: torch.Tensor | float
) -> torch.Tensor:
    """Eq. 6 on one section: alpha = max(0, (Phi_s(s_i) - Phi_s(s_{i+1})) / Phi_s(s_i))."""
    cdf_prev = torch.sigmoid(sdf_prev * inv_s)
    cdf_next = torch.sigmoid(sdf_next * inv_s)
    return ((cdf_prev - cdf_next + 1e-5) / (cdf_prev + 1e-5)).clamp(0.0, 1.0)


@torch.no_grad()
def up_sample(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    z: torch.Tensor,
    sdf: torch.Tensor,
    n: int,
    inv_s: float,
    deterministic: bool,
) -> torch.Tensor:
    """One NeuS hierarchical step at a fixed sharpness: weights of the current samples' sections from
    their SDF values, then n new distances drawn from them."""
    mid_sdf = 0.5 * (sdf[:, :-1] + sdf[:, 1:])
    dist = z[:, 1:] - z[:, :-1]
    cos = (sdf[:, 1:] - sdf[:, :-1]) / (dist + 1e-5)
    # use the gentler of this and the previous section's slope, and only where the ray goes inward
    prev_cos = torch.cat([torch.zeros_like(cos[:, :1]), cos[:, :-1]], dim=-1)
    cos = torch.minimum(cos, prev_cos).clamp(-1e3, 0.0)
    alpha = section_alpha(mid_sdf - cos * dist * 0.5, mid_sdf + cos * dist * 0.5, inv_s)
    weights = transmittance_weights(alpha)
    return sample_pdf(z, weights, n, deterministic)


def _hierarchical_steps(
    sdf_at: Callable[[torch.Tensor], torch.Tensor],
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    z: torch.Tensor,
    cfg: RenderConfig,
    deterministic: bool,
    last_sdf: bool,
    sdf: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """The `up_sample_steps` NeuS steps at inv_s = 64 * 2^i from the distances z (R, n) (and their SDF,
    when known): returns the sorted distances and their SDF (the last step's included only when
    `last_sdf`) and each step's new distances."""
    sdf = sdf_at(z) if sdf is None else sdf
    steps = cfg.up_sample_steps if cfg.n_importance > 0 else 0
    per_step = cfg.n_importance // max(steps, 1)
    new = []
    for i in range(steps):
        n_new = per_step if i < steps - 1 else cfg.n_importance - per_step * i
        z_new = up_sample(rays_o, rays_d, z, sdf, n_new, 64.0 * 2**i, deterministic=deterministic)
        new.append(z_new)
        if i == steps - 1 and not last_sdf:
            break  # the last step's SDF values are not needed
        z, order = torch.sort(torch.cat([z, z_new], dim=-1), dim=-1)
        sdf = torch.cat([sdf, sdf_at(z_new)], dim=-1).gather(-1, order)
    return z, sdf, new


def _sdf_along(sdf_fn: SDFFn, rays_o: torch.Tensor, rays_d: torch.Tensor):
    """z (R, k) -> the SDF (R, k) at those distances along the rays."""
    ray_index = torch.arange(rays_o.shape[0], device=rays_o.device)

    def sdf_at(z: torch.Tensor) -> torch.Tensor:
        pts = rays_o[:, None, :] + rays_d[:, None, :] * z[..., None]
        return sdf_fn(pts.reshape(-1, 3), ray_index.repeat_interleave(z.shape[1])).reshape(z.shape[0], -1)

    return sdf_at


def uniform_distances(near: torch.Tensor, far: torch.Tensor, n: int) -> torch.Tensor:
    """n evenly spaced distances (R, n) from near to far, both included."""
    t = torch.linspace(0.0, 1.0, n, device=near.device)
    return near[:, None] + (far - near)[:, None] * t[None, :]


def sample_along_rays(
    sdf_fn: SDFFn,
    rays_o: Tensor,
    rays_d: Tensor,
    near: Tensor,
    far: Tensor,
    cfg: RenderConfig,
    training: bool,
) -> Tensor:
    """Q uniform distances in [near, far] (jittered while training) plus Q importance distances from
    `up_sample_steps` NeuS steps at inv_s = 64 * 2^i. Returns sorted distances (R, S).

    The search for the surface uses all uniform samples (SDF only, no gradients); the rendered set keeps
    `n_uniform_render` of them (evenly strided; None = all, as in NeuS) plus all importance samples, so a
    dense, cheap search does not make the expensive differentiable pass longer."""
    R, n = rays_o.shape[0], cfg.n_uniform
    z = uniform_distances(near, far, n)
    if training and cfg.perturb:
        step = (far - near)[:, None] / (n - 1)
        z = z + (torch.rand(R, n, device=rays_o.device) - 0.5) * step
        z = torch.maximum(torch.minimum(z, far[:, None]), near[:, None])
    if cfg.n_importance <= 0 or cfg.up_sample_steps <= 0:
        return z
    z_uniform = z
    with torch.no_grad():
        _, _, new = _hierarchical_steps(
            _sdf_along(sdf_fn, rays_o, rays_d), rays_o, rays_d, z, cfg, not training, last_sdf=False
        )
    keep = cfg.n_uniform_render
    if keep is not None and keep < n:
        z_uniform = z_uniform[:, torch.linspace(0, n - 1, keep, device=z.device).round().long()]
    return torch.sort(torch.cat([z_uniform, *new], dim=-1), dim=-1).values


def sdf_at(sdf_fn: SDFFn, rays_o: Tensor, rays_d: Tensor, z: Tensor) -> Tensor:
    """The SDF (R, k) at distances z (R, k) along the rays."""
    return _sdf_along(sdf_fn, rays_o, rays_d)(z)


@torch.no_grad()
def search_samples(
    sdf_fn: SDFFn,
    rays_o: Tensor,
    rays_d: Tensor,
    near: Tensor,
    far: Tensor,
    cfg: RenderConfig,
    uniform: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Inference: the Q uniform distances plus the Q importance distances of the NeuS steps (as
    `sample_along_rays` without jitter), all kept and sorted, with the SDF at each. Every value the
    search computes is used, so a render needs no second pass over the samples. `uniform`: the
    uniform distances of these rays (`uniform_distances`) and the SDF at them, when already computed."""
    if uniform is None:
        z = uniform_distances(near, far, cfg.n_uniform)
        uniform = z, sdf_at(sdf_fn, rays_o, rays_d, z)
    z, sdf = uniform
    z, sdf, _ = _hierarchical_steps(
        _sdf_along(sdf_fn, rays_o, rays_d), rays_o, rays_d, z, cfg, deterministic=True, last_sdf=True, sdf=sdf
    )
    return z, sdf


def clearance(z: Tensor, sdf: Tensor) -> Tensor:
    """(R,) a lower bound on the SDF along each ray between its first and last samples, for a
    1-Lipschitz field: on a section of length l with end values a, b the SDF is at least (a + b - l) / 2."""
    return (0.5 * (sdf[:, :-1] + sdf[:, 1:] - (z[:, 1:] - z[:, :-1]))).min(dim=-1).values


def section_weights(sdf: torch.Tensor, inv_s: torch.Tensor | float) -> torch.Tensor:
    """w_i = T_i alpha_i of the sections between consecutive samples, alpha from the SDF at each
    section's two ends (Eq. 6, 2): no gradient of the SDF is needed."""
    return transmittance_weights(section_alpha(sdf[:, :-1], sdf[:, 1:], inv_s))


def render_neus(
    sdf_color_fn: Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]],
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    z: torch.Tensor,
    far: torch.Tensor,
    inv_s: torch.Tensor,
    cos_anneal_ratio: float,
    background: torch.Tensor,
    inside_box: Callable[[torch.Tensor], torch.Tensor],
) -> RenderOutput:
    """Render rays given their sorted sample distances z (R, S).

    `sdf_color_fn(points (N,3), dirs (N,3), ray_index (N,)) -> (sdf (N,), rgb (N,3), gradient (N,3))`."""
    R, S = z.shape
    dists = torch.cat([z[:, 1:] - z[:, :-1], (far[:, None] - z[:, -1:]).clamp_min(1e-4)], dim=-1)
    mid_z = z + 0.5 * dists
    pts = rays_o[:, None, :] + rays_d[:, None, :] * mid_z[..., None]
    dirs = rays_d[:, None, :].expand(R, S, 3)
    ray_index = torch.arange(R, device=z.device).repeat_interleave(S)
    sdf, rgb, grad = sdf_color_fn(pts.reshape(-1, 3), dirs.reshape(-1, 3), ray_index)
    sdf, rgb = sdf.reshape(R, S), rgb.reshape(R, S, 3)
    grad = grad.reshape(R, S, 3)

    # cos-annealing: early on the estimate ignores the sign of the ray-gradient cosine
    true_cos = (dirs * grad).sum(dim=-1)
    iter_cos = -(
        torch.relu(-true_cos * 0.5 + 0.5) * (1.0 - cos_anneal_ratio)
        + torch.relu(-true_cos) * cos_anneal_ratio
    )
    sdf_prev = sdf - iter_cos * dists * 0.5  # estimated s_i at the section's start
    sdf_next = sdf + iter_cos * dists * 0.5  # and s_{i+1} at its end
    alpha = section_alpha(sdf_prev, sdf_next, inv_s)  # Eq. 6
    weights = transmittance_weights(alpha)  # Eq. 1, 2
    mask = weights.sum(dim=-1)
    color = (weights[..., None] * rgb).sum(dim=1) + (1.0 - mask)[:, None] * background
    depth = (weights * mid_z).sum(dim=-1) / mask.clamp_min(1e-6)
    inside = inside_box(pts.reshape(-1, 3)).reshape(R, S)
    return RenderOutput(
        rgb=color, mask=mask, depth=depth, weights=weights, gradients=grad, inside=inside, sdf=sdf
    )
