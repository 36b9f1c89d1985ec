"""The scene normalisation and SoftNeRF's field: the kinematic-aware SDF hash grid (Sec. II-B).

Fields work in the normalised scene frame: the scene box mapped to [-1, 1] along its longest side (one
isotropic scale, so SDF values and gradients keep their meaning). `scene_scale` converts back to metres.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from softnerf.config import FieldConfig
from softnerf.model.activations import Softplus
from softnerf.model.backbone import BackboneWarp
from softnerf.model.encoders import make_hash_grid
from softnerf.model.tendon import TendonMap

INFERENCE_ROWS = 16384  # points per block of a query without autograd (its activations fit in cache)


class SceneNormalization(nn.Module):
    """World points (metres) <-> the unit scene frame; cable lengths -> [-1, 1] over their range."""

    def __init__(self, scene_box: np.ndarray, cable_length_range: np.ndarray):
        super().__init__()
        box = torch.as_tensor(np.asarray(scene_box, dtype=np.float32))
        rng = torch.as_tensor(np.asarray(cable_length_range, dtype=np.float32))
        if box.shape != (2, 3) or not bool((box[1] > box[0]).all()):
            raise ValueError(
                f"scene_box must be [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {box.tolist()}"
            )
        if rng.ndim != 2 or rng.shape[1] != 2 or not bool((rng[:, 1] > rng[:, 0]).all()):
            raise ValueError(f"cable_length_range must be (C, 2) with max > min, got {rng.tolist()}")
        self.register_buffer("scene_box", box)
        self.register_buffer("center", (box[0] + box[1]) / 2)
        self.register_buffer("scale", ((box[1] - box[0]) / 2).max())
        self.register_buffer("cable_length_range", rng)

    @property
    def num_cables(self) -> int:
        return int(self.cable_length_range.shape[0])

    def points(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.center) / self.scale

    def cables(self, lengths: torch.Tensor) -> torch.Tensor:
        lo, hi = self.cable_length_range[:, 0], self.cable_length_range[:, 1]
        return 2.0 * (lengths - lo) / (hi - lo) - 1.0

    def box_normalized(self) -> torch.Tensor:
        return (self.scene_box - self.center) / self.scale


def _he_init(mlp: nn.Sequential, last_gain: float = 1.0) -> None:
    """He-normal weights (std sqrt(2 / fan_in)) and zero biases for the hidden layers, std
    last_gain * sqrt(1 / fan_in) for the last: the input's variation keeps its size through the layers."""
    linears = [m for m in mlp if isinstance(m, nn.Linear)]
    for i, lin in enumerate(linears):
        gain = math.sqrt(2.0) if i < len(linears) - 1 else last_gain
        nn.init.normal_(lin.weight, 0.0, gain / math.sqrt(lin.in_features))
        nn.init.zeros_(lin.bias)


def _mlp(dims: list[int], activation: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class KinematicSDFField(nn.Module):
    """SoftNeRF's field. F_k = K_phi(A) (kinematic encoder), (s, h) = D_tau(F_g(x), F_k) (Eq. 4),
    c = D_gamma(p, v, h) (Eq. 5), and the NeuS sharpness s of Phi_s (Eq. 6).

    With `cfg.backbone`, the grid and the decoder see the point unbent along the cables' centre line
    (model.backbone) instead of x. With `cfg.kinematic_concat` off the decoder no longer sees F_k: the
    cables then act only through the warp."""

    def __init__(self, cfg: FieldConfig, num_cables: int):
        super().__init__()
        self.cfg = cfg
        self.hash_grid = make_hash_grid(cfg.hash_grid)
        k_dims = [num_cables] + [cfg.kinematic_width] * (cfg.kinematic_depth - 1) + [cfg.kinematic_features]
        self.kinematic_encoder = _mlp(k_dims)
        self.backbone = None
        if cfg.backbone:
            width, depth, segments = cfg.backbone_width, cfg.backbone_depth, cfg.backbone_segments
            dims = [num_cables] + [width] * (depth - 1) + [3 * segments]
            mlp = None
            if cfg.backbone_map == "mlp":
                mlp = _mlp(dims, activation=lambda: nn.Softplus(beta=10))
                _he_init(mlp)
            tendons = TendonMap(num_cables, segments) if cfg.backbone_map == "tendons" else None
            self.backbone = BackboneWarp(mlp, segments, tendons)
        xyz_dim = 3 if cfg.include_xyz else 0
        in_dim = xyz_dim + self.hash_grid.output_dim + (cfg.kinematic_features if cfg.kinematic_concat else 0)
        s_dims = [in_dim] + [cfg.sdf_width] * (cfg.sdf_depth - 1) + [1 + cfg.geo_features]
        self.sdf_decoder = _mlp(s_dims, activation=lambda: Softplus(beta=100))
        c_dims = [3 + 3 + cfg.geo_features] + [cfg.color_width] * (cfg.color_depth - 1) + [3]
        self.color_decoder = _mlp(c_dims)
        self.variance = nn.Parameter(torch.tensor(cfg.init_variance))
        self._geometric_init(xyz_dim)

    def _geometric_init(self, xyz_dim: int) -> None:
        """SAL / NeuS geometric initialisation: the SDF decoder starts as |x| - r, a closed sphere; the
        grid and kinematic inputs enter with zero weights and are learned from there."""
        linears = [m for m in self.sdf_decoder if isinstance(m, nn.Linear)]
        for i, lin in enumerate(linears):
            out_dim, in_dim = lin.weight.shape
            if i == len(linears) - 1:
                nn.init.normal_(lin.weight, mean=math.sqrt(math.pi) / math.sqrt(in_dim), std=1e-4)
                nn.init.constant_(lin.bias, -self.cfg.init_radius)
            else:
                nn.init.normal_(lin.weight, 0.0, math.sqrt(2.0) / math.sqrt(out_dim))
                nn.init.zeros_(lin.bias)
                if i == 0:
                    if xyz_dim:
                        lin.weight.data[:, xyz_dim:] = 0.0
                    else:  # no xyz input: start from a nearly constant positive field inside the box
                        nn.init.zeros_(lin.weight)

    def fit_initial_sphere(self, steps: int, n_points: int = 2048, seed: int = 0) -> None:
        """Make the initial field a sphere of radius init_radius for every cable setting, by a short
        regression on |x| - r (the SAL init alone is only approximate for narrow, shallow decoders)."""
        if steps <= 0:
            return
        gen = torch.Generator().manual_seed(seed)
        params = list(self.sdf_decoder.parameters()) + list(self.kinematic_encoder.parameters())
        opt = torch.optim.Adam(params, lr=1e-3)
        num_cables = self.kinematic_encoder[0].in_features
        dev = self.variance.device
        for _ in range(steps):
            x = (torch.rand(n_points, 3, generator=gen) * 2 - 1).to(dev)
            a = (torch.rand(n_points // 64, num_cables, generator=gen) * 2 - 1).to(dev)
            f_k = self.kinematic_encoder(a).repeat_interleave(64, dim=0)
            f_g = torch.zeros(n_points, self.hash_grid.output_dim, device=dev)  # the grid starts at ~0
            sdf = self.sdf_decoder(self._decoder_input(x, f_g, f_k))[:, 0]
            err = sdf - (x.norm(dim=-1) - self.cfg.init_radius)
            opt.zero_grad(set_to_none=True)
            (err**2).mean().backward()
            opt.step()

    def inv_s(self) -> torch.Tensor:
        """The sharpness s of Phi_s(x) = sigmoid(s x)."""
        return torch.exp(self.variance * 10.0).clamp(1e-6, 1e6)

    def kinematic_features(self, cables_normalized: torch.Tensor) -> torch.Tensor:
        """(B, C) normalised cable lengths -> F_k: (B, K); with a warp, F_k followed by what the warp
        reads: the backbone's arcs ((B, K + S * 15), computed once per cable setting rather than per
        point)."""
        f_k = self.kinematic_encoder(cables_normalized)
        if self.backbone is not None:
            if cables_normalized.requires_grad:  # a plan's gradient w.r.t. each row (unique has none)
                arcs = self.backbone.kinematics(cables_normalized)
            else:  # training: a batch's rays share a few settings
                settings, which = torch.unique(cables_normalized, dim=0, return_inverse=True)
                arcs = self.backbone.kinematics(settings)[which]
            f_k = torch.cat([f_k, arcs], dim=-1)
        return f_k

    def warp(self, x: torch.Tensor, f_k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The canonical point of x (the point itself without a warp) and F_k without the warp's part."""
        n_kin = self.cfg.kinematic_features
        if self.backbone is not None:
            return self.backbone(x, f_k[:, n_kin:]), f_k[:, :n_kin]
        return x, f_k

    def sdf_and_features(self, x: torch.Tensor, f_k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (N, 3) normalised points, f_k: (N, K) -> SDF (N,) in normalised units, h (N, G).

        Without autograd (renders, meshes, planning) the same function is evaluated by
        `_sdf_and_features_inference`."""
        if not torch.is_grad_enabled():
            return self._sdf_and_features_inference(x, f_k)
        x, f_k = self.warp(x, f_k)
        f_g = self.hash_grid((x + 1.0) * 0.5)
        out = self.sdf_decoder(self._decoder_input(x, f_g, f_k))
        return out[:, 0], out[:, 1:]

    def _sdf_and_features_inference(
        self, x: torch.Tensor, f_k: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`sdf_and_features` for queries without autograd, in blocks of `INFERENCE_ROWS` points so that
        every activation stays in the CPU's cache. The decoder's first layer is applied in parts,
        W [x, F_g, F_k] + b = W_x x + W_g F_g + (W_k F_k + b), with no concatenated input, and its F_k part
        is computed once when every point shares one F_k (one cable setting: a render or a mesh)."""
        first, rest = self.sdf_decoder[0], self.sdf_decoder[1:]
        n_xyz = 3 if self.cfg.include_xyz else 0
        n_grid = self.hash_grid.output_dim
        w_xyz, w_grid = first.weight[:, :n_xyz], first.weight[:, n_xyz : n_xyz + n_grid]
        w_kin = first.weight[:, n_xyz + n_grid :]
        n_kin = self.cfg.kinematic_features
        shared = f_k.shape[0] == 1 or f_k.stride(0) == 0
        shared_bias = None  # W_k F_k + b, when all points share F_k
        if shared and self.cfg.kinematic_concat:
            shared_bias = torch.addmm(first.bias, f_k[:1, :n_kin], w_kin.t())
        sdf = torch.empty(x.shape[0], device=x.device, dtype=x.dtype)
        feats = torch.empty(x.shape[0], rest[-1].out_features - 1, device=x.device, dtype=x.dtype)
        for i in range(0, x.shape[0], INFERENCE_ROWS):
            xi = x[i : i + INFERENCE_ROWS]
            fi = f_k[:1] if shared else f_k[i : i + INFERENCE_ROWS]
            xi, _ = self.warp(xi, fi)
            if shared_bias is not None:
                h = torch.addmm(shared_bias, self.hash_grid((xi + 1.0) * 0.5), w_grid.t())
            else:
                h = torch.nn.functional.linear(self.hash_grid((xi + 1.0) * 0.5), w_grid, first.bias)
                if self.cfg.kinematic_concat:
                    h.addmm_(fi[:, :n_kin], w_kin.t())
            if n_xyz:
                h.addmm_(xi, w_xyz.t())
            out = rest(h)
            sdf[i : i + INFERENCE_ROWS] = out[:, 0]
            feats[i : i + INFERENCE_ROWS] = out[:, 1:]
        return sdf, feats

    def _decoder_input(self, x: torch.Tensor, f_g: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        parts = ([x] if self.cfg.include_xyz else []) + [f_g] + ([f_k] if self.cfg.kinematic_concat else [])
        return torch.cat(parts, dim=-1)

    def sdf(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        return self.sdf_and_features(x, f_k)[0]

    def color(self, x: torch.Tensor, view_dirs: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.color_decoder(torch.cat([x, view_dirs, h], dim=-1)))
