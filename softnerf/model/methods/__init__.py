"""The self-model methods, one class each, chosen by `Config.method`."""

from __future__ import annotations

import numpy as np

from softnerf.config import Config
from softnerf.model.methods.base import Losses, RayOptions, SelfModelNet
from softnerf.model.methods.softnerf import SoftNeRF
from softnerf.model.methods.trbst import TRBST, TRBSTField

METHODS: dict[str, type[SelfModelNet]] = {cls.name: cls for cls in (SoftNeRF, TRBST)}


def make_network(cfg: Config, scene_box: np.ndarray, cable_length_range: np.ndarray) -> SelfModelNet:
    """The network of `cfg.method`."""
    if cfg.method not in METHODS:
        raise ValueError(f"config.method: unknown method {cfg.method!r} (one of {', '.join(METHODS)})")
    return METHODS[cfg.method](cfg, scene_box, cable_length_range)


__all__ = [
    "METHODS",
    "TRBST",
    "Losses",
    "RayOptions",
    "SelfModelNet",
    "SoftNeRF",
    "TRBSTField",
    "make_network",
]
