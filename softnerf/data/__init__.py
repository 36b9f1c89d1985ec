"""Cameras and rays, the dataset format (read/write), the multi-view renderer and dataset generation."""

from softnerf.data.cameras import Camera, CameraError, camera_rig, look_at
from softnerf.data.dataset import (
    Dataset,
    DatasetError,
    DatasetNotFoundError,
    DatasetWriter,
    Frame,
    load_dataset,
)
from softnerf.data.simulate import PRESETS, SimulateConfig, simulate_dataset

__all__ = [
    "Camera",
    "CameraError",
    "Dataset",
    "DatasetError",
    "DatasetNotFoundError",
    "DatasetWriter",
    "Frame",
    "PRESETS",
    "SimulateConfig",
    "camera_rig",
    "load_dataset",
    "look_at",
    "simulate_dataset",
]
