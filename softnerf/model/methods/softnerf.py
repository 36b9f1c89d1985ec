"""SoftNeRF: the kinematic-aware SDF hash grid (Sec. II-B) rendered with NeuS (Sec. II-A), trained with
the colour, Eikonal and mask losses (Eq. 3, 7, 8, summed by Eq. 9). Its surface is the SDF's zero level."""

from __future__ import annotations

import torch
from torch import nn

from softnerf.config import RenderConfig, TrainConfig
from softnerf.model.fields import KinematicSDFField
from softnerf.model.losses import color_loss, eikonal_loss, mask_loss
from softnerf.model.methods.base import Losses, SelfModelNet
from softnerf.render.neus import (
    RenderOutput,
    render_neus,
    sample_along_rays,
    section_alpha,
    transmittance_weights,
)


class SoftNeRF(SelfModelNet):
    name = "softnerf"
    field: KinematicSDFField

    def make_field(self) -> nn.Module:
        return KinematicSDFField(self.cfg.field, self.norm.num_cables)

    def initialize(self) -> None:
        self.field.fit_initial_sphere(self.cfg.field.init_fit_steps)

    @property
    def hash_grid(self) -> nn.Module:
        return self.field.hash_grid

    def sharpness(self) -> float:
        return float(self.field.inv_s().detach())

    def sdf_normalized(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        return self.field.sdf(x, f_k)

    def render_rays(
        self,
        rays_o: torch.Tensor,
        rays_d: torch.Tensor,
        f_k: torch.Tensor,
        training: bool,
        cos_anneal_ratio: float = 1.0,
        gradient: str = "analytic",
        fd_eps: float = 1e-3,
        render_cfg: RenderConfig | None = None,
    ) -> RenderOutput:
        rcfg = render_cfg or self.cfg.render
        o = self.norm.points(rays_o)
        near, far = self.near_far(o, rays_d, rcfg.box_margin)
        field = self.field
        z = sample_along_rays(lambda x, idx: field.sdf(x, f_k[idx]), o, rays_d, near, far, rcfg, training)
        create_graph = training and torch.is_grad_enabled()

        def sdf_color(x: torch.Tensor, dirs: torch.Tensor, idx: torch.Tensor):
            fk = f_k[idx]
            if gradient == "finite_difference":
                sdf, h = field.sdf_and_features(x, fk)
                offsets = torch.eye(3, device=x.device, dtype=x.dtype) * fd_eps
                grads = [
                    (field.sdf(x + offsets[i], fk) - field.sdf(x - offsets[i], fk)) / (2 * fd_eps)
                    for i in range(3)
                ]
                grad = torch.stack(grads, dim=-1)
            else:
                with torch.enable_grad():
                    x = x if x.requires_grad else x.detach().requires_grad_(True)
                    sdf, h = field.sdf_and_features(x, fk)
                    (grad,) = torch.autograd.grad(sdf.sum(), x, create_graph=create_graph)
                if not create_graph:
                    sdf, h, grad = sdf.detach(), h.detach(), grad.detach()
            return sdf, field.color(x, dirs, h), grad

        return render_neus(
            sdf_color, o, rays_d, z, far, field.inv_s(), cos_anneal_ratio,
            torch.sigmoid(self.background), self.inside_box,
        )  # fmt: skip

    @torch.no_grad()
    def render_mask(
        self, rays_o: torch.Tensor, rays_d: torch.Tensor, f_k: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The accumulated weight (Eq. 1, 6) on the SDF at the section ends of the hierarchical samples."""
        fk = f_k.expand(rays_o.shape[0], -1)
        o = self.norm.points(rays_o)
        near, far = self.near_far(o, rays_d, self.cfg.render.box_margin)
        field = self.field

        def sdf_fn(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
            return field.sdf(x, fk[idx])

        z = sample_along_rays(sdf_fn, o, rays_d, near, far, self.cfg.render, training=False)
        R, S = z.shape
        pts = o[:, None, :] + rays_d[:, None, :] * z[..., None]
        sdf = sdf_fn(pts.reshape(-1, 3), torch.arange(R, device=o.device).repeat_interleave(S)).reshape(R, S)
        weights = transmittance_weights(section_alpha(sdf[:, :-1], sdf[:, 1:], field.inv_s()))
        mask = weights.sum(dim=-1)
        mid = 0.5 * (z[:, :-1] + z[:, 1:])
        depth = (weights * mid).sum(dim=-1) / mask.clamp_min(1e-6)
        return mask.clamp(0, 1), depth * self.norm.scale

    def losses(self, out: RenderOutput, batch: dict[str, torch.Tensor], train: TrainConfig) -> Losses:
        weight = batch["mask"] if train.color_loss_in_mask_only else None
        return {
            "color": (train.w_color, color_loss(out.rgb, batch["rgb"], weight)),  # Eq. 3
            "eikonal": (train.w_eikonal, eikonal_loss(out.gradients, out.inside)),  # Eq. 7
            "mask": (train.w_mask, mask_loss(out.mask, batch["mask"])),  # Eq. 8
        }  # summed by the trainer: Eq. 9
