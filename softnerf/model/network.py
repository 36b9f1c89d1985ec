"""The trainable network: scene normalisation + a field (SoftNeRF or TRBST) + its renderer.

Rays and points come in metres (world frame of the dataset); everything inside runs in the normalised
scene frame, and SDF values come back in metres.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from softnerf.config import Config
from softnerf.model.fields import KinematicSDFField, SceneNormalization, TRBSTField
from softnerf.render.neus import (
    RenderOutput,
    render_neus,
    sample_along_rays,
    section_alpha,
    transmittance_weights,
)
from softnerf.render.occupancy import render_occupancy
from softnerf.render.rays import box_near_far


class SelfModelNet(nn.Module):
    def __init__(self, cfg: Config, scene_box: np.ndarray, cable_length_range: np.ndarray):
        super().__init__()
        self.cfg = cfg
        self.norm = SceneNormalization(scene_box, cable_length_range)
        num_cables = self.norm.num_cables
        if cfg.method == "softnerf":
            self.field: nn.Module = KinematicSDFField(cfg.field, num_cables)
        elif cfg.method == "trbst":
            self.field = TRBSTField(cfg.trbst, num_cables)
        else:
            raise ValueError(f"config.method: unknown method {cfg.method!r} (softnerf or trbst)")
        self.background = nn.Parameter(torch.full((3,), 0.5))  # learned background colour (logit space)

    @property
    def method(self) -> str:
        return self.cfg.method

    @property
    def num_cables(self) -> int:
        return self.norm.num_cables

    def kinematic_features(self, cable_lengths: torch.Tensor) -> torch.Tensor:
        """(B, C) cable lengths in metres -> F_k (B, K)."""
        if cable_lengths.shape[-1] != self.num_cables:
            raise ValueError(
                f"cable_lengths: the model has {self.num_cables} cables, got {cable_lengths.shape[-1]} values"
            )
        return self.field.kinematic_features(self.norm.cables(cable_lengths))

    def _inside_box(self, x: torch.Tensor) -> torch.Tensor:
        box = self.norm.box_normalized()
        return ((x >= box[0]) & (x <= box[1])).all(dim=-1)

    def sdf_normalized(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """SDF in the normalised frame; for TRBST `threshold - occupancy` (a level function)."""
        if self.method == "softnerf":
            return self.field.sdf(x, f_k)
        return self.cfg.trbst.occupancy_threshold - self.field.occupancy(x, f_k)

    def sdf(self, points: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """points (P, 3) metres, f_k (B, K) -> (B, P), metres for SoftNeRF."""
        B, P = f_k.shape[0], points.shape[0]
        x = self.norm.points(points)
        xs = x[None].expand(B, P, 3).reshape(-1, 3)
        fk = f_k[:, None, :].expand(B, P, f_k.shape[-1]).reshape(B * P, -1)
        out = self.sdf_normalized(xs, fk).reshape(B, P)
        return out * self.norm.scale if self.method == "softnerf" else out

    def near_far(
        self, o: torch.Tensor, d: torch.Tensor, box_margin: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Near/far of normalised rays in the scene box grown by `box_margin` of its size per side."""
        box = self.norm.box_normalized()
        margin = (box[1] - box[0]) * box_margin
        near, far, _ = box_near_far(o, d, torch.stack([box[0] - margin, box[1] + margin]))
        return near, far

    def render_rays(
        self,
        rays_o: torch.Tensor,
        rays_d: torch.Tensor,
        f_k: torch.Tensor,
        training: bool,
        cos_anneal_ratio: float = 1.0,
        gradient: str = "analytic",
        fd_eps: float = 1e-3,
        render_cfg=None,
    ) -> RenderOutput:
        """Render rays (metres, world frame); f_k: (R, K) kinematic features per ray."""
        rcfg = render_cfg or self.cfg.render
        o = self.norm.points(rays_o)
        near, far = self.near_far(o, rays_d, rcfg.box_margin)
        if self.method == "trbst":
            return render_occupancy(
                lambda x, idx: self.field.raw(x, f_k[idx]),
                o, rays_d, near, far, rcfg.n_uniform, training, self._inside_box, self.field.density,
            )  # fmt: skip

        field: KinematicSDFField = self.field  # type: ignore[assignment]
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
            torch.sigmoid(self.background), self._inside_box,
        )  # fmt: skip

    @torch.no_grad()
    def render_mask(
        self, rays_o: torch.Tensor, rays_d: torch.Tensor, f_k: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The rendered mask (R,) and depth (R,) in metres of rays (metres, world frame) with no colour and
        no gradients: SoftNeRF's accumulated weight (Eq. 1, 6 on the SDF at the section ends of the
        hierarchical samples), TRBST's pixel value. f_k: (R, K) or (1, K). No SDF gradients and
        no colour decoder, but the SDF-only sample search is the same as `render_rays`' and dominates:
        1.2-1.4x faster measured (`fast` preset, 10k rays). The error maps, evaluation and damage
        detection use it."""
        fk = f_k.expand(rays_o.shape[0], -1)
        if self.method == "trbst":
            out = self.render_rays(rays_o, rays_d, fk, training=False)
            return out.mask.clamp(0, 1), out.depth * self.norm.scale
        o = self.norm.points(rays_o)
        near, far = self.near_far(o, rays_d, self.cfg.render.box_margin)
        field: KinematicSDFField = self.field  # type: ignore[assignment]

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
