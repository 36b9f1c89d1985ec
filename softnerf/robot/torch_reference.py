"""An independent torch (autograd) implementation of gravity potential and cable lengths.

Only used to check the closed-form derivatives of `softnerf.robot.chain` (tests); the solver uses
the numpy version, which is much faster for this small, sequential problem.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from softnerf.robot.chain import BASE_FRAME
from softnerf.robot.rod import RodModel


class Torchified:
    """Torch float64 constants of a RodModel."""

    def __init__(self, rod: RodModel) -> None:
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))
        self.h = t(rod.h)
        self.mass = t(rod.mass)
        self.com_frac = t(rod.com_frac)
        self.eyelet_radius = t(rod.eyelet_radius)
        self.cable_dirs = t(rod.cable_dirs)
        self.base_frame = t(BASE_FRAME)
        self.x0 = t([rod.s_nodes[0], 0.0, 0.0])
        d = t(rod.cable_dirs)
        # fixed eyelet at the clamp end, (C, 3)
        self.clamp_eyelet = self.x0 + rod.clamp_cable_radius * (
            d[:, :1] * self.base_frame[:, 0] + d[:, 1:] * self.base_frame[:, 1]
        )
        self.tip_radius = float(rod.tip_cable_radius)
        self.clamp_len = float(rod.clamp_cable_length)
        self.g = float(rod.gravity)


def _exp_so3(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrices exp(hat(phi)) for phi (N, 3), Rodrigues with series coefficients (smooth at 0)."""
    th2 = (phi * phi).sum(-1)
    # A = sin(t)/t, B = (1-cos t)/t^2 as polynomials in t^2 (Horner), accurate for |t| <= 1.4
    a = torch.full_like(th2, 1.0 / math.factorial(13))
    b = torch.full_like(th2, 1.0 / math.factorial(14))
    for k in range(5, -1, -1):
        a = 1.0 / math.factorial(2 * k + 1) - th2 * a
        b = 1.0 / math.factorial(2 * k + 2) - th2 * b
    zero = torch.zeros_like(th2)
    x, y, z = phi.unbind(-1)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*phi.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=phi.dtype).expand_as(K)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _frames(q: torch.Tensor, c: Torchified) -> torch.Tensor:
    """Link frames R_j (N, 3, 3) from q (N, 4)."""
    rel = _exp_so3(q[:, :3])
    out = []
    R = c.base_frame
    for j in range(rel.shape[0]):
        R = R @ rel[j]
        out.append(R)
    return torch.stack(out)


def _kinematics(q: torch.Tensor, c: Torchified) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Frames (N,3,3), nodes (N+1,3) and link vectors (N,3) of configuration q (N, 4)."""
    R = _frames(q, c)
    vec = R[:, :, 2] * (c.h * (1.0 + q[:, 3]))[:, None]
    nodes = torch.cat([c.x0[None], c.x0[None] + torch.cumsum(vec, 0)])
    return R, nodes, vec


def _geometry_terms(qflat: torch.Tensor, c: Torchified) -> torch.Tensor:
    """[gravity potential, cable lengths...] of the flat configuration vector."""
    q = qflat.reshape(-1, 4)
    R, nodes, vec = _kinematics(q, c)
    com_z = nodes[:-1, 2] + c.com_frac * vec[:, 2]
    e_grav = c.g * (c.mass * com_z).sum()
    d1, d2 = R[:, :, 0], R[:, :, 1]  # (N, 3)
    mids = nodes[:-1] + 0.5 * vec  # (N, 3)
    cd = c.cable_dirs
    off = c.eyelet_radius[None, :, None] * (cd[:, None, :1] * d1[None] + cd[:, None, 1:] * d2[None])
    eyelets = mids[None] + off  # (C, N, 3)
    tip = nodes[-1][None] + c.tip_radius * (cd[:, :1] * d1[-1] + cd[:, 1:] * d2[-1])  # (C, 3)
    path = torch.cat([c.clamp_eyelet[:, None], eyelets, tip[:, None]], dim=1)
    seg = path[:, 1:] - path[:, :-1]
    lengths = c.clamp_len + torch.sqrt((seg * seg).sum(-1)).sum(-1)
    return torch.cat([e_grav[None], lengths])


def gravity_and_lengths(rod: RodModel):
    """A function q (n,) -> [gravity potential, cable lengths...] (torch float64, differentiable)."""
    c = Torchified(rod)
    return lambda q: _geometry_terms(q, c)
