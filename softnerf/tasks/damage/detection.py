"""Damage detection (Sec. III-C of the paper): does the robot still look as the self-model predicts?

The model's mask error on new observations (`softnerf.tasks.damage.measure`) is compared with its own
error on its original data, by the same measure:

    ratio = new error / reference error;   damaged  <=>  ratio > threshold (default 1.5)

The threshold lies between the ratios measured on fresh data of the intact robot and on a damaged one
(docs/results/damage). A model's error on new motions also exceeds its training error by its
generalisation gap, which must stay well below the threshold; and a model whose own error is much larger
than what a lost part of the body adds cannot see the damage. Detection needs masks only (a real robot
has no ground-truth meshes); where the new data holds meshes, the 3D metrics are reported too.

The reference is computed on request on the original dataset (its train split: what the model was
fitted to), given as a number, or read from `model.meta` (`store_reference`; for "block", the error
stored at the end of training).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from softnerf.tasks.damage.measure import (
    CommandMapping,
    Measure,
    check_measure,
    mask_errors,
    mean_error,
    reference_error,
    select_frames,
    shape_metrics,
    stored_reference,
)
from softnerf.utils import json_ready

DEFAULT_THRESHOLD = 1.5


@dataclass
class DetectionReport:
    """The outcome of `detect`.

    Attributes:
        damaged: the verdict, ratio > threshold.
        new_error: mean mask MSE of the model on the new observations.
        reference_error: the model's own error on its original data, by the same measure.
        ratio: new_error / reference_error.
        threshold: the ratio above which damage is declared.
        reference_source: "model.meta", "given" or "computed: <dataset> (<split>)".
        measure: "point" or "block" (softnerf.tasks.damage.measure); downsample: N (None: per image,
            automatic).
        frames: images compared; configs: their configurations.
        per_config: configuration id -> mean error of its images.
        flagged_share: share of configurations whose own ratio exceeds the threshold.
        command_mapping: how the new cable lengths were mapped into the model's range.
        shape: 3D metrics (softnerf.eval.metrics) on configurations with ground-truth meshes, or {}.
        seconds: wall time.
        data: the new dataset's folder.
    """

    damaged: bool
    new_error: float
    reference_error: float
    ratio: float
    threshold: float
    reference_source: str
    measure: str
    downsample: int | None
    frames: int
    configs: int
    per_config: dict[int, float]
    flagged_share: float
    command_mapping: str
    shape: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    data: str = ""

    def to_dict(self) -> dict[str, Any]:
        """A strict-JSON-ready dictionary (non-finite numbers as None)."""
        return json_ready(dataclasses.asdict(self))

    def summary(self) -> str:
        """One paragraph for the terminal."""
        verdict = "DAMAGE DETECTED" if self.damaged else "no damage detected"
        n = "auto" if self.downsample is None else self.downsample
        text = (
            f"{verdict}: mask MSE ({self.measure} measure, N={n}) on {self.frames} new images of "
            f"{self.configs} configurations {self.new_error:.5f} vs reference {self.reference_error:.5f} "
            f"({self.reference_source}); ratio {self.ratio:.2f} (threshold {self.threshold:.2f}); "
            f"{100 * self.flagged_share:.0f} % of configurations above it"
        )
        if self.shape:
            m = self.shape["mean"]
            text += (
                f"; 3D on {len(self.shape['per_config'])} configurations: "
                f"chamfer {m['chamfer_l1_cm']:.3f} cm, completion ratio {m['completion_ratio_2cm']:.1f} %"
            )
        return text


def detect(
    model: Any,
    dataset: Any,
    reference: Any = None,
    threshold: float = DEFAULT_THRESHOLD,
    views: int | None = 4,
    max_configs: int | None = 32,
    split: str | None = None,
    reference_split: str = "train",
    measure: Measure = "point",
    downsample: int | None = None,
    mesh_configs: int = 3,
    mesh_resolution: int = 128,
    command_mapping: CommandMapping = "range",
    progress: bool = False,
) -> DetectionReport:
    """Does the robot of `dataset` still match the model? (module docstring)

    Args:
        model: a self-model (`SelfModel`, or anything with `render_pixels`, `cable_length_range`, and for
            the 3D metrics `mesh`).
        dataset: the new observations (`softnerf.data.Dataset`).
        reference: the model's own error on its original data: None: stored in `model.meta` for this
            measure (`stored_reference`); a number: measured before by this measure; or the original
            dataset (a `Dataset`), on which it is computed now.
        threshold: damage is declared when new error / reference error exceeds it.
        views: images per configuration (evenly spaced over its views); None: all.
        max_configs: configurations of the new dataset (a seeded random subset; the reference dataset's
            too); None: all.
        split: which frames of the new dataset (None: all of them).
        reference_split: the split of a reference dataset (default "train": what the model was fitted to).
        measure: "point" (default) or "block" (softnerf.tasks.damage.measure).
        downsample: N (default: point: about 25 x 25 points per image; block: the model's training N).
        mesh_configs: configurations with ground-truth meshes on which the 3D metrics are computed (0: none).
        mesh_resolution: grid points per axis of the predicted meshes.
        command_mapping: "range" or "none" (softnerf.tasks.damage.measure).
        progress: show progress bars.

    Raises:
        ValueError: no reference available, no frames, or a bad threshold or measure.
    """
    t0 = time.perf_counter()
    if not threshold > 0:
        raise ValueError(f"threshold: must be > 0, got {threshold}")
    check_measure(measure)
    if reference is None:
        ref = stored_reference(model, measure, downsample)
        if ref is None:
            raise ValueError(
                f"model.meta: no reference error stored for the {measure!r} measure (N={downsample}); pass "
                "the original dataset as reference (softnerf damage detect --reference DATA)"
                + ("" if measure == "block" else ", or use the training's own with measure='block'")
            )
        source = "model.meta"
    elif isinstance(reference, int | float):
        ref, source = float(reference), "given"
        if not (math.isfinite(ref) and ref >= 0):
            raise ValueError(f"reference: a reference error must be a finite number >= 0, got {reference}")
    else:
        ref = reference_error(
            model, reference, reference_split, views, max_configs, measure, downsample, command_mapping,
            progress,
        )  # fmt: skip
        source = f"computed: {reference.root} ({reference_split})"
    frames = select_frames(dataset, split, views, max_configs)
    if not frames:
        raise ValueError(f"{dataset.root}: no frames with masks" + (f" in split {split!r}" if split else ""))
    errs = mask_errors(model, dataset, frames, measure, downsample, command_mapping, progress)
    new = mean_error(errs)
    per_config = {c: float(np.mean(v)) for c, v in errs.items()}
    ratio = new / ref if ref > 0 else (math.inf if new > 0 else 1.0)
    flagged = float(np.mean([(v / ref if ref > 0 else math.inf) > threshold for v in per_config.values()]))
    shape: dict[str, Any] = {}
    if mesh_configs > 0 and hasattr(model, "mesh"):
        with_mesh = [c for c in sorted(per_config) if dataset.mesh_path(c) is not None][:mesh_configs]
        shape = shape_metrics(model, dataset, with_mesh, mesh_resolution, command_mapping=command_mapping)
    return DetectionReport(
        damaged=bool(ratio > threshold),
        new_error=new,
        reference_error=ref,
        ratio=ratio,
        threshold=threshold,
        reference_source=source,
        measure=measure,
        downsample=downsample,
        frames=len(frames),
        configs=len(per_config),
        per_config=per_config,
        flagged_share=flagged,
        command_mapping=command_mapping,
        shape=shape,
        seconds=time.perf_counter() - t0,
        data=str(dataset.root),
    )
