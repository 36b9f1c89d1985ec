"""SoftNeRF's losses of Sec. II-D: colour (Eq. 3), Eikonal (Eq. 7), mask (Eq. 8); the trainer sums them
(Eq. 9). TRBST's silhouette loss is in `softnerf.model.methods.trbst`."""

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


def mask_loss(accumulated: torch.Tensor, mask_gt: torch.Tensor) -> torch.Tensor:
    """Eq. 8: BCE between the accumulated weight O_hat = sum_i T_i alpha_i and the input mask, O_hat
    clamped to (eps, 1 - eps). The clamp has no gradient where it acts, as in the paper."""
    eps = 1e-3
    return F.binary_cross_entropy(accumulated.clamp(eps, 1.0 - eps), mask_gt)


def psnr(rgb: torch.Tensor, rgb_gt: torch.Tensor) -> float:
    mse = ((rgb - rgb_gt) ** 2).mean().clamp_min(1e-10)
    return float(-10.0 * torch.log10(mse))
