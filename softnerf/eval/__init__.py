"""Evaluation: mesh extraction (marching cubes), Table I metrics (cm), mask metrics, reports."""

from softnerf.eval.evaluate import evaluate, format_table
from softnerf.eval.metrics import mask_metrics, mean_metrics, mesh_metrics
from softnerf.render.mesh import extract_mesh, extract_mesh_occupancy, sample_grid

__all__ = [
    "evaluate",
    "extract_mesh",
    "extract_mesh_occupancy",
    "format_table",
    "mask_metrics",
    "mean_metrics",
    "mesh_metrics",
    "sample_grid",
]
