"""Damage detection (Sec. III-C of the paper): does the robot still look as the self-model predicts?

The model's mask error on new observations (`softnerf.tasks.damage.measure`) is compared with its own
error, by the same measure, on the motions of its original data that it was not fitted to (the
dataset's held-out configurations; its training views where there are none). New data of the intact
robot are such motions too, so their ratio is about 1 whatever the model's generalisation gap; against
the training views' error it would be the gap itself (1.8 for our `fast` model: docs/results/damage).

The statistic is two-sided. An image's error has two parts (`measure`): the *excess*, body predicted
where none is seen (a lost part), and the *missing*, body seen where none is predicted (a part bent or
added). Each is divided by the reference's same part:

    ratio = max(excess / excess_ref, missing / missing_ref);   damaged  <=>  ratio > threshold (1.5)

A model's own errors are mostly of one kind (ours is short at strong bends: missing), and a loss of body
adds the other, which the sum of both would bury. Each part's reference is taken as at least
`PART_FLOOR` of the whole reference, so that a kind of error the model hardly makes on its own data
cannot make a verdict out of noise. Where only the sum of the reference is known (a
number, or the block error stored at the end of training), the ratio is of the sums.

Detection needs masks only (a real robot has no ground-truth meshes); where the new data holds meshes,
the 3D metrics are reported too.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from softnerf.tasks.damage.measure import (
    CommandMapping,
    Measure,
    check_measure,
    heldout_split,
    mask_errors,
    mean_error,
    reference_error,
    select_frames,
    shape_metrics,
    stored_reference,
    stored_reference_parts,
)
from softnerf.utils import json_ready

DEFAULT_THRESHOLD = 1.5
PART_FLOOR = 0.25  # a part's reference is at least this share of the reference's sum


@dataclass
class DetectionReport:
    """The outcome of `detect`.

    Attributes:
        damaged: the verdict, ratio > threshold.
        new_error: mean mask MSE of the model on the new observations.
        reference_error: the model's own error on its original data, by the same measure.
        ratio: the statistic: max(excess_ratio, missing_ratio), or new_error / reference_error where the
            reference's parts are unknown (module docstring).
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
        excess_ratio, missing_ratio: each part's ratio to the reference's (None: parts unknown).
        reference_parts: the reference's (excess, missing), or None.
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
    excess_ratio: float | None = None
    missing_ratio: float | None = None
    reference_parts: tuple[float, float] | None = None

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
            f"({self.reference_source}); ratio {self.ratio:.2f}{self._parts()}, "
            f"threshold {self.threshold:.2f}; "
            f"{100 * self.flagged_share:.0f} % of configurations above it"
        )
        if self.shape:
            m = self.shape["mean"]
            text += (
                f"; 3D on {len(self.shape['per_config'])} configurations: "
                f"chamfer {m['chamfer_l1_cm']:.3f} cm, completion ratio {m['completion_ratio_2cm']:.1f} %"
            )
        return text

    def _parts(self) -> str:
        if self.excess_ratio is None or self.missing_ratio is None:
            return " (of the sums)"
        return f" (excess {self.excess_ratio:.2f}, missing {self.missing_ratio:.2f})"


def _ratio(new: float, ref: float) -> float:
    return new / ref if ref > 0 else (math.inf if new > 0 else 1.0)


def part_references(reference: float, parts: tuple[float, float] | None) -> tuple[float, float] | None:
    """The references the two parts are divided by: each part's own, at least PART_FLOOR of the sum."""
    return (
        None
        if parts is None
        else (max(parts[0], PART_FLOOR * reference), max(parts[1], PART_FLOOR * reference))
    )


def damage_ratio(excess: float, missing: float, reference: float, parts: tuple[float, float] | None) -> float:
    """The detection statistic of an error (excess, missing) against a reference of sum `reference` and
    parts `parts` (module docstring): the larger part ratio, or the ratio of the sums without parts."""
    refs = part_references(reference, parts)
    if refs is None:
        return _ratio(excess + missing, reference)
    return max(_ratio(excess, refs[0]), _ratio(missing, refs[1]))


def detect(
    model: Any,
    dataset: Any,
    reference: Any = None,
    threshold: float = DEFAULT_THRESHOLD,
    views: int | None = 4,
    max_configs: int | None = 32,
    split: str | None = None,
    reference_split: str | None = None,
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
            measure (`store_reference`); a number (its MSE) or an (excess, missing) pair, measured before
            by this measure; or the original dataset (a `Dataset`), on which it is computed now.
        threshold: damage is declared when the ratio (module docstring) exceeds it.
        views: images per configuration (evenly spaced over its views); None: all.
        max_configs: configurations of the new dataset (a seeded random subset; the reference dataset's
            too); None: all.
        split: which frames of the new dataset (None: all of them).
        reference_split: the split of a reference dataset (None: its held-out configurations where it has
            some, else its training views: `measure.heldout_split`).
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
    parts: tuple[float, float] | None = None
    if reference is None:
        ref = stored_reference(model, measure, downsample)
        if ref is None:
            raise ValueError(
                f"model.meta: no reference error stored for the {measure!r} measure (N={downsample}); pass "
                "the original dataset as reference (softnerf damage detect --reference DATA)"
                + ("" if measure == "block" else ", or use the training's own with measure='block'")
            )
        parts = stored_reference_parts(model, measure, downsample)
        source = "model.meta"
    elif isinstance(reference, numbers.Real | np.ndarray | tuple | list):
        values = [float(v) for v in np.atleast_1d(np.asarray(reference, dtype=np.float64)).reshape(-1)]
        if len(values) not in (1, 2) or not all(math.isfinite(v) and v >= 0 for v in values):
            raise ValueError(
                f"reference: expected an error >= 0 or an (excess, missing) pair of them, got {reference!r}"
            )
        parts = (values[0], values[1]) if len(values) == 2 else None
        ref, source = sum(values), "given"
    else:
        split_used = heldout_split(reference) if reference_split is None else reference_split
        parts = reference_error(
            model, reference, split_used, views, max_configs, measure, downsample, command_mapping, progress,
            parts=True,
        )  # fmt: skip
        ref, source = sum(parts), f"computed: {reference.root} ({split_used})"
    frames = select_frames(dataset, split, views, max_configs)
    if not frames:
        raise ValueError(f"{dataset.root}: no frames with masks" + (f" in split {split!r}" if split else ""))
    errs = mask_errors(model, dataset, frames, measure, downsample, command_mapping, progress, parts=True)
    new_parts = mean_error(errs)
    new = sum(new_parts)

    part_refs = part_references(ref, parts)
    ratio = damage_ratio(*new_parts, ref, parts)
    per_config = {c: float(np.mean([sum(e) for e in v])) for c, v in errs.items()}
    per_config_ratio = [damage_ratio(*np.mean(np.asarray(v), axis=0), ref, parts) for v in errs.values()]
    flagged = float(np.mean([r > threshold for r in per_config_ratio]))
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
        excess_ratio=None if part_refs is None else _ratio(new_parts[0], part_refs[0]),
        missing_ratio=None if part_refs is None else _ratio(new_parts[1], part_refs[1]),
        reference_parts=parts,
    )
