"""A cable-to-shape map with the mechanics of a tendon-driven continuum robot in it
(`field.backbone_map tendons`): the backbone's arcs are the equilibrium of an elastic rod whose cables
only pull, instead of a free MLP of the cables.

Why: a free MLP from 20 cable settings to arc curvatures memorises them and extrapolates badly; which
cables are taut depends on all the cables at once, so no low-order map fits either
(docs/results/generalization/). The structure that carries this is the rod's (Webster & Jones, IJRR
2010; Rucker & Webster, T-RO 2011): the shape minimises an elastic energy subject to each cable's path
being no longer than its commanded length, with tension >= 0. Linearised per arc, that is a small
quadratic programme whose parameters are a handful of numbers per arc and per cable, learned from the
images like everything else; nothing of the simulator is read.

Per arc k the shape is z_k = (kappa_k, e_k): the curvature vector (2) and the log-stretch (1), the
units of `BackboneWarp.kinematics`. Per cable c, a lever u_c (2; its direction and distance from the
centre line, the same in every arc since the arcs' frames carry no twist) and a reach w_ck >= 0 (how
much of arc k the cable runs through; it ends where w drops to 0). The cable's path shortens by

    s_c(z) = sum_k w_ck (u_c . kappa_k - e_k) = a_c . z                     (bending to its side, squashing)

and the command x_c in [-1, 1] (normalised length; -1 is the shortest) asks for at least
d_c = g_c (o_c - x_c) of it: o_c is where the cable just becomes taut, g_c its gain. The rod's energy
is sum_k |kappa_k - kappa0_k|^2 / (2 b_k) + (e_k - e0_k)^2 / (2 h_k) (b, h: bending and axial
compliance; z0: the unloaded shape, sag included), so

    minimise E(z)  subject to  a_c . z >= d_c  (every cable)
    =>  z = z0 + D A lambda,  D = diag(b_k, b_k, h_k),  A = [a_1 ... a_C],
        lambda = argmin_{lambda >= 0} 1/2 lambda^T Q lambda - q^T lambda,
        Q = A^T D A + tau I,  q = d - A^T z0                                   (tensions, pull-only)

with tau a small cable compliance that keeps the tensions unique when cables are dependent. Q is the
model's and the same for every setting; q is the setting's. The non-negative QP is solved without a
gradient (projected gradient, then its active set corrected until the KKT conditions hold), and lambda
is then the solution of the linear system on that active set, with a gradient: exactly the implicit
gradient of the QP's solution, since the active set is constant near it.

Gravity is not modelled. Each arc's weight bending the arcs before it (its moment about their starts,
a few fixed-point steps of shape -> moment -> QP, the weight learned from zero) was measured and not
kept: on four robots' validation settings it helped two and cost a third as much, and it slowed the step
(docs/results/generalization/README.md). The unloaded shape z0 holds the relaxed trunk's sag.

A free MLP added to the rod as a residual was measured and not kept: it memorises the training
settings again (docs/results/generalization/README.md).
"""

from __future__ import annotations

import math

import torch
from torch import nn

CABLE_COMPLIANCE = 1e-2  # tau, relative to the initial Q's diagonal (the levers start at unit size)
AXIAL_COMPLIANCE = 0.1  # h_k at the start, per b_k = 1: an arc squashes less than it bends
START_BEND = 0.3  # radians: small, as the levers' directions are still a guess
PG_ITERS = 60  # projected-gradient steps before the active set is corrected
KKT_TOL = 1e-7  # relative to |q|: a constraint violated by less counts as met


def _inv_softplus(v: float) -> float:
    return math.log(math.expm1(v))


def nonnegative_qp(Q: torch.Tensor, q: torch.Tensor, iters: int = PG_ITERS) -> torch.Tensor:
    """The active set (B, C) bool of argmin_{lambda >= 0} 1/2 lambda^T Q lambda - q^T lambda, Q (C, C)
    symmetric positive definite, q (B, C). Accelerated projected gradient, then the set itself is
    corrected (drop negative tensions, add violated constraints) until the KKT conditions hold."""
    with torch.no_grad():
        Q, q = Q.detach(), q.detach()
        C = Q.shape[0]
        step = 1.0 / torch.linalg.eigvalsh(Q)[-1]
        lam = (q / torch.diagonal(Q)).clamp_min(0.0)
        y, t = lam, 1.0
        for _ in range(iters):
            new = (y - step * (y @ Q - q)).clamp_min(0.0)
            t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            y = new + ((t - 1.0) / t_next) * (new - lam)
            lam, t = new, t_next
        active = lam > 0
        tol = KKT_TOL * q.abs().amax(dim=1, keepdim=True).clamp_min(1e-12)
        for _ in range(2 * C + 2):
            lam = solve_active(Q, q, active)
            slack = lam @ Q - q  # >= 0 where the cable is slack
            ok = (lam >= -tol) & (active | (slack >= -tol))
            if bool(ok.all()):
                break
            active = (active & (lam > 0)) | (~active & (slack < -tol))
        return active


def solve_active(Q: torch.Tensor, q: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """lambda (B, C): Q_SS lambda_S = q_S on each row's active set S, 0 elsewhere (differentiable)."""
    a = active.to(Q.dtype)
    M = Q * (a[:, :, None] * a[:, None, :]) + torch.diag_embed(1.0 - a)
    return torch.linalg.solve(M, (q * a)[..., None])[..., 0] * a


class TendonMap(nn.Module):
    """Normalised cable lengths (B, C) -> per arc (B, S, 3): curvature vector and raw log-stretch, the
    rod's equilibrium (module docstring). It starts with the cables evenly spread around the centre
    line at unit lever, reaching through every arc, taut from mid-range, and bending the trunk a little."""

    def __init__(self, num_cables: int, segments: int):
        super().__init__()
        C, S = num_cables, segments
        angles = 2.0 * math.pi * torch.arange(C, dtype=torch.float32) / C
        self.lever = nn.Parameter(torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1))  # u (C, 2)
        self.raw_reach = nn.Parameter(torch.full((C, S), _inv_softplus(1.0)))  # w = softplus(raw)
        self.taut_at = nn.Parameter(torch.zeros(C))  # o
        # g: a full pull bends the trunk by about START_BEND radians to begin with, whatever S
        self.log_gain = nn.Parameter(torch.full((C,), math.log(START_BEND * S * (1.0 + AXIAL_COMPLIANCE))))
        self.log_bend = nn.Parameter(torch.zeros(S))  # b
        self.log_axial = nn.Parameter(torch.full((S,), math.log(AXIAL_COMPLIANCE)))  # h
        self.unloaded = nn.Parameter(torch.zeros(S, 3))  # z0

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # saved while gravity was an option: its weights, unused with gravity off (the config refuses on)
        state_dict.pop(prefix + "sag", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def levers(self) -> torch.Tensor:
        """A^T (C, S * 3): each cable's path shortening per unit of each arc's shape."""
        w = nn.functional.softplus(self.raw_reach)  # (C, S)
        u = self.lever[:, None, :].expand(-1, w.shape[1], -1)  # (C, S, 2)
        return torch.cat([w[..., None] * u, -w[..., None]], dim=-1).reshape(w.shape[0], -1)

    def compliance(self) -> torch.Tensor:
        """diag(D) (S * 3,)."""
        b, h = self.log_bend.exp(), self.log_axial.exp()
        return torch.stack([b, b, h], dim=-1).reshape(-1)

    def tensions(self, cables_normalized: torch.Tensor) -> torch.Tensor:
        """lambda (B, C) >= 0: each cable's tension at these commands."""
        At, D = self.levers(), self.compliance()
        Q = (At * D) @ At.t()
        Q = Q + CABLE_COMPLIANCE * torch.eye(Q.shape[0], dtype=Q.dtype, device=Q.device)
        d = self.log_gain.exp() * (self.taut_at - cables_normalized)
        q = d - self.unloaded.reshape(-1) @ At.t()
        return solve_active(Q, q, nonnegative_qp(Q, q))

    def forward(self, cables_normalized: torch.Tensor) -> torch.Tensor:
        """(B, C) -> (B, S, 3)."""
        At, D, z0 = self.levers(), self.compliance(), self.unloaded.reshape(-1)
        z = z0 + (self.tensions(cables_normalized) @ At) * D
        return z.view(cables_normalized.shape[0], -1, 3)
