"""TRBST, the baseline ("Teaching robots to build simulations of themselves", Hu, Lin, Lipson), as
PAPER.md describes it, in one place: its field, its occupancy rendering (`render.occupancy`), its
silhouette loss and the level at which its shape is taken.

TRBST renders a pixel as the plain sum of its samples' opacities (no transmittance), so how large the
opacity grows inside the body depends on the body's thickness and the sample spacing: no fixed level is
right for every robot. The level is chosen on labelled points of the training configurations (the one
whose inside set {alpha > level} has the best IoU with the true inside); the test split stays unseen.
Where our choices differ from PAPER.md they are switches of `TRBSTConfig`, with the reason there.
"""

from __future__ import annotations

import copy
import logging
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from softnerf.config import TrainConfig, TRBSTConfig
from softnerf.data.labelled import LabelledPoints
from softnerf.model.encoders import PositionalEncoding
from softnerf.model.methods.base import Losses, RayOptions, SelfModelNet
from softnerf.render.neus import RenderOutput
from softnerf.render.occupancy import render_occupancy

log = logging.getLogger(__name__)

CANDIDATE_LEVELS = np.concatenate([np.geomspace(0.005, 0.1, 14, endpoint=False), np.linspace(0.1, 0.95, 18)])


class TRBSTField(nn.Module):
    """Positional encodings of the point and of the commands, a 2-layer ReLU branch (128 wide) each,
    joined and decoded 256 -> 128 -> 32 -> 2 outputs (value o0 and occupancy logit o1)."""

    def __init__(self, cfg: TRBSTConfig, num_cables: int):
        super().__init__()
        if cfg.density_activation not in ("relu", "softplus"):
            raise ValueError(
                f"trbst.density_activation: expected 'relu' or 'softplus', got {cfg.density_activation!r}"
            )
        self.cfg = cfg
        self.pos_encoding = PositionalEncoding(3, cfg.pos_frequencies)
        self.cmd_encoding = PositionalEncoding(num_cables, cfg.cmd_frequencies)
        w = cfg.branch_width
        self.pos_branch = nn.Sequential(
            nn.Linear(self.pos_encoding.output_dim, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU()
        )
        self.cmd_branch = nn.Sequential(
            nn.Linear(self.cmd_encoding.output_dim, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU()
        )
        self.decoder = nn.Sequential(
            nn.Linear(2 * w, 2 * w), nn.ReLU(), nn.Linear(2 * w, w), nn.ReLU(), nn.Linear(w, 32), nn.ReLU(),
            nn.Linear(32, 2),
        )  # fmt: skip
        with torch.no_grad():
            self.decoder[-1].bias[1] = cfg.init_density_bias

    def density(self, o1: torch.Tensor) -> torch.Tensor:
        """The non-negative density of the occupancy logit o1 (relu in TRBST; softplus by default)."""
        return torch.relu(o1) if self.cfg.density_activation == "relu" else nn.functional.softplus(o1)

    def kinematic_features(self, cables_normalized: torch.Tensor) -> torch.Tensor:
        return self.cmd_branch(self.cmd_encoding(cables_normalized))

    def raw(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """(N, 3) normalised points, (N, W) command features -> (N, 2): (o0 value, o1 occupancy logit)."""
        return self.decoder(torch.cat([self.pos_branch(self.pos_encoding(x)), f_k], dim=-1))

    def occupancy(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """alpha = 1 - exp(-density(o1)) in [0, 1): the TRBST opacity of a sample, used as its occupancy."""
        return 1.0 - torch.exp(-self.density(self.raw(x, f_k)[:, 1]))


def silhouette_loss(pixel: torch.Tensor, mask_gt: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """TRBST's loss on its (unbounded, no transmittance) pixel sum: MSE, or BCE on the pixel clamped to
    (eps, 1 - eps). The clamp passes the gradient through where it must act: below eps always (a robot
    ray that renders nothing is pushed up), above 1 - eps on background rays only (pushed down); a robot
    ray that sums above 1 is left alone, so robot rays do not grow without bound."""
    if kind == "mse":
        return ((pixel - mask_gt) ** 2).mean()
    if kind != "bce":
        raise ValueError(f"trbst.mask_loss: expected 'mse' or 'bce', got {kind!r}")
    eps = 1e-3
    low = pixel - (pixel - pixel.clamp_min(eps)).detach()
    high_pass = low - (low - low.clamp_max(1.0 - eps)).detach()
    p = torch.where(mask_gt > 0.5, low.clamp_max(1.0 - eps), high_pass)
    return F.binary_cross_entropy(p, mask_gt)


def level_iou(values: np.ndarray, inside: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """IoU of {values > level} with `inside` for each level."""
    pred = values[None, :] > levels[:, None]
    inter = (pred & inside[None, :]).sum(axis=1)
    union = (pred | inside[None, :]).sum(axis=1)
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


class TRBST(SelfModelNet):
    name = "trbst"
    sdf_is_metric = False  # level - occupancy
    calibrates_surface = True
    field: TRBSTField

    def make_field(self) -> nn.Module:
        return TRBSTField(self.cfg.trbst, self.norm.num_cables)

    @property
    def surface_level(self) -> float:
        return float(self.cfg.trbst.occupancy_threshold)

    def sdf_normalized(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        return self.surface_level - self.field.occupancy(x, f_k)

    def render_rays(
        self, rays_o: Tensor, rays_d: Tensor, f_k: Tensor, training: bool, options: RayOptions | None = None
    ) -> RenderOutput:
        rcfg = self.cfg.render
        o = self.norm.points(rays_o)
        near, far = self.near_far(o, rays_d, rcfg.box_margin)
        return render_occupancy(
            lambda x, idx: self.field.raw(x, f_k[idx]),
            o, rays_d, near, far, rcfg.n_uniform, training, self.inside_box, self.field.density,
        )  # fmt: skip

    @torch.no_grad()
    def render_inference(
        self, rays_o: Tensor, rays_d: Tensor, f_k: Tensor, with_rgb: bool = True, box: Tensor | None = None
    ) -> dict[str, Tensor]:
        """The silhouette value as mask and grey image (TRBST has no colour); `box` is not used."""
        out = self.render_rays(rays_o, rays_d, f_k.expand(rays_o.shape[0], -1), training=False)
        result = {"mask": out.mask.clamp(0, 1), "depth": out.depth * self.norm.scale}
        if with_rgb:
            result["rgb"] = out.rgb
        return result

    def losses(self, out: RenderOutput, batch: dict[str, torch.Tensor], train: TrainConfig) -> Losses:
        return {"mask": (1.0, silhouette_loss(out.mask, batch["mask"], self.cfg.trbst.mask_loss))}

    def calibration_values(self, samples: LabelledPoints, sdf: Any) -> np.ndarray:
        with torch.no_grad():
            values = [
                np.asarray(sdf(p, c), dtype=np.float64) for p, c in zip(samples.points, samples.cable_lengths)
            ]
        return self.surface_level - np.concatenate(values)  # the occupancy: sdf is level - occupancy

    def calibrate_surface(self, values: np.ndarray, inside: np.ndarray) -> dict[str, Any] | None:
        """The candidate level with the best inside-IoU becomes the surface level (kept in this
        network's own copy of the config, so it is saved with the model and a trainer's config object
        is left as it was). An empty field keeps its level."""
        iou = level_iou(values, inside, CANDIDATE_LEVELS)
        level = self.surface_level
        best = int(np.argmax(iou))
        if iou[best] == 0.0:
            log.warning("TRBST surface level: the field is empty at every level; keeping %g", level)
            return {"level": level, "iou": 0.0}
        cfg = copy.deepcopy(self.cfg)
        cfg.trbst.occupancy_threshold = float(CANDIDATE_LEVELS[best])
        self.cfg = cfg
        return {"level": float(CANDIDATE_LEVELS[best]), "iou": float(iou[best])}
