"""Block maths of an image split into N x N pixel blocks: the grid of the error maps (Sec. II-C) and of
the damage detector's masks. An image of H x W pixels has h = ceil(H / N) rows and w = ceil(W / N)
columns of blocks; the last row and column may be smaller and then average only their real pixels."""

from __future__ import annotations

import math

import numpy as np
import torch


def block_grid(height: int, width: int, n: int) -> tuple[int, int]:
    """(h, w): the number of block rows and columns."""
    if int(n) < 1:
        raise ValueError(f"block size N must be >= 1, got {n}")
    return math.ceil(height / n), math.ceil(width / n)


def block_centres(height: int, width: int, n: int) -> torch.Tensor:
    """(h * w, 2) pixel coordinates (column, row) of the blocks' centres, row-major and fractional, such
    that the ray generator's +0.5 lands on the centre (clamped into the image for a partial block)."""
    h, w = block_grid(height, width, n)
    rows = torch.arange(h, dtype=torch.float32) * n + min(n, height) / 2 - 0.5
    cols = torch.arange(w, dtype=torch.float32) * n + min(n, width) / 2 - 0.5
    rr, cc = torch.meshgrid(rows.clamp(max=height - 1), cols.clamp(max=width - 1), indexing="ij")
    return torch.stack([cc.reshape(-1), rr.reshape(-1)], dim=-1)


def block_area(height: int, width: int, n: int) -> torch.Tensor:
    """(h, w) number of real pixels in each block."""
    h, w = block_grid(height, width, n)
    rows = (height - torch.arange(h) * n).clamp(max=n)
    cols = (width - torch.arange(w) * n).clamp(max=n)
    return (rows[:, None] * cols[None, :]).float()


def block_average(mask: torch.Tensor | np.ndarray, n: int) -> torch.Tensor:
    """(H, W) bool / uint8 / float mask -> (h, w) float32 block averages (a uint8 mask counts pixels
    above 0 as 1). Numpy in gives a torch tensor out."""
    m = torch.as_tensor(np.asarray(mask) if isinstance(mask, np.ndarray) else mask)
    if m.dtype == torch.uint8 or m.dtype == torch.bool:
        m = (m > 0).float()
    m = m.float()
    H, W = m.shape
    h, w = block_grid(H, W, n)
    padded = torch.nn.functional.pad(m, (0, w * n - W, 0, h * n - H))
    padded_mean = torch.nn.functional.avg_pool2d(padded[None, None], n)[0, 0]
    return padded_mean / (block_area(H, W, n) / (n * n))  # over the real pixels of each block
