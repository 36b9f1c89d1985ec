"""SoftNeRF's losses of Sec. II-D: colour (Eq. 3), Eikonal (Eq. 7), mask (Eq. 8); the trainer sums them
(Eq. 9). Ours, off in the paper's preset: a silhouette loss on the smallest SDF along each ray (as IDR's
mask loss), whose gradient does not vanish where the rendered opacity does. TRBST's silhouette loss is
in `softnerf.model.methods.trbst`."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def color_loss(rgb: torch.Tensor, rgb_gt: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 3: mean over rays of ||C_hat(r) - C(r)||^2 (optionally only over rays with weight 1)."""
    err = ((rgb - rgb_gt) ** 2).sum(dim=-1)
    if weight is None:
        return err.mean()
    return (err * weight).sum() / weight.sum().clamp_min(1.0)


def eikonal_loss(gradients: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    """Eq. 7: mean over the samples (inside the scene box) of (||grad s|| - 1)^2."""
    err = (gradients.norm(dim=-1) - 1.0) ** 2
    return (err * inside).sum() / inside.sum().clamp_min(1)


def mask_loss(accumulated: torch.Tensor, mask_gt: torch.Tensor, pass_through: bool = False) -> torch.Tensor:
    """Eq. 8: BCE between the accumulated weight O_hat = sum_i T_i alpha_i and the input mask, O_hat
    clamped to (eps, 1 - eps). The plain clamp has no gradient where it acts, so a robot pixel that the
    model renders empty (a missing tip) is never pulled in; `pass_through` keeps the clamped value but
    passes the gradient through the clamp."""
    eps = 1e-3
    clamped = accumulated.clamp(eps, 1.0 - eps)
    if pass_through:
        clamped = accumulated + (clamped - accumulated).detach()
    return F.binary_cross_entropy(clamped, mask_gt)


def silhouette_sdf_loss(
    sdf: torch.Tensor, inside: torch.Tensor, mask_gt: torch.Tensor, alpha: torch.Tensor | float
) -> torch.Tensor:
    """The silhouette on the smallest SDF along each ray, d = min_i s(x_i) over the samples inside the
    scene box: BCE(sigmoid(-alpha d), M) / alpha, as IDR's mask loss (Yariv et al. 2020), over the rays
    the render does not already explain (all but those inside the mask that reach the surface, d < 0).

    A robot pixel whose ray passes a distance d > 0 from the body costs about d, with a gradient of
    about 1 however far it passes: the body is pulled towards the missing pixel. Eq. 8's opacity, and
    with it its gradient, fades to zero within a few 1 / inv_s of the surface. alpha: the sharpness of
    the step (here the NeuS inv_s, so that sigmoid(-alpha d) is about the opacity NeuS gives the ray)."""
    big = torch.finfo(sdf.dtype).max
    d = torch.where(inside > 0, sdf, torch.full_like(sdf, big)).amin(dim=-1)
    keep = ~((mask_gt > 0.5) & (d < 0)) & (d < big)
    if not bool(keep.any()):
        return sdf.sum() * 0.0
    alpha = torch.as_tensor(alpha, dtype=sdf.dtype, device=sdf.device).detach()
    bce = F.binary_cross_entropy_with_logits(-alpha * d[keep], mask_gt[keep].to(sdf.dtype), reduction="sum")
    return bce / alpha / mask_gt.shape[0]


def psnr(rgb: torch.Tensor, rgb_gt: torch.Tensor) -> float:
    mse = ((rgb - rgb_gt) ** 2).mean().clamp_min(1e-10)
    return float(-10.0 * torch.log10(mse))
