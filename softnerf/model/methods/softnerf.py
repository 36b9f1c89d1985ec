"""SoftNeRF: the kinematic-aware SDF hash grid (Sec. II-B) rendered with NeuS (Sec. II-A), trained with
the colour, Eikonal and mask losses (Eq. 3, 7, 8, summed by Eq. 9). Its surface is the SDF's zero level."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
from torch import Tensor, nn

from softnerf.config import RenderConfig, TrainConfig
from softnerf.model.fields import KinematicSDFField
from softnerf.model.losses import color_loss, eikonal_loss, mask_loss
from softnerf.model.methods.base import Losses, RayOptions, SelfModelNet
from softnerf.render.neus import (
    RenderOutput,
    clearance,
    render_neus,
    sample_along_rays,
    sdf_at,
    search_samples,
    section_weights,
    uniform_distances,
)
from softnerf.render.rays import box_near_far

# sections whose weight is below this are left out of the colour sum at inference (invisible)
VISIBLE_WEIGHT = 1e-4
# the bound on the SDF's gradient norm that inference assumes when it skips empty space (an exact SDF
# has 1; the Eikonal term keeps a trained one near it)
LIPSCHITZ = 1.5


class SoftNeRF(SelfModelNet):
    name = "softnerf"
    field: KinematicSDFField
    has_colors = True

    def color_at(self, x: Tensor, view_dirs: Tensor, f_k: Tensor) -> Tensor:
        """Eq. 5 at points x: c = D_gamma(x, v, h), h from the SDF decoder (Eq. 4)."""
        _, h = self.field.sdf_and_features(x, f_k)
        return self.field.color(x, view_dirs, h)

    def make_field(self) -> nn.Module:
        return KinematicSDFField(self.cfg.field, self.norm.num_cables)

    def initialize(self) -> None:
        self.field.fit_initial_sphere(self.cfg.field.init_fit_steps)

    def param_groups(self, train: TrainConfig) -> list[dict[str, Any]]:
        """The MLPs (and background) at `lr_mlp`; the hash grid at `lr` with Adam's eps 1e-15 (Instant
        NGP's); the backbone warp and the NeuS sharpness at their own rates where set."""
        named = list(self.named_parameters())
        grid = [p for n, p in named if n.startswith("field.hash_grid.")]
        backbone = [p for n, p in named if n.startswith("field.backbone.")] if train.lr_backbone else []
        variance = [p for n, p in named if n == "field.variance"] if train.lr_variance else []
        own = {id(p) for p in (*grid, *backbone, *variance)}
        groups = [{"params": [p for _, p in named if id(p) not in own], "base_lr": train.lr_mlp}]
        if grid:
            groups.append({"params": grid, "base_lr": train.lr, "eps": 1e-15})
        for params, lr in ((backbone, train.lr_backbone), (variance, train.lr_variance)):
            if params:
                groups.append({"params": params, "base_lr": lr})
        return groups

    @property
    def hash_grid(self) -> nn.Module:
        return self.field.hash_grid

    def sharpness(self) -> float:
        return float(self.field.inv_s().detach())

    def sdf_normalized(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        return self.field.sdf(x, f_k)

    def render_rays(
        self, rays_o: Tensor, rays_d: Tensor, f_k: Tensor, training: bool, options: RayOptions | None = None
    ) -> RenderOutput:
        rcfg, opt = self.cfg.render, options or RayOptions()
        o = self.norm.points(rays_o)
        near, far = self.near_far(o, rays_d, rcfg.box_margin)
        field = self.field
        z = sample_along_rays(lambda x, idx: field.sdf(x, f_k[idx]), o, rays_d, near, far, rcfg, training)
        create_graph = training and torch.is_grad_enabled()

        def sdf_color(x: torch.Tensor, dirs: torch.Tensor, idx: torch.Tensor):
            fk = f_k[idx]
            with torch.enable_grad():  # the SDF's gradient, analytic (double backward for the Eikonal term)
                x = x if x.requires_grad else x.detach().requires_grad_(True)
                sdf, h = field.sdf_and_features(x, fk)
                (grad,) = torch.autograd.grad(sdf.sum(), x, create_graph=create_graph)
            if not create_graph:
                sdf, h, grad = sdf.detach(), h.detach(), grad.detach()
            return sdf, field.color(x, dirs, h), grad

        return render_neus(
            sdf_color, o, rays_d, z, far, field.inv_s(), opt.cos_anneal_ratio,
            torch.sigmoid(self.background), self.inside_box,
        )  # fmt: skip

    @torch.no_grad()
    def render_inference(
        self, rays_o: Tensor, rays_d: Tensor, f_k: Tensor, with_rgb: bool = True, box: Tensor | None = None
    ) -> dict[str, Tensor]:
        """Eq. 1, 2, 6 on the SDF at the ends of the sections between the search's samples (uniform and
        importance, `search_samples`), so no SDF gradient is needed; the colour decoder runs only at
        the midpoints of sections with a visible weight. Empty space is skipped: a ray whose uniform
        samples, first every `stride`-th of them, then all, keep it farther from the surface than the
        renderer's blur (8 / inv_s, times `LIPSCHITZ`; `clearance`) is rendered from those samples
        alone, without the rest or the importance steps."""
        R, field = rays_o.shape[0], self.field
        o = self.norm.points(rays_o)
        box = self.render_box(self.cfg.render.box_margin) if box is None else box
        near, far, hit = box_near_far(o, rays_d, box)
        hit &= bool((box[0] <= box[1]).all())  # an empty bound: no surface for these cables
        background = torch.sigmoid(self.background)
        mask = torch.zeros(R, device=o.device)
        depth = torch.zeros(R, device=o.device)
        rgb = background.expand(R, 3).clone() if with_rgb else None
        inv_s = field.inv_s()

        def composite(rays: Tensor, z: Tensor, sdf: Tensor) -> None:
            if not rays.numel():
                return
            weights = section_weights(sdf, inv_s)
            acc = weights.sum(dim=-1)
            mid = 0.5 * (z[:, :-1] + z[:, 1:])
            mask[rays] = acc.clamp(0.0, 1.0)
            depth[rays] = (weights * mid).sum(dim=-1) / acc.clamp_min(1e-6) * self.norm.scale
            if rgb is not None:
                color = torch.zeros(rays.numel(), 3, device=o.device)
                r, s = (weights > VISIBLE_WEIGHT).nonzero(as_tuple=True)
                if r.numel():
                    ray = rays[r]
                    pts = o[ray] + rays_d[ray] * mid[r, s, None]
                    color.index_add_(0, r, weights[r, s, None] * self.color_at(pts, rays_d[ray], fk_of(ray)))
                rgb[rays] = color + (1.0 - acc)[:, None] * background

        def fk_of(ray: Tensor) -> Tensor:  # F_k of each point's ray; one shared row stays one row
            return f_k.expand(ray.shape[0], -1) if f_k.shape[0] == 1 else f_k[ray]

        rays = hit.nonzero()[:, 0]
        if rays.numel():
            cfg = self.search_config(box)
            n = cfg.n_uniform
            reach = LIPSCHITZ * 8.0 / inv_s

            def sdf_of(rays: Tensor):  # the field along these rays: (points, ray index) -> SDF
                return lambda x, i: field.sdf(x, fk_of(rays[i]))

            def field_at(rays: Tensor, z: Tensor, columns: Tensor) -> Tensor:  # the SDF at z[:, columns]
                return sdf_at(sdf_of(rays), o[rays], rays_d[rays], z[:, columns])

            # Every `stride`-th uniform sample first: the rays it keeps clear of the surface are done.
            stride = next(k for k in (4, 3, 2, 1) if (n - 1) % k == 0)
            z = uniform_distances(near[rays], far[rays], n)
            coarse = torch.zeros(n, dtype=torch.bool, device=o.device)
            coarse[::stride] = True
            sdf = torch.empty_like(z)
            sdf[:, coarse] = field_at(rays, z, coarse)
            close = clearance(z[:, coarse], sdf[:, coarse]) < reach
            composite(rays[~close], z[~close][:, coarse], sdf[~close][:, coarse])
            rays, z, sdf = rays[close], z[close], sdf[close]
            if rays.numel() and stride > 1:  # the other uniform samples of the rest
                sdf[:, ~coarse] = field_at(rays, z, ~coarse)
                close = clearance(z, sdf) < reach
                composite(rays[~close], z[~close], sdf[~close])
                rays, z, sdf = rays[close], z[close], sdf[close]
            if rays.numel():  # the NeuS importance steps where the surface may be
                z, sdf = search_samples(
                    sdf_of(rays), o[rays], rays_d[rays], near[rays], far[rays], cfg, uniform=(z, sdf)
                )
                composite(rays, z, sdf)
        out = {"mask": mask, "depth": depth}
        if rgb is not None:
            out["rgb"] = rgb
        return out

    def search_config(self, box: torch.Tensor) -> RenderConfig:
        """The render config with as many uniform samples across `box` as the configured number gives
        across the whole render box (so a bound keeps the sample spacing; at least 16)."""
        cfg = self.cfg.render
        full = self.render_box(cfg.box_margin)
        share = float((box[1] - box[0]).clamp_min(0).norm() / (full[1] - full[0]).norm())
        return dataclasses.replace(
            cfg, n_uniform=max(16, min(cfg.n_uniform, math.ceil(cfg.n_uniform * share)))
        )

    @torch.no_grad()
    def surface_bound(self, f_k: torch.Tensor, resolution: int = 24) -> torch.Tensor:
        """The box of the cells of a `resolution`^3 grid over the render box whose centre lies within
        one cell diagonal of the surface, or inside, or within the reach of the renderer's blur
        (8 / inv_s, where the section opacity has faded to ~3e-4), grown by one cell. An empty box
        (min > max) where the field is positive everywhere."""
        box = self.render_box(self.cfg.render.box_margin)
        cell = (box[1] - box[0]) / resolution
        axes = [box[0, i] + cell[i] * (torch.arange(resolution, device=box.device) + 0.5) for i in range(3)]
        centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        sdf = self.field.sdf(centres, f_k.expand(centres.shape[0], -1))
        reach = torch.maximum(cell.norm(), 8.0 / self.field.inv_s())
        near = centres[sdf < reach]
        if near.shape[0] == 0:
            return torch.stack([box[1], box[0]])
        return torch.stack([torch.maximum(near.min(0).values - cell, box[0]),
                            torch.minimum(near.max(0).values + cell, box[1])])  # fmt: skip

    def losses(self, out: RenderOutput, batch: dict[str, torch.Tensor], train: TrainConfig) -> Losses:
        weight = batch["mask"] if train.color_loss_in_mask_only else None
        terms = {
            "color": (train.w_color, color_loss(out.rgb, batch["rgb"], weight)),  # Eq. 3
            "eikonal": (train.w_eikonal, eikonal_loss(out.gradients, out.inside)),  # Eq. 7
            "mask": (train.w_mask, mask_loss(out.mask, batch["mask"])),  # Eq. 8
        }  # summed by the trainer: Eq. 9
        return terms
