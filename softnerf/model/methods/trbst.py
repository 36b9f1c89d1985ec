"""TRBST, the baseline ("Teaching robots to build simulations of themselves", Hu, Lin, Lipson), in one
place: its field, its occupancy rendering (`render.occupancy`), its silhouette loss and the level at
which its shape is taken.

TRBST renders a pixel as the plain sum of its samples' terms (no transmittance), so how large the
field grows inside the body depends on the body's thickness and the sample spacing: no fixed level is
right for every robot. By default the level is chosen on labelled points of the training
configurations' meshes (the one whose inside set has the best IoU with the true inside); with
`level_from="masks"` it comes from TRBST's own training signal instead (`calibrate_level_on_masks`).
Every difference from the released code (github.com/H-Y-H-Y-H/SelfSimRobot) is a switch of
`TRBSTConfig`; `TRBSTConfig.faithful()` sets them all as released, and `FAITHFUL_TRAIN` holds the
released training settings our trainer has fields for.
"""

from __future__ import annotations

import copy
import logging
import math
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
from softnerf.render.occupancy import render_occupancy, uniform_samples
from softnerf.render.rays import pixel_rays
from softnerf.utils import flush_denormals, pick_evenly

log = logging.getLogger(__name__)

CANDIDATE_LEVELS = np.concatenate([np.geomspace(0.005, 0.1, 14, endpoint=False), np.linspace(0.1, 0.95, 18)])
MAX_REDRAWS = 1000  # train.py: n_restarts

# The released training settings that `TrainConfig` has fields for, as `section.field` overrides (train.py:
# Adam (0.9, 0.999) at 5e-4, one image per step, its pixels uniform, from the image's centre half for the
# first 200 steps; ReduceLROnPlateau(factor=0.1, patience=20) stepped on the validation loss every 1000
# steps, `train.lr_schedule` "plateau", validated on training images here, on held-out ones there; the
# older train.py of c965532 had patience 50 every 100 steps); the run ends after more than 100
# validations without a new best (`train.early_stop_patience`). Not here, as the trainer has no switch
# for it: a whole image per step (every pixel once; `bench reproduce --trbst-rays` sets the rays per
# step, W * H comes closest). Their restart (fresh weights and optimiser when a validation loss equals
# the one before: a dead relu field) is `train.restart_dead`, which checks the field itself (`is_dead`)
# at every log row and keeps the iteration count.
FAITHFUL_TRAIN: dict[str, Any] = {
    "train.lr_mlp": 5e-4,
    "train.warmup_iters": 0,
    "train.lr_final_ratio": 1.0,
    "train.lr_schedule": "plateau",
    "train.plateau_factor": 0.1,
    "train.plateau_patience": 20,
    "train.validate_every": 1000,
    "train.early_stop_patience": 100,
    "train.images_per_iter": 1,
    "train.error_guide": False,
    "train.box_rays": 0,
    "train.center_crop_iters": 200,
    "train.adam_beta2": 0.999,
    "train.restart_dead": True,
}


def _check_choice(cfg: TRBSTConfig, name: str, choices: tuple[str, ...]) -> None:
    value = getattr(cfg, name)
    if value not in choices:
        wanted = " or ".join(map(repr, choices)) if len(choices) == 2 else f"one of {choices}"
        raise ValueError(f"trbst.{name}: expected {wanted}, got {value!r}")


class TRBSTField(nn.Module):
    """Positional encodings of the point and of the commands, a 2-layer branch (w wide) each, joined and
    decoded to 2 outputs (value o0 and occupancy logit o1). `architecture` "ours": ReLU after every
    layer, decoder 2w -> 2w -> w -> 32 -> 2; "released" (model.py FBV_SM): no ReLU after a branch's
    second layer, decoder 2w -> w (ReLU) -> w/4 -> 2. `unit_metres`: metres per normalised unit (the
    "metres" point input)."""

    def __init__(self, cfg: TRBSTConfig, num_cables: int, unit_metres: float = 1.0):
        super().__init__()
        for name, choices in (
            ("density_activation", ("relu", "softplus")), ("value_activation", ("sigmoid", "none")),
            ("architecture", ("ours", "released")), ("pos_input", ("normalized", "metres")),
            ("shape_value", ("alpha", "contribution")),
        ):  # fmt: skip
            _check_choice(cfg, name, choices)
        self.cfg = cfg
        self.unit_metres = float(unit_metres)
        self.pos_encoding = PositionalEncoding(3, cfg.pos_frequencies)
        self.cmd_encoding = PositionalEncoding(num_cables, cfg.cmd_frequencies)
        if not cfg.encoding_pi:  # model.py PositionalEncoder(log_space=True): sin(2^k x), no pi
            for enc, n in (
                (self.pos_encoding, cfg.pos_frequencies),
                (self.cmd_encoding, cfg.cmd_frequencies),
            ):
                enc.freqs.copy_(2.0 ** torch.arange(n, dtype=torch.float32))
        w = cfg.branch_width
        if cfg.architecture == "ours":
            self.pos_branch = nn.Sequential(
                nn.Linear(self.pos_encoding.output_dim, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU()
            )
            self.cmd_branch = nn.Sequential(
                nn.Linear(self.cmd_encoding.output_dim, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU()
            )
            self.decoder = nn.Sequential(
                nn.Linear(2 * w, 2 * w), nn.ReLU(), nn.Linear(2 * w, w), nn.ReLU(), nn.Linear(w, 32),
                nn.ReLU(), nn.Linear(32, 2),
            )  # fmt: skip
        else:
            self.pos_branch = nn.Sequential(
                nn.Linear(self.pos_encoding.output_dim, w), nn.ReLU(), nn.Linear(w, w)
            )
            self.cmd_branch = nn.Sequential(
                nn.Linear(self.cmd_encoding.output_dim, w), nn.ReLU(), nn.Linear(w, w)
            )
            h = max(1, w // 4)
            self.decoder = nn.Sequential(nn.Linear(2 * w, w), nn.ReLU(), nn.Linear(w, h), nn.Linear(h, 2))
        if cfg.init_density_bias is not None:
            with torch.no_grad():
                self.decoder[-1].bias[1] = cfg.init_density_bias

    def reset_parameters(self) -> None:
        """Fresh PyTorch default weights for every layer (and the o1 bias at `init_density_bias`)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                m.reset_parameters()
        if self.cfg.init_density_bias is not None:
            with torch.no_grad():
                self.decoder[-1].bias[1] = self.cfg.init_density_bias

    def density(self, o1: torch.Tensor) -> torch.Tensor:
        """The non-negative density of the occupancy logit o1 (relu in TRBST; softplus by default)."""
        return torch.relu(o1) if self.cfg.density_activation == "relu" else nn.functional.softplus(o1)

    def value(self, o0: torch.Tensor) -> torch.Tensor:
        """The value a sample adds to the pixel per unit opacity: sigmoid(o0) by default, o0 as released."""
        return torch.sigmoid(o0) if self.cfg.value_activation == "sigmoid" else o0

    def kinematic_features(self, cables_normalized: torch.Tensor) -> torch.Tensor:
        c = cables_normalized if self.cfg.cmd_scale == 1.0 else cables_normalized * self.cfg.cmd_scale
        return self.cmd_branch(self.cmd_encoding(c))

    def raw(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """(N, 3) normalised points, (N, W) command features -> (N, 2): (o0 value, o1 occupancy logit)."""
        p = x * self.unit_metres if self.cfg.pos_input == "metres" else x
        return self.decoder(torch.cat([self.pos_branch(self.pos_encoding(p)), f_k], dim=-1))

    def occupancy(self, x: torch.Tensor, f_k: torch.Tensor) -> torch.Tensor:
        """The value whose level set is the shape: the sample's opacity alpha = 1 - exp(-density(o1)) in
        [0, 1) by default, or its term of the pixel, alpha * value(o0) (`shape_value="contribution"`)."""
        raw = self.raw(x, f_k)
        alpha = 1.0 - torch.exp(-self.density(raw[:, 1]))
        return alpha * self.value(raw[:, 0]) if self.cfg.shape_value == "contribution" else alpha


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
    field: TRBSTField

    def make_field(self) -> nn.Module:
        return TRBSTField(self.cfg.trbst, self.norm.num_cables, float(self.norm.scale))

    def initialize(self) -> None:
        """With `redraw_dead_init`: draw the field's weights again while it is dead (see `is_dead`)."""
        if not self.cfg.trbst.redraw_dead_init:
            return
        for _ in range(MAX_REDRAWS):
            if not self.is_dead():
                return
            self.field.reset_parameters()
        log.warning("TRBST: the field is still dead after %d draws of its initial weights", MAX_REDRAWS)

    def reset_field(self) -> None:
        self.field.reset_parameters()
        self.initialize()

    @torch.no_grad()
    def is_dead(self, resolution: int = 12) -> bool:
        """Whether relu(o1) is 0 on a resolution^3 grid over the rendered box for each probed command
        (all cables at the bottom, middle and top of their ranges): no sample of any ray would pass a
        gradient. Never with softplus."""
        if self.cfg.trbst.density_activation != "relu":
            return False
        box = self.render_box(self.cfg.render.box_margin)
        axes = [
            torch.linspace(float(box[0, i]), float(box[1, i]), resolution, device=box.device)
            for i in range(3)
        ]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        for c in (-1.0, 0.0, 1.0):
            f_k = self.field.kinematic_features(torch.full((1, self.num_cables), c, device=box.device))
            if bool((self.field.raw(grid, f_k.expand(grid.shape[0], -1))[:, 1] > 0).any()):
                return False
        return True

    @property
    def calibrates_surface(self) -> bool:  # type: ignore[override]
        """Whether the level is chosen on labelled points of 3D meshes (`level_from="meshes"`)."""
        return self.cfg.trbst.level_from == "meshes"

    @property
    def calibrates_on_masks(self) -> bool:
        """Whether the level is chosen on the training masks (`calibrate_level_on_masks`)."""
        return self.cfg.trbst.level_from == "masks"

    def calibrate_on_training_masks(self, model: Any, dataset: Any) -> dict[str, Any] | None:
        return calibrate_level_on_masks(model, dataset) if self.calibrates_on_masks else None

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
            self.field.value, self.cfg.trbst.sampling,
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
        return self._choose_level(values, inside, "inside")

    @torch.no_grad()
    def ray_max_value(self, rays_o: Tensor, rays_d: Tensor, f_k: Tensor, n_samples: int = 128) -> Tensor:
        """The largest shape value (`TRBSTField.occupancy`) on each ray inside the scene box, over
        `n_samples` section midpoints (rays in metres, f_k (R, K) or (1, K)): the ray sees the shape
        {value > level} iff its maximum exceeds the level. -inf for a ray with no sample in the box."""
        o = self.norm.points(rays_o)
        near, far = self.near_far(o, rays_d, 0.0)
        z, _ = uniform_samples(near, far, n_samples, jitter=False)
        pts = (o[:, None, :] + rays_d[:, None, :] * z[..., None]).reshape(-1, 3)
        fk = f_k.expand(rays_o.shape[0], -1).repeat_interleave(n_samples, dim=0)
        values = self.field.occupancy(pts, fk).reshape(-1, n_samples)
        values = torch.where(self.inside_box(pts).reshape(-1, n_samples), values, -math.inf)
        return values.amax(dim=-1)

    def calibrate_on_masks(self, ray_max: np.ndarray, mask: np.ndarray) -> dict[str, Any]:
        """The candidate level whose silhouettes ({ray_max > level}, `ray_max_value` of training pixels)
        best match the training masks there (IoU) becomes the surface level, kept as in
        `calibrate_surface`. An empty field keeps its level."""
        return self._choose_level(np.asarray(ray_max, np.float64), np.asarray(mask, bool), "silhouette")

    def _choose_level(self, values: np.ndarray, inside: np.ndarray, what: str) -> dict[str, Any]:
        iou = level_iou(values, inside, CANDIDATE_LEVELS)
        level = self.surface_level
        best = int(np.argmax(iou))
        if iou[best] == 0.0:
            log.warning("TRBST surface level: the field is empty at every level; keeping %g", level)
            return {"level": level, "iou": 0.0}
        cfg = copy.deepcopy(self.cfg)
        cfg.trbst.occupancy_threshold = float(CANDIDATE_LEVELS[best])
        self.cfg = cfg
        log.debug("TRBST surface level %g (%s IoU %.3f)", CANDIDATE_LEVELS[best], what, iou[best])
        return {"level": float(CANDIDATE_LEVELS[best]), "iou": float(iou[best])}


def calibrate_level_on_masks(
    model: Any, dataset: Any, views: int = 32, stride: int = 2, n_samples: int = 128, chunk: int = 8192
) -> dict[str, Any] | None:
    """Choose the surface level of a TRBST model with `level_from="masks"` from its training signal
    alone: `views` training frames (evenly spaced), every `stride`-th pixel of each; the level whose
    silhouettes best match those pixels' masks (IoU) is kept in the model. No 3D mesh is read.

    model: a `SelfModel`; dataset: a `Dataset` (its train split). Returns {"level", "iou", "frames"
    (the frames' indices)}, or None (nothing changed) for a model that does not take its level from
    the masks."""
    net = model.net
    if not getattr(net, "calibrates_on_masks", False):
        return None
    if not (isinstance(views, int) and views >= 1):
        raise ValueError(f"views: expected an integer >= 1, got {views!r}")
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"stride: expected an integer >= 1, got {stride!r}")
    frames = dataset.split("train")
    if not frames:
        raise ValueError(f"{dataset.root}: the dataset has no frames in split 'train'")
    chosen = [frames[i] for i in pick_evenly(range(len(frames)), views)]
    dev = model.device
    values, masks = [], []
    with torch.no_grad(), flush_denormals():
        for frame in chosen:
            cam = frame.camera
            rows = torch.arange(stride // 2, int(cam.height), stride)
            cols = torch.arange(stride // 2, int(cam.width), stride)
            rr, cc = torch.meshgrid(rows, cols, indexing="ij")
            mask = torch.from_numpy(np.asarray(dataset.load_mask(frame), dtype=bool))
            masks.append(mask[rr, cc].reshape(-1).numpy())
            px = torch.stack([cc.reshape(-1), rr.reshape(-1)], dim=-1)
            c2w = torch.tensor(np.asarray(cam.c2w), dtype=torch.float32)
            K = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float32)
            f_k = net.kinematic_features(
                torch.tensor(np.asarray(frame.cable_lengths), dtype=torch.float32, device=dev)[None]
            )
            for i in range(0, px.shape[0], chunk):
                p = px[i : i + chunk]
                o, d = pixel_rays(c2w.expand(p.shape[0], 4, 4), K.expand(p.shape[0], 4), p)
                values.append(net.ray_max_value(o.to(dev), d.to(dev), f_k, n_samples).cpu().numpy())
    found = net.calibrate_on_masks(np.concatenate(values), np.concatenate(masks))
    return {**found, "frames": [f.index for f in chosen]}
