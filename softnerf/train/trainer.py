"""Training a self-model from a dataset's images and masks. The whole step is `Trainer.step`.

Schedule (all in `TrainConfig`):
- iterations < coarse_iters: pixels drawn uniformly (the coarse phase of Sec. II-C);
- at coarse_iters, and every `error_refresh_every` iterations after it, the `error_refresh_images` error
  maps refreshed longest ago (never-rendered first; 0 = all of them) are rendered at 1/N resolution
  (error_downsample = N); a map not rendered yet is uniform. Each image's rays are `n_error_rays`
  drawn from its error-map PDF plus `rays_per_image - n_error_rays` drawn uniformly (64 + 192 in the paper);
- hash levels switched on coarse to fine: start_levels, one more every level_every iterations;
- Adam, linear warm-up then cosine decay of the learning rates (or, with `lr_schedule` "plateau", a
  constant rate cut tenfold whenever a validation loss stalls: `PlateauSchedule`); NeuS cos-annealing
  over cos_anneal_iters;
- with `early_stop_patience`, the run ends once the validation loss has stopped setting new bests
  (`EarlyStop`).

A run folder is crash-safe: `train_run` holds RUN/.lock (a second training into it is refused, naming
the holder's PID); checkpoints are written atomically, the one before kept as checkpoints/prev.pt;
log.csv rows are appended whole and flushed, and a resume drops torn rows and rows newer than its
checkpoint; RUN/dataset.json records the dataset's path and the SHA-256 of its transforms.json, which
--resume checks. Fault points (`softnerf.utils.fault_point`): train.step, train.log, train.checkpoint,
write.last.pt.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import pickle
import re
import shutil
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from softnerf.config import Config, config_diff
from softnerf.data import load_dataset
from softnerf.data.dataset import files_fingerprint, transforms_fingerprint
from softnerf.data.labelled import configs_with_meshes, labelled_points
from softnerf.model.backbone import backbone_from_hulls, carve_hulls, fit_tendons_to_hulls
from softnerf.model.losses import psnr
from softnerf.model.methods import RayOptions
from softnerf.model.selfmodel import SelfModel
from softnerf.render.rays import pixel_rays
from softnerf.train.samplers import (
    ErrorGuidedPixelSampler,
    SilhouetteBoxSampler,
    UniformPixelSampler,
)
from softnerf.train.tensorboard_log import TensorBoardLog, summary_writer_class
from softnerf.utils import (
    Interrupted,
    StopRequest,
    atomic_write,
    atomic_write_text,
    check_writable,
    fault_point,
    fsync_dir,
    hold_lock,
    pick_evenly,
    resolve_device,
    setup_cpu,
    temp_name,
)

log = logging.getLogger(__name__)

LOG_FIELDS = [
    "iter",
    "seconds",
    "loss",
    "color",
    "eikonal",
    "mask",
    "psnr",
    "mask_error",
    "inv_s",
    "levels",
    "lr",
]


class TrainImages:
    """The training split held in host memory as uint8 (never copied whole onto the device)."""

    def __init__(self, dataset: Any, split: str = "train", frames: list | None = None):
        frames = list(frames if frames is not None else dataset.split(split))
        if not frames:
            raise ValueError(f"{dataset.root}: the dataset has no frames in split {split!r}")
        sizes = {(f.camera.width, f.camera.height) for f in frames}
        if len(sizes) != 1:
            raise ValueError(f"{dataset.root}: training needs one image size, found {sorted(sizes)}")
        distorted = [f.image_path for f in frames if getattr(f.camera, "has_distortion", False)]
        if distorted:
            raise ValueError(
                f"{distorted[0]}: camera has lens distortion (k1, k2, k3, p1, p2); undistort first"
            )
        missing = [f.image_path for f in frames if f.mask_path is None]
        if missing:
            raise ValueError(f"{missing[0]}: frame has no mask_path; SoftNeRF trains from masks")
        self.frames = frames
        self.width, self.height = sizes.pop()
        with ThreadPoolExecutor(max_workers=4) as pool:
            self.rgb = torch.from_numpy(np.stack(list(pool.map(dataset.load_image, frames))))
            self.mask = torch.from_numpy(np.stack(list(pool.map(dataset.load_mask, frames)))).to(torch.uint8)
        self.c2w = torch.tensor(np.stack([f.camera.c2w for f in frames]), dtype=torch.float32)
        self.intrinsics = torch.tensor(
            [[f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy] for f in frames], dtype=torch.float32
        )
        self.cable_lengths = torch.tensor(np.stack([f.cable_lengths for f in frames]), dtype=torch.float32)
        self.configs = torch.tensor([f.config for f in frames], dtype=torch.long)

    def __len__(self) -> int:
        return len(self.frames)


@dataclass
class StepStats:
    loss: float
    color: float
    eikonal: float
    mask: float
    psnr: float
    mask_error: float


class PlateauSchedule:
    """`train.lr_schedule` "plateau", the rule of PyTorch's ReduceLROnPlateau in "min" mode (a relative
    improvement threshold of 1e-4, no cooldown), which TRBST's released trainer uses: the rates are
    multiplied by `factor` once the validation loss has failed to beat its best for more than `patience`
    validations in a row (PyTorch's floor, no change under 1e-8, only matters below that). Kept here,
    not as the PyTorch object, because the trainer sets every group's rate itself each step (warm-up
    times `scale`)."""

    THRESHOLD = 1e-4

    def __init__(self, factor: float, patience: int):
        self.factor, self.patience = factor, patience
        self.reductions: list[int] = []  # the iterations at which the rates were cut
        self.restart()

    def restart(self) -> None:
        """The schedule of a fresh optimiser: no best yet, the full rate; the record is kept."""
        self.best = math.inf
        self.bad = 0  # validations in a row without an improvement
        self.scale = 1.0

    def update(self, iteration: int, loss: float) -> bool:
        """Take a validation loss; True when it cuts the rates."""
        if loss < self.best * (1 - self.THRESHOLD):
            self.best, self.bad = loss, 0
        else:
            self.bad += 1
        if self.bad <= self.patience:
            return False
        self.scale *= self.factor
        self.bad = 0
        self.reductions.append(iteration)
        return True

    def state_dict(self) -> dict[str, Any]:
        return {"best": self.best, "bad": self.bad, "scale": self.scale, "reductions": list(self.reductions)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.best, self.bad, self.scale = float(state["best"]), int(state["bad"]), float(state["scale"])
        self.reductions = [int(i) for i in state["reductions"]]


class EarlyStop:
    """`train.early_stop_patience`, the stopping rule of TRBST's released trainer: the run ends once the
    validation loss has not set a new best for more than `patience` validations in a row. Any lower loss
    is a new best (no threshold, unlike `PlateauSchedule`) and resets the count."""

    def __init__(self, patience: int):
        self.patience = patience
        self.stopped_at: int | None = None  # the iteration the run ended at
        self.restart()

    def restart(self) -> None:
        """The count of a fresh run (the released restart starts its count over)."""
        self.best = math.inf
        self.bad = 0

    def update(self, iteration: int, loss: float) -> bool:
        """Take a validation loss; True when the run is to end here."""
        if loss < self.best:
            self.best, self.bad = loss, 0
        else:
            self.bad += 1
        if self.bad > self.patience and self.stopped_at is None:
            self.stopped_at = iteration
        return self.stopped_at is not None

    def state_dict(self) -> dict[str, Any]:
        return {"best": self.best, "bad": self.bad, "stopped_at": self.stopped_at}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.best, self.bad = float(state["best"]), int(state["bad"])
        self.stopped_at = None if state["stopped_at"] is None else int(state["stopped_at"])


class Trainer:
    def __init__(
        self,
        config: Config,
        dataset: Any,
        out: Path | None = None,
        device: str = "auto",
        model: SelfModel | None = None,
        progress: bool = True,
    ):
        if model is None:
            config.check_trains_as_set()
        setup_cpu(config.train.threads)
        self.cfg = config
        self.tcfg = config.train
        self.device = resolve_device(device)
        self.out = Path(out) if out is not None else None
        self.progress = progress
        self.data = TrainImages(dataset)
        fresh = model is None
        if model is None:
            torch.manual_seed(self.tcfg.seed)
            model = SelfModel.create(
                config, dataset.scene_box, dataset.cable_length_range, dataset.cable_names, self.device
            )
        elif model.num_cables != dataset.num_cables:
            raise ValueError(
                f"{dataset.root}: the dataset has {dataset.num_cables} cables, the model {model.num_cables}"
            )
        self.model = model
        self.net = model.net.to(self.device)
        if fresh:
            self.init_background()
            self.init_backbone(dataset.root)
        self.generator = torch.Generator().manual_seed(self.tcfg.seed)
        self.uniform = UniformPixelSampler(self.data.height, self.data.width)
        t = self.tcfg
        self.box_sampler = SilhouetteBoxSampler(self.data.mask, t.box_margin) if t.box_rays else None
        self.error_sampler = ErrorGuidedPixelSampler(
            len(self.data), self.data.height, self.data.width, t.error_downsample, t.error_floor
        )
        groups = [{**g, "lr": g["base_lr"]} for g in self.net.param_groups(self.tcfg)]  # the method's
        self.optimizer = torch.optim.Adam(groups, betas=(0.9, self.tcfg.adam_beta2))
        self.plateau = (
            PlateauSchedule(t.plateau_factor, t.plateau_patience) if t.lr_schedule == "plateau" else None
        )
        self.early_stop = EarlyStop(t.early_stop_patience) if t.early_stop_patience > 0 else None
        self.validations: list[tuple[int, float]] = []  # (iteration, validation loss)
        self._validation_pixels: torch.Tensor | None = None
        self.iteration = 0
        self.elapsed = 0.0
        self.callbacks: list[Any] = []  # f(trainer) called every log_every iterations
        self.last_log_row: dict[str, float] | None = None  # the row last appended to log.csv

    @torch.no_grad()
    def init_background(self) -> None:
        """Start the learned background colour at the mean colour of the training pixels outside the
        masks (else the colour loss first spends hundreds of steps, and the geometry, on the background)."""
        outside = self.data.mask[:64] == 0
        if bool(outside.any()):
            mean = self.data.rgb[:64][outside].float().mean(dim=0) / 255.0
            self.net.background.copy_(torch.logit(mean.clamp(0.02, 0.98)))

    def init_backbone(self, dataset_root: Any) -> None:
        """Place a backbone warp's straight centre line on the trunk the training masks show
        (`model.backbone.backbone_from_hulls`), in the normalised scene frame, and start a tendon map on
        the same visual hulls; errors name `dataset_root`."""
        backbone = getattr(self.net.field, "backbone", None)
        if backbone is None:
            return
        hulls = carve_hulls(
            [f.camera for f in self.data.frames], self.data.mask, self.data.configs.numpy(),
            self.model.scene_box, seed=self.tcfg.seed,
        )  # fmt: skip
        try:
            base, axis, length = backbone_from_hulls(*hulls[1:])
        except ValueError as exc:
            raise ValueError(f"{dataset_root}: field.backbone cannot be placed: {exc}") from exc
        norm = self.net.norm
        base_n = norm.points(torch.as_tensor(base, dtype=torch.float32, device=norm.center.device))
        base_n = base_n.cpu().numpy()
        reach = 1.1 * length  # 10 % more: a bent body reaches less far from its base than its length
        length_n = reach / float(norm.scale)
        backbone.place(base_n, axis, length_n)
        if backbone.tendons is not None:
            self._fit_tendons(backbone, *hulls)
        outside = float(np.abs(base_n + axis * length_n).max()) - 1.0
        # the grid clamps its input to the cube: past it, every point has its face's features; less than
        # one cell of the finest level past the face is within the grid's own interpolation
        cell = 2.0 / self.cfg.field.hash_grid.max_resolution
        if outside > cell:
            log.warning(
                "%s: field.backbone: the straight canonical trunk (%.3f m from the base along its rest axis) "
                "ends %.1f mm outside the hash grid's cube; its tip will be blurred there. Enlarge "
                "scene_box in transforms.json along that axis.",
                dataset_root, reach, 1000.0 * outside * float(norm.scale),
            )  # fmt: skip

    def _fit_tendons(
        self, backbone: Any, ids: np.ndarray, grid: np.ndarray, occupied: np.ndarray, max_points: int = 400
    ) -> None:
        """Start the tendon map on the training configurations' visual hulls (`carve_hulls`' ids, grid
        and occupied; `fit_tendons_to_hulls`)."""
        norm = self.net.norm
        dev = norm.center.device
        gen = np.random.default_rng(self.tcfg.seed)
        keep = [k for k in range(len(ids)) if occupied[k].any()]
        hulls = []
        for k in keep:
            pts = grid[occupied[k]]
            if len(pts) > max_points:
                pts = pts[gen.choice(len(pts), max_points, replace=False)]
            hulls.append(norm.points(torch.as_tensor(pts, dtype=torch.float32, device=dev)))
        first = {int(c): i for i, c in reversed(list(enumerate(self.data.configs.tolist())))}
        cables = self.data.cable_lengths[[first[int(ids[k])] for k in keep]].to(dev)
        value = fit_tendons_to_hulls(backbone, norm.cables(cables), hulls)
        log.info("field.backbone_map tendons: started on %d visual hulls (chamfer %.2e)", len(hulls), value)

    # -- schedules -------------------------------------------------------------------------------
    def lr_factor(self, it: int) -> float:
        t = self.tcfg
        if it < t.warmup_iters:
            return (it + 1) / t.warmup_iters * (self.plateau.scale if self.plateau else 1.0)
        if self.plateau is not None:
            return self.plateau.scale
        progress = min(1.0, (it - t.warmup_iters) / max(1, t.iters - t.warmup_iters))
        return t.lr_final_ratio + (1 - t.lr_final_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    def active_levels(self, it: int) -> int:
        grid = self.net.hash_grid
        if grid is None:
            return 0
        if not self.tcfg.progressive_levels:
            return grid.n_levels
        return min(grid.n_levels, self.tcfg.start_levels + it // max(1, self.tcfg.level_every))

    def use_error_guide(self, it: int) -> bool:
        return self.tcfg.error_guide and it >= self.tcfg.coarse_iters and self.error_sampler.ready

    # -- the training step -----------------------------------------------------------------------
    def sample_batch(self, it: int) -> dict[str, torch.Tensor]:
        t = self.tcfg
        image_ids = torch.randint(0, len(self.data), (t.images_per_iter,), generator=self.generator)
        parts, n_uniform = [], t.rays_per_image
        if self.use_error_guide(it):
            parts.append(self.error_sampler.sample(image_ids, t.n_error_rays, self.generator))
            n_uniform -= t.n_error_rays
        if self.box_sampler is not None:
            parts.append(self.box_sampler.sample(image_ids, t.box_rays, self.generator))
            n_uniform -= t.box_rays
        centre = it < t.center_crop_iters
        parts.append(self.uniform.sample(image_ids, n_uniform, self.generator, centre_half=centre))
        idx = torch.cat(parts, dim=0)
        img, col, row = idx.unbind(-1)
        rays_o, rays_d = pixel_rays(
            self.data.c2w[img], self.data.intrinsics[img], torch.stack([col, row], -1)
        )
        dev = self.device
        return {
            "rays_o": rays_o.to(dev),
            "rays_d": rays_d.to(dev),
            "rgb": (self.data.rgb[img, row, col].float() / 255.0).to(dev),
            "mask": self.data.mask[img, row, col].float().to(dev),
            "cables": self.data.cable_lengths[img].to(dev),
            "image": img,  # on the host: which image each ray is from
        }

    def step(self) -> StepStats:
        it, t = self.iteration, self.tcfg
        self.net.train()
        for group in self.optimizer.param_groups:
            group["lr"] = group["base_lr"] * self.lr_factor(it)
        grid = self.net.hash_grid
        if grid is not None:
            grid.set_active_levels(self.active_levels(it))

        batch = self.sample_batch(it)
        f_k = self.net.kinematic_features(batch["cables"])  # F_k(A), one per ray
        options = RayOptions(min(1.0, it / max(1, t.cos_anneal_iters)))
        out = self.net.render_rays(batch["rays_o"], batch["rays_d"], f_k, training=True, options=options)
        if not bool(torch.isfinite(out.mask).all()):
            where = f"; {self.out / 'checkpoints' / 'last.pt'} is from before it" if self.out else ""
            raise FloatingPointError(
                f"{self.net.name}: iteration {it}: the rendered masks are not finite (the field or its warp "
                f"overflowed){where}"
            )
        terms = self.net.losses(out, batch, t)
        loss = sum(weight * value for weight, value in terms.values())  # Eq. 9 for SoftNeRF
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.iteration += 1
        with torch.no_grad():
            ray_error = (out.mask.clamp(0, 1) - batch["mask"]).abs()
            term = {k: float(terms[k][1]) if k in terms else 0.0 for k in ("color", "eikonal", "mask")}
            return StepStats(
                loss=float(loss), **term, psnr=psnr(out.rgb.clamp(0, 1), batch["rgb"]),
                mask_error=float(ray_error.mean()),
            )  # fmt: skip

    # -- validation (for `lr_schedule` "plateau" and `early_stop_patience`) ---------------------------
    def validation_pixels(self) -> torch.Tensor:
        """(P, 3) (image, column, row) of the validation set: every pixel of `validation_images` training
        images spread evenly over the dataset, on a grid of `validation_resolution` along the long side.
        Training images, not held-out ones: our datasets keep their held-out settings for evaluation."""
        if self._validation_pixels is None:
            t = self.tcfg
            stride = max(1, math.ceil(max(self.data.width, self.data.height) / t.validation_resolution))
            cols = torch.arange(stride // 2, self.data.width, stride)
            rows = torch.arange(stride // 2, self.data.height, stride)
            grid = torch.stack(torch.meshgrid(cols, rows, indexing="xy"), -1).reshape(-1, 2)
            images = pick_evenly(range(len(self.data)), t.validation_images)
            self._validation_pixels = torch.cat(
                [torch.cat([torch.full((grid.shape[0], 1), i), grid], 1) for i in images]
            )
        return self._validation_pixels

    def validation_loss(self) -> float:
        """The mask MSE of the model's render over `validation_pixels`, one image at a time through
        `render_masks_down` (no gradients)."""
        pix = self.validation_pixels()
        grids = {int(i): pix[pix[:, 0] == i, 1:] for i in pix[:, 0].unique()}
        rendered = self.render_masks_down(torch.tensor(list(grids)), SimpleNamespace(block_pixels=grids.get))
        truth = torch.stack([self.data.mask[i, grid[:, 1], grid[:, 0]] for i, grid in grids.items()]).float()
        return float(((rendered - truth) ** 2).mean())

    def maybe_validate(self) -> None:
        """Validate every `validate_every` iterations when a rule reads the loss (`stopped` says whether
        the early stop has ended the run)."""
        if (self.plateau is None and self.early_stop is None) or self.iteration % self.tcfg.validate_every:
            return
        loss = self.validation_loss()
        self.validations.append((self.iteration, loss))
        if self.plateau is not None and self.plateau.update(self.iteration, loss):
            log.info("%s: the validation loss stalled; learning rates x%g at iteration %d (now x%g)",
                     self.net.name, self.tcfg.plateau_factor, self.iteration, self.plateau.scale)  # fmt: skip
        if self.early_stop is not None and self.early_stop.update(self.iteration, loss):
            log.info("%s: no new best validation loss in %d validations; stopped at iteration %d",
                     self.net.name, self.early_stop.bad, self.iteration)  # fmt: skip

    def stopped(self) -> bool:
        """Whether `early_stop_patience` has ended the run."""
        return self.early_stop is not None and self.early_stop.stopped_at is not None

    # -- error maps (Sec. II-C) ------------------------------------------------------------------
    @torch.no_grad()
    def render_masks_down(
        self, image_ids: torch.Tensor, sampler: Any = None, images: TrainImages | None = None
    ) -> torch.Tensor:
        """The model's masks of the given images (of `images`, default the training ones) through the
        pixels `sampler.block_pixels(i)` gives: the centres of an error map's blocks (default the
        training's, `error_sampler`), (len, h * w), or the validation's grid. Rendered from the SDF at the
        samples' section ends with Eq. 6 directly (no gradients needed)."""
        self.net.eval()
        sampler = self.error_sampler if sampler is None else sampler
        data = self.data if images is None else images
        out = []
        for i in image_ids.tolist():
            pix = sampler.block_pixels(i)
            n_pix = pix.shape[0]
            c2w = data.c2w[i].expand(n_pix, 4, 4)
            K = data.intrinsics[i].expand(n_pix, 4)
            o, d = pixel_rays(c2w, K, pix)
            f_k = self.net.kinematic_features(data.cable_lengths[i : i + 1].to(self.device))
            out.append(self.net.render_mask(o.to(self.device), d.to(self.device), f_k)[0])
        return torch.stack(out).cpu()

    def refresh_error_maps(self, image_ids: torch.Tensor, batch: int = 64) -> None:
        for b0 in range(0, image_ids.shape[0], batch):
            ids = image_ids[b0 : b0 + batch]
            rendered = self.render_masks_down(ids)
            for j, i in enumerate(ids.tolist()):
                mask_down = self.error_sampler.downsample_mask(self.data.mask[i], i)
                self.error_sampler.update(i, rendered[j], mask_down, self.iteration)

    def maybe_refresh_error_maps(self) -> None:
        t, it = self.tcfg, self.iteration
        if not t.error_guide or it < t.coarse_iters:
            return
        # maps not rendered yet stay uniform (all ones), so their images are sampled uniformly
        if (
            it == t.coarse_iters
            or not self.error_sampler.ready
            or (it - t.coarse_iters) % t.error_refresh_every == 0
        ):
            k = len(self.data) if t.error_refresh_images <= 0 else min(len(self.data), t.error_refresh_images)
            self.refresh_error_maps(self.error_sampler.stalest(k))

    # -- checkpoints -----------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "model": self.model.checkpoint(),
            "optimizer": self.optimizer.state_dict(),
            "iteration": self.iteration,
            "elapsed": self.elapsed,
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "error_sampler": self.error_sampler.state_dict(),
            **({"plateau": self.plateau.state_dict()} if self.plateau else {}),
            **({"early_stop": self.early_stop.state_dict()} if self.early_stop else {}),
            "validations": list(self.validations),
        }

    def save_checkpoint(self) -> None:
        """checkpoints/last.pt, atomically; the one it replaces is kept as checkpoints/prev.pt."""
        if self.out is None:
            return
        state = self.state()
        last, prev = self.out / "checkpoints" / "last.pt", self.out / "checkpoints" / "prev.pt"
        if last.exists():
            link = temp_name(prev)
            try:
                os.link(last, link)  # prev.pt: the same file, no copy
            except OSError:
                shutil.copy2(last, link)
            os.replace(link, prev)
            link.unlink(missing_ok=True)  # rename() does nothing when prev.pt already is that file
            fsync_dir(prev.parent)
        fault_point("train.checkpoint")
        atomic_write(last, lambda tmp: torch.save(state, tmp))

    def load_checkpoint(self, path: Path) -> None:
        self.load_state(_torch_load(path))

    def load_state(self, state: dict[str, Any]) -> None:
        """Continue from a `state()` (a checkpoint's contents)."""
        self.net.load_state_dict(state["model"]["state_dict"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.iteration = int(state["iteration"])
        self.elapsed = float(state.get("elapsed", 0.0))
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.error_sampler.load_state_dict(state["error_sampler"])
        if self.plateau is not None and "plateau" in state:
            self.plateau.load_state_dict(state["plateau"])
        if self.early_stop is not None and "early_stop" in state:
            self.early_stop.load_state_dict(state["early_stop"])
        # before the record moved to the trainer, the plateau schedule kept it
        record = state.get("validations", state.get("plateau", {}).get("history", []))
        self.validations = [(int(i), float(v)) for i, v in record]

    # -- the loop --------------------------------------------------------------------------------
    def train(self, iters: int | None = None) -> SelfModel:
        t = self.tcfg
        total = t.iters if iters is None else iters
        log_path = self.out / "log.csv" if self.out is not None else None
        if log_path is not None:
            self._trim_log(log_path)
        bar = tqdm(total=total, initial=self.iteration, disable=not self.progress, dynamic_ncols=True)
        acc: list[StepStats] = []
        with StopRequest() as stop:  # SIGINT / SIGTERM: finish the step, save, then stop (`_interrupted`)
            self._loop(total, log_path, bar, acc, stop)
        bar.close()
        return self._finish()

    def _loop(self, total: int, log_path: Path | None, bar: Any, acc: list, stop: StopRequest) -> None:
        t = self.tcfg
        while self.iteration < total and not self.stopped():
            t0 = time.perf_counter()  # elapsed counts the steps and the error-map renders
            self.maybe_refresh_error_maps()
            stats = self.step()
            fault_point("train.step")
            self.maybe_validate()
            self.elapsed += time.perf_counter() - t0
            acc.append(stats)
            bar.update(1)
            if self.iteration % t.log_every == 0 or self.iteration == total or self.stopped():
                row = self.last_log_row = self._log_row(acc)
                acc = []
                bar.set_postfix(
                    loss=f"{row['loss']:.4f}", psnr=f"{row['psnr']:.1f}", mask_err=f"{row['mask_error']:.3f}"
                )
                if log_path is not None:
                    self._append_log(log_path, row)
                if t.restart_dead and self.net.is_dead():
                    self.restart_dead_field()
                for cb in self.callbacks:
                    cb(self)
            if self.out is not None and self.iteration % t.checkpoint_every == 0:
                self.save_checkpoint()
            if stop.signum is not None:
                self._interrupted(stop.signum, bar)

    def _interrupted(self, signum: int, bar: Any) -> None:
        """A stop asked for by SIGINT / SIGTERM after a whole step: the checkpoint of this iteration
        (unless just written), then `Interrupted` with the line that says how to go on."""
        bar.close()
        if self.out is None:
            raise Interrupted(
                signum, f"interrupted at iteration {self.iteration}; nothing saved (no run folder)"
            )
        if self.iteration % self.tcfg.checkpoint_every != 0:
            self.save_checkpoint()
        last = self.out / "checkpoints" / "last.pt"
        raise Interrupted(
            signum,
            f"interrupted ({signal.Signals(signum).name}) at iteration {self.iteration}; saved {last}; "
            f"continue with the same command and --resume",
        )

    def _finish(self) -> SelfModel:
        t = self.tcfg
        self.net.eval()
        if self.validations:
            self.model.meta["validation"] = {
                "loss": list(self.validations),
                "lr_cut_at": list(self.plateau.reductions) if self.plateau else [],
                "stopped_at": self.early_stop.stopped_at if self.early_stop else None,
            }
        if self.out is not None:
            if self.iteration % t.checkpoint_every != 0:  # else just saved: prev.pt stays the one before
                self.save_checkpoint()
            self.model.meta.update({"iterations": self.iteration, "train_seconds": self.elapsed})
            self.model.save(self.out / "model.pt")
        return self.model

    def restart_dead_field(self) -> None:
        """`train.restart_dead`: fresh field weights (the method's `reset_field`) and optimiser state."""
        self.net.reset_field()
        self.optimizer.state.clear()
        if self.plateau is not None:  # the released trainer makes a new scheduler with the new optimiser
            self.plateau.restart()
        if self.early_stop is not None:  # and starts its count over
            self.early_stop.restart()
        self.model.meta["dead_restarts"] = int(self.model.meta.get("dead_restarts", 0)) + 1
        log.warning("%s: the field died; restarted from fresh weights at iteration %d", self.net.name,
                    self.iteration)  # fmt: skip

    def _log_row(self, acc: list[StepStats]) -> dict[str, float]:
        mean = {k: float(np.mean([getattr(s, k) for s in acc])) for k in StepStats.__dataclass_fields__}
        return {
            "iter": self.iteration,
            "seconds": round(self.elapsed, 3),
            **{k: round(v, 6) for k, v in mean.items()},
            "inv_s": round(self.net.sharpness(), 3),
            "levels": self.active_levels(self.iteration - 1),
            "lr": self.optimizer.param_groups[-1]["lr"],
        }

    @staticmethod
    def _append_log(path: Path, row: dict) -> None:
        """One whole row (and the header first, into a new or empty file), written at once and flushed
        to the disk: a crash leaves at most a torn last line, which `_trim_log` drops on resume."""
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=LOG_FIELDS, lineterminator="\n")
        if not path.exists() or path.stat().st_size == 0:
            writer.writeheader()
        writer.writerow(row)
        fault_point("train.log")
        with path.open("a", newline="") as fh:
            fh.write(buf.getvalue())
            fh.flush()
            os.fsync(fh.fileno())

    def _trim_log(self, path: Path) -> None:
        """On resume, keep the log rows up to the checkpoint we resume from: rows written after it are
        done again, and a torn row (a crash mid-write: too few fields, a number cut short, no line end)
        is dropped, with a warning."""
        if not path.exists():
            return
        text = path.read_text(errors="replace")
        lines = text.split("\n")
        complete, tail = lines[:-1], lines[-1]  # a last line without its line end is torn
        rows, torn = [], int(bool(tail.strip()))
        for line in complete[1:] if complete and complete[0].strip() == ",".join(LOG_FIELDS) else complete:
            row = _parse_log_row(line)
            if row is None:
                torn += int(bool(line.strip()))
            elif row[0] <= self.iteration:
                rows.append(line)
        if torn:
            log.warning("%s: dropped %d torn row(s) left by an interrupted run", path, torn)
        atomic_write_text(path, "".join(f"{line}\n" for line in [",".join(LOG_FIELDS), *rows]))


def _parse_log_row(line: str) -> tuple[int, ...] | None:
    """(iter,) of a whole log.csv row, None for a torn or foreign one."""
    fields = line.split(",")
    if len(fields) != len(LOG_FIELDS):
        return None
    try:
        values = [float(v) for v in fields]
        return (int(fields[0]),) if values else None
    except ValueError:
        return None


_LEFTOVER = re.compile(r"\..+\.[A-Za-z0-9_]{8}\.tmp")  # atomic_write's temporaries (softnerf.utils.temp_name)
RUN_LOCK = ".lock"


def _leftovers(out: Path) -> list[Path]:
    """The temporary files a killed run left in a run folder (RUN/, RUN/checkpoints/)."""
    found = []
    for folder in (out, out / "checkpoints"):
        if folder.is_dir():
            found += [p for p in sorted(folder.iterdir()) if p.is_file() and _LEFTOVER.fullmatch(p.name)]
    return found


def _remove_leftovers(out: Path) -> None:
    """Delete what `_leftovers` finds, saying so; holding the run's lock."""
    for entry in _leftovers(out):
        entry.unlink()
        log.warning("%s: removed %s, left unfinished by an interrupted run", entry.parent, entry.name)


class UnsafeCheckpoint(ValueError):
    """A checkpoint that holds Python objects other than tensors and plain values."""


def _torch_load(path: Path) -> Any:
    """torch.load that runs no code: tensors, numbers, strings, lists and dicts only (a checkpoint
    written by this trainer holds nothing else); anything else is refused, naming the file."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights_only" not in str(exc) and "Unsupported global" not in str(exc):
            raise
        first = next((line for line in str(exc).splitlines() if "Unsupported" in line), "").strip()
        raise UnsafeCheckpoint(
            f"{path}: holds Python objects, not only tensors and plain values; refused, since loading it "
            f"could run code ({first[:160] or 'not a weights-only file'})"
        ) from None


def _read_checkpoint(ckpt: Path) -> dict[str, Any]:
    """A training checkpoint's contents; a ValueError naming it if it cannot be read (truncated,
    corrupt, not a checkpoint); `UnsafeCheckpoint` if it holds objects that could run code."""
    try:
        state = _torch_load(ckpt)
        if not isinstance(state, dict) or not {"model", "optimizer", "iteration"} <= set(state):
            raise ValueError("not a training checkpoint")
        return state
    except UnsafeCheckpoint:
        raise
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds of error on a damaged file
        reason = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    raise ValueError(f"{ckpt}: cannot be read, truncated or corrupt ({reason})")


def _check_same_dataset(out: Path, data: Path, fingerprint: str, files: dict[str, str]) -> None:
    """--resume: the dataset must be the run's own (RUN/dataset.json: its path, transforms.json's
    SHA-256 and those of the training images, masks and depths). Another content is refused, naming
    both (or the first file that changed); the same content at another path (a moved dataset) is
    accepted with a warning."""
    record_path = out / "dataset.json"
    if not record_path.is_file():
        log.warning("%s: missing; cannot check that --data %s is the run's dataset", record_path, data)
        return
    try:
        record = json.loads(record_path.read_text())
        old_path, old_fp = str(record["data"]), record.get("transforms_sha256")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{record_path}: cannot be read ({exc})") from None
    new_path = str(Path(data).resolve())
    if old_fp is None:
        if old_path != new_path:
            raise ValueError(
                f"{record_path}: the run was trained on {old_path}, not --data {new_path}; resume with "
                f"--data {old_path}"
            )
        log.warning(
            "%s: records no fingerprint of the dataset (an older run); path checked only", record_path
        )
        return
    if old_fp != fingerprint:
        what = "has changed since" if old_path == new_path else f"is not {old_path}, the dataset of"
        raise ValueError(
            f"{record_path}: --data {new_path} {what} the run (transforms.json SHA-256 {fingerprint[:12]} "
            f"now, {old_fp[:12]} in the run); resume with the run's own dataset, or start a new run"
        )
    old_files = record.get("files_sha256")
    if isinstance(old_files, dict):  # runs before it recorded transforms.json's only
        changed = [n for n in sorted(set(old_files) | set(files)) if old_files.get(n) != files.get(n)]
        if changed:
            name = changed[0]
            state = "is new" if name not in old_files else "is gone" if name not in files else "has changed"
            raise ValueError(
                f"{record_path}: {Path(new_path) / name} {state} since the run ({len(changed)} file(s) of "
                "the training frames differ); resume with the run's own dataset, or start a new run"
            )
    if old_path != new_path:
        log.warning(
            "%s: the run was trained on %s; --data %s has the same transforms.json, continuing",
            record_path, old_path, new_path,
        )  # fmt: skip


def train_run(
    data: Path,
    out: Path,
    config: Config,
    device: str = "auto",
    resume: bool = False,
    progress: bool = True,
    tensorboard: bool = False,
) -> SelfModel:
    """Train into a run folder: RUN/config.json, RUN/dataset.json, RUN/log.csv, RUN/checkpoints/last.pt
    (and prev.pt), RUN/model.pt, RUN/summary.json. Refuses to overwrite a run; `resume` continues its
    last checkpoint (the same config and dataset required). Holds RUN/.lock throughout: a second
    training into the same folder is refused, naming the holder's PID. `tensorboard`: log.csv's rows
    also as TensorBoard scalars in RUN/tensorboard/ (needs the tensorboard package)."""
    out = Path(out)
    config.check_trains_as_set()  # before any work
    if tensorboard:
        summary_writer_class()  # a missing package is an error now, before any work
    ckpt = out / "checkpoints" / "last.pt"
    cfg_path = out / "config.json"
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: --out exists and is not a folder")
    if resume and not (ckpt.exists() or cfg_path.exists()):
        raise FileNotFoundError(f"{ckpt}: nothing to resume (no checkpoint in this run folder)")
    dataset = load_dataset(data)  # cheap (headers only), and nothing created yet if it fails
    fingerprint, files = transforms_fingerprint(data), files_fingerprint(dataset)
    created = not out.exists()
    check_writable(out, "folder")  # before any long work: read-only, under a file, ...
    with hold_lock(out / RUN_LOCK, f"run folder {out}"):
        try:
            state = _prepare_run(out, data, config, resume, fingerprint, files)
            trainer = Trainer(config, dataset, out=out, device=device, progress=progress)
        except BaseException:
            if created and {p.name for p in out.iterdir()} <= {RUN_LOCK}:
                (out / RUN_LOCK).unlink(missing_ok=True)
                out.rmdir()  # a refused fresh run leaves nothing behind
            raise
        if state is not None:
            trainer.load_state(state)
        if not resume:
            config.save(cfg_path)
        if not resume or not (out / "dataset.json").exists():
            atomic_write_text(
                out / "dataset.json",
                json.dumps(
                    {
                        "data": str(Path(data).resolve()),
                        "transforms_sha256": fingerprint,
                        "files_sha256": files,
                    },
                    indent=1,
                ),
            )
        board = TensorBoardLog(out, start=trainer.iteration) if tensorboard else None
        if board is not None:
            trainer.callbacks.append(board)
        try:
            trainer.train()
        finally:
            if board is not None:
                board.close()
        return finish_run(trainer, dataset)


def _prepare_run(
    out: Path, data: Path, config: Config, resume: bool, fingerprint: str, files: dict[str, str]
) -> dict[str, Any] | None:
    """The checks of a run folder under its lock; the checkpoint to continue from (None: from the start)."""
    ckpt = out / "checkpoints" / "last.pt"
    cfg_path = out / "config.json"
    if not resume:
        if {p for p in out.iterdir() if p.name != RUN_LOCK} - set(_leftovers(out)):
            raise FileExistsError(f"{out}: run folder exists and is not empty; use --resume or another --out")
        _remove_leftovers(out)  # a run killed while writing its config.json: start afresh
        return None
    if not cfg_path.exists():
        raise FileNotFoundError(f"{cfg_path}: nothing to resume (no config.json in this run folder)")
    _remove_leftovers(out)
    saved = Config.load(cfg_path)
    if saved.to_dict() != config.to_dict():
        diffs = config_diff(saved.to_dict(), config.to_dict())  # the first one is named
        diff = f"{diffs[0][0]}: {diffs[0][1]!r} in the run, {diffs[0][2]!r} now" if diffs else ""
        raise ValueError(
            f"{cfg_path}: the run was made with another config ({diff}); resume with the same options"
        )
    _check_same_dataset(out, data, fingerprint, files)
    prev = ckpt.parent / "prev.pt"
    if not ckpt.exists() and not prev.exists():
        # killed before its first checkpoint: nothing to lose, start again from iteration 0
        log.warning(
            "%s: no checkpoint yet (the run stopped before its first); starting from iteration 0", out
        )
        return None
    if not ckpt.exists():  # the next save writes last.pt and leaves prev.pt as it is
        state = _read_checkpoint(prev)
        log.warning("%s: missing; continuing from %s (iteration %d)", ckpt, prev, int(state["iteration"]))
        return state
    try:
        return _read_checkpoint(ckpt)
    except UnsafeCheckpoint:
        raise
    except ValueError as exc:
        if not prev.is_file():
            raise ValueError(
                f"{exc}; no previous checkpoint ({prev}) to go back to; start a new run"
            ) from None
        try:
            state = _read_checkpoint(prev)
        except UnsafeCheckpoint:
            raise
        except ValueError:
            raise ValueError(f"{exc}; {prev} cannot be read either; start a new run") from None
        aside = ckpt.with_name("last.pt.unreadable")
        os.replace(ckpt, aside)  # so that the next save cannot rotate it over the good prev.pt
        log.warning("%s; kept as %s, continuing from %s (iteration %d)", exc, aside.name, prev,
                    int(state["iteration"]))  # fmt: skip
        return state


def finish_run(trainer: Trainer, dataset: Any) -> SelfModel:
    """The end of a training into a run folder: the model's own error on its training images (the
    reference of damage detection) in meta["train_error"]; the surface level of a method that
    calibrates it, in meta["occupancy_level"]: from the training masks (TRBST's `level_from="masks"`),
    or from the training split's ground-truth meshes where it has them; then
    RUN/model.pt and RUN/summary.json."""
    model, out = trainer.model, trainer.out
    summary = training_summary(trainer, dataset)
    model.meta["train_error"] = {k: v for k, v in summary.items() if not k.startswith("val_")}
    mask_level = model.calibrate_on_training_masks(dataset)  # None unless the method's level is from masks
    if mask_level is not None:
        model.meta["occupancy_level"] = mask_level
        print(
            f"{model.method} surface level {mask_level['level']:.3g} "
            f"(silhouette IoU {mask_level['iou']:.3f} on {len(mask_level['frames'])} training views)"
        )
    if model.calibrates_surface and configs_with_meshes(dataset, "train"):
        level = model.calibrate_surface(labelled_points(dataset, model.scene_box, "train"))
        model.meta["occupancy_level"] = level
        print(
            f"{model.method} surface level {level['level']:.3g} "
            f"(inside IoU {level['iou']:.3f} on train meshes)"
        )
    if out is not None:
        model.save(out / "model.pt")
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    return model


def mask_error_down(trainer: Trainer, data: TrainImages, max_images: int = 256) -> tuple[float, int]:
    """The model's mask MSE on (a seeded subset of) these images at 1/N resolution over the whole image
    (N = train.error_downsample), and the number of images."""
    n = len(data)
    ids = torch.randperm(n, generator=torch.Generator().manual_seed(0))[: min(n, max_images)]
    blocks = ErrorGuidedPixelSampler(1, data.height, data.width, trainer.tcfg.error_downsample)
    rendered = trainer.render_masks_down(ids, blocks, data)
    errors = []
    for j, i in enumerate(ids.tolist()):
        down = blocks.downsample_mask(data.mask[i]).reshape(-1)
        errors.append(float(((rendered[j] - down) ** 2).mean()))
    return float(np.mean(errors)), len(errors)


def training_summary(trainer: Trainer, dataset: Any = None, max_images: int = 256) -> dict[str, float]:
    """The model's own mask error on its training images (`mask_error_down`): the reference of damage
    detection's "block" measure; and, where the dataset has a validation split (settings held out from
    training, for choosing settings on), the same on its images as "val_mask_mse_down"."""
    mse, n = mask_error_down(trainer, trainer.data, max_images)
    out = {"mask_mse_down": mse, "images": n, "iterations": trainer.iteration,
           "train_seconds": round(trainer.elapsed, 2)}  # fmt: skip
    if dataset is not None and dataset.split("val"):
        val_mse, n_val = mask_error_down(trainer, TrainImages(dataset, "val"), max_images)
        out.update(val_mask_mse_down=val_mse, val_images=n_val, val_settings=len(dataset.configs("val")))
    return out
