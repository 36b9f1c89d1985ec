"""The NeuS renderer against an analytic sphere, and the rays against a known camera."""

import math

import torch

from softnerf.config import RenderConfig
from softnerf.model.losses import eikonal_loss
from softnerf.render.neus import render_neus, sample_along_rays
from softnerf.render.rays import box_near_far, pixel_rays

R = 0.5


def _orthographic_rays(n=41, extent=0.8):
    xs = torch.linspace(-extent, extent, n)
    X, Y = torch.meshgrid(xs, xs, indexing="xy")
    o = torch.stack([X.flatten(), Y.flatten(), torch.full((n * n,), 3.0)], -1)
    d = torch.tensor([0.0, 0.0, -1.0]).expand_as(o).contiguous()
    return o, d, (X.flatten() ** 2 + Y.flatten() ** 2).sqrt()


def _sphere_sdf_color(x, dirs, idx):
    x = x.detach().requires_grad_(True)
    s = x.norm(dim=-1) - R
    (g,) = torch.autograd.grad(s.sum(), x)
    return s.detach(), torch.full_like(x, 0.8), g


def _render_sphere(inv_s=2000.0, cfg=None):
    o, d, rr = _orthographic_rays()
    box = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
    near, far, hit = box_near_far(o, d, box)
    assert hit.all()
    cfg = cfg or RenderConfig()
    z = sample_along_rays(lambda x, idx: x.norm(dim=-1) - R, o, d, near, far, cfg, training=False)
    out = render_neus(
        _sphere_sdf_color, o, d, z, far, torch.tensor(inv_s), 1.0, torch.zeros(3),
        lambda x: torch.ones(x.shape[0], dtype=torch.bool),
    )  # fmt: skip
    return out, rr, o


def test_sphere_silhouette_weights_and_depth():
    out, rr, o = _render_sphere()
    hit, miss = rr < R - 0.03, rr > R + 0.03
    assert torch.allclose(out.mask[hit], torch.ones_like(out.mask[hit]), atol=0.01)
    assert out.mask[miss].max() < 0.01
    true_depth = 3.0 - torch.sqrt((R**2 - rr[hit] ** 2).clamp_min(0))
    assert (out.depth[hit] - true_depth).abs().max() < 0.01
    # colour: the sphere's colour where it is hit, the (black) background elsewhere
    assert torch.allclose(out.rgb[hit], torch.full_like(out.rgb[hit], 0.8), atol=0.01)
    assert out.rgb[miss].max() < 0.01


def test_importance_samples_concentrate_at_the_surface():
    o, d, rr = _orthographic_rays(n=5, extent=0.1)
    near, far, _ = box_near_far(o, d, torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
    cfg = RenderConfig(n_uniform=64, n_importance=64, up_sample_steps=4)
    z = sample_along_rays(lambda x, idx: x.norm(dim=-1) - R, o, d, near, far, cfg, training=False)
    assert z.shape == (25, 128)
    assert bool((z[:, 1:] >= z[:, :-1]).all())
    surface = 3.0 - torch.sqrt(R**2 - rr**2)
    close = ((z - surface[:, None]).abs() < 0.02).sum(dim=1)
    assert bool((close >= 40).all())  # most importance samples sit within 2 cm of the hit


def test_eikonal_of_exact_sdf_is_zero():
    x = torch.randn(1000, 3).requires_grad_(True)
    s = x.norm(dim=-1) - R
    (g,) = torch.autograd.grad(s.sum(), x)
    assert eikonal_loss(g, torch.ones(1000)) < 1e-8
    assert eikonal_loss(2 * g, torch.ones(1000)) > 0.9  # a scaled field is penalised


def test_pixel_rays_pinhole_opengl():
    # camera at (0, 0, 2) looking along -Z (identity rotation in the OpenGL convention)
    c2w = torch.eye(4)
    c2w[2, 3] = 2.0
    fx = fy = 100.0
    cx, cy = 32.0, 24.0
    K = torch.tensor([[fx, fy, cx, cy]])
    # the pixel whose centre is the principal point looks straight ahead
    o, d = pixel_rays(c2w[None], K, torch.tensor([[cx - 0.5, cy - 0.5]]))
    assert torch.allclose(d, torch.tensor([[0.0, 0.0, -1.0]]), atol=1e-6)
    # a pixel 10 columns right and 20 rows down: +X right, +Y up in the image
    o, d = pixel_rays(c2w[None], K, torch.tensor([[cx - 0.5 + 10, cy - 0.5 + 20]]))
    expected = torch.tensor([0.1, -0.2, -1.0])
    assert torch.allclose(d[0], expected / expected.norm(), atol=1e-6)
    assert torch.allclose(o[0], torch.tensor([0.0, 0.0, 2.0]))
    # where that ray meets the plane z = 0: (0.2, -0.4)
    t = 2.0 / -d[0, 2]
    assert torch.allclose((o[0] + t * d[0])[:2], torch.tensor([0.2, -0.4]), atol=1e-5)


def test_box_near_far():
    o = torch.tensor([[-3.0, 0.0, 0.0], [-3.0, 5.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    near, far, hit = box_near_far(o, d, torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
    assert hit.tolist() == [True, False]
    assert math.isclose(float(near[0]), 2.0, abs_tol=1e-6) and math.isclose(float(far[0]), 4.0, abs_tol=1e-6)


def test_clearance_bounds_the_distance_of_a_ray_to_a_sphere():
    """A ray passing a unit sphere's centre at distance d (exact SDF |x| - 1): the bound from the samples
    never exceeds the true closest approach d - 1, and is within half a section of it."""
    from softnerf.render.neus import clearance, sdf_at, uniform_distances

    d = torch.tensor([1.05, 1.3, 2.0, 0.5])  # the last ray enters the sphere
    rays_o = torch.stack([torch.full_like(d, -3.0), d, torch.zeros_like(d)], dim=-1)
    rays_d = torch.tensor([[1.0, 0.0, 0.0]]).expand(4, 3)
    near, far = torch.zeros(4), torch.full((4,), 6.0)
    z = uniform_distances(near, far, 25)
    sdf = sdf_at(lambda x, i: x.norm(dim=-1) - 1.0, rays_o, rays_d, z)
    bound = clearance(z, sdf)
    section = 6.0 / 24
    assert torch.all(bound <= d - 1.0 + 1e-6)
    assert torch.all(bound >= d - 1.0 - section / 2 - 1e-6)
