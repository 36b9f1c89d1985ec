"""Damage detection and recovery on a self-model (Sec. III-C of the paper): `measure` (mask errors, the
reference error, 3D metrics), `detection` (`detect`), `recovery` (`recover`)."""

from softnerf.tasks.damage.detection import DEFAULT_THRESHOLD, PART_FLOOR, DetectionReport, detect
from softnerf.tasks.damage.measure import (
    GRID_POINTS,
    frame_mask_error_parts,
    grid_pixels,
    heldout_split,
    map_cable_lengths,
    mask_errors,
    mean_error,
    measure_n,
    model_downsample,
    reference_error,
    select_frames,
    shape_metrics,
    store_reference,
    stored_reference,
    stored_reference_parts,
)
from softnerf.tasks.damage.recovery import (
    CURVE_FIELDS,
    RecoveryResult,
    commands_in_model_space,
    plot_curve,
    recover,
    recovery_config,
    write_curve,
)

__all__ = [
    "CURVE_FIELDS",
    "DEFAULT_THRESHOLD",
    "GRID_POINTS",
    "PART_FLOOR",
    "DetectionReport",
    "RecoveryResult",
    "commands_in_model_space",
    "detect",
    "frame_mask_error_parts",
    "grid_pixels",
    "heldout_split",
    "map_cable_lengths",
    "mask_errors",
    "mean_error",
    "measure_n",
    "model_downsample",
    "plot_curve",
    "recover",
    "recovery_config",
    "reference_error",
    "select_frames",
    "shape_metrics",
    "store_reference",
    "stored_reference",
    "stored_reference_parts",
    "write_curve",
]
