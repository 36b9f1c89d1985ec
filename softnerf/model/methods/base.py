"""The interface every self-model method implements, and what all of them share.

A method is a network class: it owns its field, its render call, its losses and the level of its
surface. Rays and points come in metres (the dataset's world frame); everything inside runs in the
normalised scene frame (`SceneNormalization`). The trainer only sums the weighted losses a method
returns, and nothing outside the method classes asks which method it holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from softnerf.config import Config, TrainConfig
from softnerf.data.labelled import LabelledPoints
from softnerf.model.fields import SceneNormalization
from softnerf.render.neus import RenderOutput
from softnerf.render.rays import box_near_far

# name -> (weight, value) of each loss term of a step; the trainer minimises sum(weight * value)
Losses = dict[str, tuple[float, torch.Tensor]]


@dataclass(frozen=True)
class RayOptions:
    """How a training render is taken: NeuS's cos-annealing ratio (0 -> 1 early in training)."""

    cos_anneal_ratio: float = 1.0


class SelfModelNet(nn.Module):
    """Scene normalisation, a learned background colour and a method's field (`self.field`)."""

    name: ClassVar[str] = ""
    # whether `sdf` is a signed distance (scaled back to metres) or a level function without units
    sdf_is_metric: ClassVar[bool] = True

    def __init__(self, cfg: Config, scene_box: np.ndarray, cable_length_range: np.ndarray):
        super().__init__()
        self.cfg = cfg
        self.norm = SceneNormalization(scene_box, cable_length_range)
        self.field: nn.Module = self.make_field()
        self.background = nn.Parameter(torch.full((3,), 0.5))  # learned background colour (logit space)

    # -- what a method defines ------------------------------------------------------------------
    def make_field(self) -> nn.Module:
        raise NotImplementedError

    def sdf_normalized(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """(N, 3) normalised points, (N, K) kinematic features -> (N,): negative inside, zero on the
        surface, in normalised units when `sdf_is_metric`."""
        raise NotImplementedError

    def render_rays(
        self, rays_o: Tensor, rays_d: Tensor, f_k: Tensor, training: bool, options: RayOptions | None = None
    ) -> RenderOutput:
        """Render rays (metres, world frame) with gradients for training; f_k: (R, K) kinematic features
        per ray."""
        raise NotImplementedError

    def render_inference(
        self, rays_o: Tensor, rays_d: Tensor, f_k: Tensor, with_rgb: bool = True, box: Tensor | None = None
    ) -> dict[str, Tensor]:
        """Inference render of rays (metres, world frame), no gradients: {"mask" (R,) in [0, 1],
        "depth" (R,) metres (0 where the ray misses), and "rgb" (R, 3) when `with_rgb`}. f_k: (R, K) or
        (1, K). `box`: a (2, 3) box in the normalised frame outside which the field is known to be
        empty for these cables (`surface_bound`); rays that miss it cost nothing."""
        raise NotImplementedError

    def surface_bound(self, f_k: torch.Tensor) -> torch.Tensor | None:
        """A (2, 3) normalised box holding every visible part of the surface for one set of cables
        (f_k (1, K)), or None when the method cannot bound it (render the whole scene box)."""
        return None

    @torch.no_grad()
    def render_mask(
        self, rays_o: torch.Tensor, rays_d: torch.Tensor, f_k: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mask (R,) in [0, 1] and depth (R,) in metres of rays, no colour, no gradients; f_k (R, K)
        or (1, K). Used by the error maps, evaluation and damage detection."""
        out = self.render_inference(rays_o, rays_d, f_k, with_rgb=False)
        return out["mask"], out["depth"]

    def losses(self, out: RenderOutput, batch: dict[str, torch.Tensor], train: TrainConfig) -> Losses:
        """The weighted loss terms of one training step."""
        raise NotImplementedError

    def initialize(self) -> None:
        """Called once on a new model, before training (e.g. a geometric initialisation)."""

    def param_groups(self, train: TrainConfig) -> list[dict[str, Any]]:
        """The optimiser's parameter groups: {"params", "base_lr" (scaled by the schedule), and any Adam
        option}; the trainer logs the last group's rate. By default every parameter at `train.lr_mlp`."""
        return [{"params": list(self.parameters()), "base_lr": train.lr_mlp}]

    has_colors = False  # whether the method has a colour decoder (`color_at`)

    def color_at(self, x: torch.Tensor, view_dirs: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """The colour decoder at normalised points x (N, 3), seen along view_dirs (N, 3), for per-point
        kinematic features f_k (N, K): RGB (N, 3) in [0, 1]. Only where `has_colors`."""
        raise NotImplementedError(f"{self.name}: no colour decoder")

    def is_dead(self) -> bool:
        """Whether the field can no longer learn (no gradient reaches any weight); a method whose field
        can die overrides this and `reset_field`."""
        return False

    def reset_field(self) -> None:
        """Fresh initial weights for the field (called by the trainer's `train.restart_dead`)."""
        raise NotImplementedError(f"{self.name}: its field cannot die, so it is never reset")

    @property
    def hash_grid(self) -> nn.Module | None:
        """The field's hash grid, for progressive levels and its learning rate; None without one."""
        return None

    def sharpness(self) -> float:
        """The renderer's learned sharpness for the training log (0 when the method has none)."""
        return 0.0

    # the surface level: fixed by construction unless a method calibrates it on labelled points
    calibrates_surface: ClassVar[bool] = False

    def calibrate_surface(self, values: np.ndarray, inside: np.ndarray) -> dict[str, Any] | None:
        """Choose the surface level from the field's `values` at labelled points; None when fixed."""
        return None

    def calibrate_on_training_masks(self, model: Any, dataset: Any) -> dict[str, Any] | None:
        """`SelfModel.calibrate_on_training_masks` for this method (`model`: the SelfModel holding this net);
        None where the level is not taken from the training masks."""
        return None

    def calibration_values(self, samples: LabelledPoints, sdf: Any) -> np.ndarray:
        """The values `calibrate_surface` scores, from `sdf(points, cables)` at the labelled points."""
        raise NotImplementedError

    # -- shared ---------------------------------------------------------------------------------
    @property
    def method(self) -> str:
        return self.name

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

    def inside_box(self, x: torch.Tensor) -> torch.Tensor:
        box = self.norm.box_normalized()
        return ((x >= box[0]) & (x <= box[1])).all(dim=-1)

    def sdf(self, points: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """points (P, 3) metres, f_k (B, K) -> (B, P); metres when `sdf_is_metric`."""
        B, P = f_k.shape[0], points.shape[0]
        x = self.norm.points(points)
        xs = x[None].expand(B, P, 3).reshape(-1, 3)
        fk = f_k[:, None, :].expand(B, P, f_k.shape[-1]).reshape(B * P, -1)
        out = self.sdf_normalized(xs, fk).reshape(B, P)
        return out * self.norm.scale if self.sdf_is_metric else out

    def render_box(self, box_margin: float) -> torch.Tensor:
        """The scene box grown by `box_margin` of its size per side, normalised: where rays are sampled."""
        box = self.norm.box_normalized()
        margin = (box[1] - box[0]) * box_margin
        return torch.stack([box[0] - margin, box[1] + margin])

    def near_far(
        self, o: torch.Tensor, d: torch.Tensor, box_margin: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Near/far of normalised rays in the scene box grown by `box_margin` of its size per side."""
        near, far, _ = box_near_far(o, d, self.render_box(box_margin))
        return near, far
