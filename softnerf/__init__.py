"""SoftNeRF: a cable-conditioned neural SDF self-model of a soft robot, learned from images and masks.

The public API is small; heavy modules are imported on first use:
    SelfModel        the trained plug-in (sdf, mesh, render)
    TrunkSpec        the simulated trunk robot; simulate_shape(spec, cable_lengths)
    load_dataset     read and check a dataset folder
    simulate         write a simulated multi-view dataset
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "SelfModel": ("softnerf.model.selfmodel", "SelfModel"),
    "TrunkSpec": ("softnerf.robot", "TrunkSpec"),
    "simulate_shape": ("softnerf.robot", "simulate_shape"),
    "Dataset": ("softnerf.data", "Dataset"),
    "load_dataset": ("softnerf.data", "load_dataset"),
    "simulate": ("softnerf.data.simulate", "simulate_dataset"),
    "Config": ("softnerf.config", "Config"),
}

__all__ = [*_LAZY, "__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'softnerf' has no attribute {name!r}")
