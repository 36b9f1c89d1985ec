"""A cable-conditioned backbone warp: each point is unbent along a learned centre line into a straight,
canonical trunk before the grid sees it (`field.backbone`).

The centre line is a chain of S constant-curvature arcs, the piecewise-constant-curvature model of
continuum robots (Webster & Jones, IJRR 2010). A map from the normalised cable lengths gives each
arc's curvature vector (kappa_u, kappa_v) in its own normal plane and its stretch (bounded,
`bounded_log_stretch`): an MLP, or the rod's mechanics (model.tendon, `field.backbone_map tendons`).
Arcs carry their frame without twist, so arc k's frame at arclength s is
R_k exp(s [omega_k]x), omega_k = (-kappa_v, kappa_u, 0), and its point is R_k (kappa s^2 B(theta),
s A(theta)) with theta = |kappa| s, A = sin(theta) / theta, B = (1 - cos(theta)) / theta^2 (Rodrigues).

A point x is unbent by its nearest arc. In the arc's start frame, y = R_k^T (x - P_k), the nearest
point of the arc's circle lies at s* = atan2(|kappa| y_3, 1 - kappa . y) / |kappa|, clipped to
[0, l_k]. The offset d = R(s*)^T (y - c(s*)) in the frame there becomes the canonical point
p_0 + R_0 (d_1, d_2, S_k + (s* + d_3) l0_k / l_k): the same offset from a straight centre line along the
base frame, at the rest arclength. A point far from the body stays far from it, and with zero
curvature and no stretch the warp is the identity, which is where training starts.

Every function of theta is written in theta^2 with series near zero, so the warp and its first and
second derivatives (the Eikonal term) are finite at a straight trunk.

The base pose and the rest length start from `backbone_from_hulls`: the visual hulls of the training
masks (`carve_hulls`), whose least-moving part is the clamped base. They are learned from there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from softnerf.data.cameras import Camera
from softnerf.model.tendon import TendonMap

_SMALL = 1e-4  # below this theta^2 (or t^2), the series
# An arc stretches or shrinks by at most MAX_STRETCH: unbounded, an arc the masks hardly constrain (past
# the tip) can drift until the chain overflows. The log-stretch is the MLP's output itself up to
# FREE_LOG_STRETCH (the stretches a fit uses, with the rest lengths learned too, stay within it) and
# saturates smoothly beyond.
MAX_STRETCH = 100.0
FREE_LOG_STRETCH = 1.0


def bounded_log_stretch(raw: torch.Tensor) -> torch.Tensor:
    """The MLP's raw stretch output -> log-stretch in (-log MAX_STRETCH, log MAX_STRETCH): raw itself
    where |raw| <= FREE_LOG_STRETCH, then a tanh with the same slope at the joint (C1)."""
    free, room = FREE_LOG_STRETCH, math.log(MAX_STRETCH) - FREE_LOG_STRETCH
    past = (raw.abs() - free).clamp_min(0.0)
    return torch.where(raw.abs() <= free, raw, raw.sign() * (free + room * torch.tanh(past / room)))


def _sinc(theta2: torch.Tensor) -> torch.Tensor:
    """sin(theta) / theta as a function of theta^2."""
    small = theta2 < _SMALL
    safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe.sqrt()
    return torch.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, torch.sin(theta) / theta)


def _versinc(theta2: torch.Tensor) -> torch.Tensor:
    """(1 - cos(theta)) / theta^2 = sinc(theta / 2)^2 / 2, without the cancellation of 1 - cos."""
    return 0.5 * _sinc(theta2 / 4.0) ** 2


def _atanc(t2: torch.Tensor) -> torch.Tensor:
    """atan(t) / t as a function of t^2."""
    small = t2 < _SMALL
    safe = torch.where(small, torch.ones_like(t2), t2)
    t = safe.sqrt()
    return torch.where(small, 1.0 - t2 / 3.0 + t2 * t2 / 5.0, torch.atan(t) / t)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a1, a2, a3 = a.unbind(-1)
    b1, b2, b3 = b.unbind(-1)
    return torch.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1], dim=-1)


def rotate(omega: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """exp([omega]x) v by Rodrigues' formula: v + A omega x v + B omega x (omega x v)."""
    theta2 = (omega * omega).sum(-1, keepdim=True)
    w_v = _cross(omega, v)
    return v + _sinc(theta2) * w_v + _versinc(theta2) * _cross(omega, w_v)


def rotation_matrix(omega: torch.Tensor) -> torch.Tensor:
    """exp([omega]x) as a (..., 3, 3) matrix (columns: the rotated axes)."""
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(*omega.shape[:-1], 3, 3)
    cols = [rotate(omega, eye[..., :, j]) for j in range(3)]
    return torch.stack(cols, dim=-1)


def arc_point(kappa: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The point (..., 3) and the frame's rotation vector (..., 3) at arclength s (...,) of an arc of
    curvature vector kappa (..., 2), both in the arc's start frame."""
    ku, kv = kappa.unbind(-1)
    theta2 = (ku * ku + kv * kv) * s * s
    b = s * s * _versinc(theta2)
    point = torch.stack([ku * b, kv * b, s * _sinc(theta2)], dim=-1)
    omega = torch.stack([-kv * s, ku * s, torch.zeros_like(s)], dim=-1)
    return point, omega


class BackboneWarp(nn.Module):
    """x -> x_c, the unbent point, given each point's backbone (`kinematics`' rows, one per cable
    setting). Works in the normalised scene frame; see the module docstring for the equations."""

    ROW = 15  # per arc: start point (3), start frame (9, row-major), curvature (2), length (1)

    def __init__(self, mlp: nn.Sequential | None, segments: int, tendons: TendonMap | None = None):
        """The cables' map to the arcs, one of: mlp, normalised cable lengths (C) -> 3 S numbers (each
        arc's curvature vector and log-stretch), its last layer zeroed here so that the warp starts as
        the identity; tendons, the rod's equilibrium (model.tendon)."""
        super().__init__()
        if (mlp is None) == (tendons is None):
            raise ValueError("the backbone maps the cables to its arcs by an MLP or by tendons: give one")
        self.segments = segments
        self.mlp = mlp
        self.tendons = tendons
        if mlp is not None:
            last = [m for m in mlp if isinstance(m, nn.Linear)][-1]
            if last.out_features != 3 * segments:
                raise ValueError(
                    f"the backbone MLP must output 3 * {segments} numbers, not {last.out_features}"
                )
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        # the base pose: p_0 and R_0 = R_init exp([r]x); the rest length of each arc, log-parametrised
        self.register_buffer("base_init", torch.zeros(3))
        self.register_buffer("rotation_init", torch.eye(3))
        self.base_offset = nn.Parameter(torch.zeros(3))
        self.base_rotation = nn.Parameter(torch.zeros(3))
        self.log_rest_lengths = nn.Parameter(torch.full((segments,), math.log(2.0 / segments)))

    @torch.no_grad()
    def place(self, base: np.ndarray, axis: np.ndarray, length: float) -> None:
        """Start the backbone at `base` along `axis` with a rest length `length` (normalised frame)."""
        axis = np.asarray(axis, dtype=np.float64)
        z = axis / np.linalg.norm(axis)
        helper = np.eye(3)[int(np.argmin(np.abs(z)))]
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        self.rotation_init.copy_(torch.as_tensor(np.stack([x, y, z], axis=1), dtype=torch.float32))
        self.base_init.copy_(torch.as_tensor(base, dtype=torch.float32))
        self.base_offset.zero_()
        self.base_rotation.zero_()
        self.log_rest_lengths.fill_(math.log(length / self.segments))

    def base_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        """p_0 (3,) and R_0 (3, 3)."""
        return self.base_init + self.base_offset, self.rotation_init @ rotation_matrix(self.base_rotation)

    def rest_lengths(self) -> torch.Tensor:
        return self.log_rest_lengths.exp()

    def kinematics(self, cables_normalized: torch.Tensor) -> torch.Tensor:
        """(B, C) normalised cable lengths -> (B, S * ROW): each arc's start point and frame (forward
        kinematics of the chain), curvature and length. Curvatures are in radians per rest length of
        the whole backbone, so an MLP output of 1 bends a uniform trunk by one radian."""
        B = cables_normalized.shape[0]
        if self.tendons is not None:
            return self.chain(self.tendons(cables_normalized))
        return self.chain(self.mlp(cables_normalized).view(B, self.segments, 3))

    def chain(self, shape: torch.Tensor) -> torch.Tensor:
        """Per-arc shapes (B, S, 3: curvature vector, raw log-stretch) -> the rows (B, S * ROW)."""
        B = shape.shape[0]
        rest = self.rest_lengths()
        kappa = shape[..., :2] / rest.sum()
        lengths = rest * torch.exp(bounded_log_stretch(shape[..., 2]))
        p, r = self.base_pose()
        point, rot = p.expand(B, 3), r.expand(B, 3, 3)
        rows = []
        for k in range(self.segments):
            rows.append(torch.cat([point, rot.reshape(B, 9), kappa[:, k], lengths[:, k : k + 1]], dim=-1))
            end, omega = arc_point(kappa[:, k], lengths[:, k])
            point = point + (rot @ end[..., None])[..., 0]
            rot = rot @ rotation_matrix(omega)
        return torch.cat(rows, dim=-1)

    def centerline(self, cables_normalized: torch.Tensor, per_arc: int = 8) -> torch.Tensor:
        """(B, C) -> points (B, S * per_arc + 1, 3) along the centre line, base to tip (normalised frame)."""
        B = cables_normalized.shape[0]
        rows = self.kinematics(cables_normalized).view(B, self.segments, self.ROW)
        points = [rows[:, 0, :3]]
        frac = torch.arange(1, per_arc + 1, dtype=rows.dtype, device=rows.device) / per_arc
        for k in range(self.segments):
            start, rot = rows[:, k, :3], rows[:, k, 3:12].reshape(B, 3, 3)
            kappa, length = rows[:, k, 12:14], rows[:, k, 14]
            s = length[:, None] * frac  # (B, per_arc)
            local, _ = arc_point(kappa[:, None, :].expand(-1, per_arc, -1), s)
            points.append(start[:, None, :] + local @ rot.transpose(1, 2))
        return torch.cat([points[0][:, None, :], *points[1:]], dim=1)

    @staticmethod
    def _offset(x: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, 3) and arc rows (N or 1, A, ROW) -> the arclength s* (N, A) of each arc's nearest point
        and the offset d (3, N, A) in the arc's frame there. Written per component on contiguous (N, A)
        slabs: the strided views of the rows made every operation several times slower."""
        c = rows.movedim(-1, 0).contiguous()  # (ROW, N or 1, A)
        v = [x[:, i : i + 1] - c[i] for i in range(3)]  # x - P_k
        y0, y1, a = (v[0] * c[3 + j] + v[1] * c[6 + j] + v[2] * c[9 + j] for j in range(3))  # R_k^T (x - P_k)
        ku, kv, length = c[12], c[13], c[14]
        k2 = ku * ku + kv * kv
        w = 1.0 - ku * y0 - kv * y1
        # s* = atan2(|kappa| a, w) / |kappa|: near the arc (w > 1/2) as (a / w) atanc(kappa^2 a^2 / w^2)
        near = w > 0.5
        w_near = torch.where(near, w, torch.ones_like(w))
        k_far = torch.where(near, torch.ones_like(k2), k2).clamp_min(1e-12).sqrt()
        s_near = a / w_near * _atanc(k2 * a * a / (w_near * w_near))
        s_far = torch.atan2(k_far * a, w) / k_far
        s = torch.minimum(torch.where(near, s_near, s_far).clamp_min(0.0), length)
        theta2 = k2 * s * s
        sinc, versinc = _sinc(theta2), _versinc(theta2)  # the arc's point and its frame share them
        b = s * s * versinc
        e0, e1, e2 = y0 - ku * b, y1 - kv * b, a - s * sinc  # y - c(s*), arc_point per component
        # R(s*)^T e = exp(-s [omega]x) e by Rodrigues, -s omega = (kv s, -ku s, 0)
        o0, o1 = kv * s, -ku * s
        c0, c1, c2 = o1 * e2, -o0 * e2, o0 * e1 - o1 * e0
        d = torch.stack(
            [
                e0 + sinc * c0 + versinc * (o1 * c2),
                e1 + sinc * c1 - versinc * (o0 * c2),
                e2 + sinc * c2 + versinc * (o0 * c1 - o1 * c0),
            ]
        )
        return s, d

    def forward(self, x: torch.Tensor, backbone: torch.Tensor) -> torch.Tensor:
        """x (N, 3), backbone (N, S * ROW) or (1, S * ROW) -> the unbent points (N, 3)."""
        rows = backbone.view(backbone.shape[0], self.segments, self.ROW)
        with torch.no_grad():  # which arc is nearest (a choice, no gradient), then that arc alone
            s, d = self._offset(x.detach(), rows.detach())
            best = (d * d).sum(0).argmin(dim=1, keepdim=True)  # (N, 1)
        arc = rows.expand(x.shape[0], -1, -1).gather(1, best[..., None].expand(-1, 1, self.ROW))
        if torch.is_grad_enabled():
            s, d = self._offset(x, arc)
            s, d = s[:, 0], d[:, :, 0]
        else:
            s, d = s.gather(1, best)[:, 0], d.gather(2, best[None].expand(3, -1, -1))[:, :, 0]
        length = arc[:, 0, 14]
        rest = self.rest_lengths()
        k = best[:, 0]
        axial = (torch.cumsum(rest, 0) - rest)[k] + (s + d[2]) * rest[k] / length
        p0, r0 = self.base_pose()
        local = torch.stack([d[0], d[1], axial], dim=-1)
        return p0 + local @ r0.t()


def carve_hulls(
    cameras: Sequence[Camera],
    masks: np.ndarray | torch.Tensor,
    configs: np.ndarray,
    scene_box: np.ndarray,
    resolution: int = 40,
    max_configs: int = 24,
    max_views: int = 12,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The visual hull of each configuration on a resolution^3 grid over the scene box, from up to
    `max_views` of its images (a point is kept when some view sees it and none in whose image it falls
    sees background): (config ids (K,), grid points (G, 3) world, occupied (K, G) bool), for up to
    `max_configs` configurations."""
    masks = masks.numpy() if isinstance(masks, torch.Tensor) else np.asarray(masks)
    configs = np.asarray(configs)
    box = np.asarray(scene_box, dtype=np.float64)
    axes = [np.linspace(box[0, i], box[1, i], resolution) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    H, W = masks.shape[1:3]
    rng = np.random.default_rng(seed)
    ids = np.unique(configs)
    if len(ids) > max_configs:
        ids = rng.choice(ids, max_configs, replace=False)
    occupied = np.zeros((len(ids), len(grid)), dtype=bool)
    for k, c in enumerate(ids):
        frames = np.flatnonzero(configs == c)
        if len(frames) > max_views:
            frames = rng.choice(frames, max_views, replace=False)
        inside = np.ones(len(grid), dtype=bool)
        seen_any = np.zeros(len(grid), dtype=bool)
        for i in frames:
            uv, _ = cameras[i].project(grid)  # NaN behind the camera
            u, v = np.nan_to_num(uv[:, 0], nan=-1.0), np.nan_to_num(uv[:, 1], nan=-1.0)
            seen = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            col = np.clip(u.astype(np.int64), 0, W - 1)
            row = np.clip(v.astype(np.int64), 0, H - 1)
            background = seen & (masks[i][row, col] == 0)
            inside &= ~background
            seen_any |= seen
        occupied[k] = inside & seen_any
    return ids, grid, occupied


def backbone_from_hulls(grid: np.ndarray, occupied: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Base point, axis and length (world frame, metres) of a clamped trunk, from its configurations'
    visual hulls (`carve_hulls`: grid points (G, 3), occupied (K, G)).

    The base region is where the hulls agree most (the part that moves least: occupied in at least
    80 % as many configurations as the most-occupied point); the axis runs from its centroid to the
    centroid of the union of the hulls; the base is the base region's far end against the axis, and
    the length the farthest occupied point from it.

    Raises:
        ValueError: no grid point lies in any configuration's hull (masks or cameras that disagree).
    """
    count = occupied.sum(axis=0)
    if count.max() == 0:
        raise ValueError("no point of the scene box lies inside every mask of any configuration")
    base_region = grid[count >= 0.8 * count.max()]
    occupied_any = grid[count > 0]
    centre = base_region.mean(axis=0)
    axis = occupied_any.mean(axis=0) - centre
    if np.linalg.norm(axis) < 1e-9:  # nothing moves: take the hull's longest extent
        axis = np.linalg.svd(occupied_any - occupied_any.mean(axis=0), full_matrices=False)[2][0]
    axis = axis / np.linalg.norm(axis)
    base = centre + axis * float(((base_region - centre) @ axis).min())
    length = float(np.linalg.norm(occupied_any - base, axis=1).max())
    return base, axis, length


def fit_tendons_to_hulls(
    warp: BackboneWarp,
    cables_normalized: torch.Tensor,
    hulls: Sequence[torch.Tensor],
    steps: int = 80,
    polish: int = 200,
    lr: float = 0.05,
) -> float:
    """Start the warp's tendon map where its centre line runs through each configuration's visual
    hull (normalised frame), before the field is trained: the levers' directions are otherwise a
    guess, and from a wrong one (the cables' order around the trunk rotated or mirrored) the training
    settles with bends in the wrong direction. A two-sided chamfer between the centre line's points and
    each hull's points, from every rotation of the evenly spread levers by half their spacing and its
    mirror image, `steps` Adam steps each; the best start then `polish` more. The tendon map's
    parameters only. Returns the final loss (normalised units squared).

    cables_normalized: (K, C), one row per hull; hulls: K tensors (n_k, 3)."""
    tendons = warp.tendons
    if tendons is None:
        raise ValueError("fit_tendons_to_hulls: the warp has no tendon map")

    def loss() -> torch.Tensor:
        line = warp.centerline(cables_normalized)
        total = line.new_zeros(())
        for k, hull in enumerate(hulls):
            d = torch.cdist(line[k], hull) ** 2
            total = total + d.min(dim=0).values.mean() + d.min(dim=1).values.mean()
        return total / len(hulls)

    def run(n: int) -> float:
        opt = torch.optim.Adam(tendons.parameters(), lr=lr)
        for _ in range(n):
            opt.zero_grad(set_to_none=True)
            value = loss()
            value.backward()
            opt.step()
        with torch.no_grad():
            return float(loss())

    start = {k: v.detach().clone() for k, v in tendons.state_dict().items()}
    C = start["lever"].shape[0]
    best, best_state = math.inf, start
    for mirror in (1.0, -1.0):
        for j in range(2 * C):
            phi = math.pi * j / C
            rot = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
            tendons.load_state_dict(start)
            with torch.no_grad():
                lever = start["lever"] * torch.tensor([1.0, mirror])
                tendons.lever.copy_(lever @ rot.t().to(lever))
            value = run(steps)
            if value < best:
                best, best_state = value, {k: v.detach().clone() for k, v in tendons.state_dict().items()}
    tendons.load_state_dict(best_state)
    return run(polish)
