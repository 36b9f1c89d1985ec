"""Camera rays in torch (OpenGL convention of transforms.json) and their near/far in the scene box."""

from __future__ import annotations

import torch


def pixel_rays(
    c2w: torch.Tensor, intrinsics: torch.Tensor, pixels: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through pixel centres.

    c2w: (R, 4, 4) camera-to-world with OpenGL axes (+X right, +Y up, the camera looks along -Z);
    intrinsics: (R, 4) = (fx, fy, cx, cy); pixels: (R, 2) = (column, row), integer or float.
    Returns world origins (R, 3) and unit directions (R, 3)."""
    u = pixels[:, 0].to(c2w.dtype) + 0.5
    v = pixels[:, 1].to(c2w.dtype) + 0.5
    fx, fy, cx, cy = intrinsics.unbind(-1)
    d_cam = torch.stack([(u - cx) / fx, -(v - cy) / fy, -torch.ones_like(u)], dim=-1)
    d_world = torch.einsum("rij,rj->ri", c2w[:, :3, :3], d_cam)
    return c2w[:, :3, 3].clone(), d_world / d_world.norm(dim=-1, keepdim=True)


def box_near_far(
    rays_o: torch.Tensor, rays_d: torch.Tensor, box: torch.Tensor, min_near: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab intersection of rays with an axis-aligned box (2, 3). Returns near, far (R,) and a hit mask;
    rays that miss get near = far (no samples contribute)."""
    inv = 1.0 / torch.where(rays_d.abs() < 1e-9, torch.full_like(rays_d, 1e-9), rays_d)
    t0 = (box[0] - rays_o) * inv
    t1 = (box[1] - rays_o) * inv
    near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(min_near)
    far = torch.maximum(t0, t1).amin(dim=-1)
    hit = far > near
    far = torch.where(hit, far, near + 1e-4)
    return near, far, hit
