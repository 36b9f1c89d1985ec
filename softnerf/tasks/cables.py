"""Cable lengths <-> unit coordinates u in [0, 1] over a cable-length range ((C, 2), [min, max] per
cable): the one place where the tasks rescale cable lengths. The planner searches in u; the commands of
another robot (or dataset) are mapped into a model's range through u."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def to_unit(lengths: Any, cable_range: Any) -> np.ndarray:
    """Cable lengths (..., C) in metres -> u (..., C); a cable whose range is empty keeps u = length - min."""
    r = np.asarray(cable_range, dtype=np.float64)
    width = r[:, 1] - r[:, 0]
    return (np.asarray(lengths, dtype=np.float64) - r[:, 0]) / np.where(width > 0, width, 1.0)


def from_unit(u: Any, cable_range: Any) -> Any:
    """u (..., C) -> cable lengths in metres; numpy in gives numpy out, torch in gives torch out (in u's
    dtype and device, differentiable in u)."""
    r = np.asarray(cable_range, dtype=np.float64)
    lo, width = r[:, 0], r[:, 1] - r[:, 0]
    if isinstance(u, torch.Tensor):
        return torch.as_tensor(lo, dtype=u.dtype, device=u.device) + u * torch.as_tensor(
            width, dtype=u.dtype, device=u.device
        )
    return lo + u * width
