"""Pixel samplers: uniform, and the error-guided adaptive sampler of Sec. II-C.

Error-guided sampling: each training image keeps an error map E = |M_render - M_down| at 1/N of its
resolution (M_down: the input mask averaged over N x N blocks; M_render: the model's mask rendered
through the blocks' centres). The map is up-sampled to full size by nearest neighbour (each block's
error spread over its N x N pixels) and normalised into a PDF; a pixel is drawn by choosing a block by
its error, then a pixel inside it uniformly, which is exactly a draw from the up-sampled PDF.
"""

from __future__ import annotations

import math

import torch


class UniformPixelSampler:
    def __init__(self, height: int, width: int):
        self.height, self.width = height, width

    def sample(self, image_ids: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
        """-> (len(image_ids) * n, 3) rows of (image, column, row)."""
        B = image_ids.shape[0]
        cols = torch.randint(0, self.width, (B, n), generator=generator)
        rows = torch.randint(0, self.height, (B, n), generator=generator)
        ids = image_ids[:, None].expand(B, n)
        return torch.stack([ids, cols, rows], dim=-1).reshape(-1, 3)


class ErrorGuidedPixelSampler:
    def __init__(self, n_images: int, height: int, width: int, downsample: int, floor: float = 1e-3):
        self.height, self.width, self.N = height, width, downsample
        self.h, self.w = math.ceil(height / downsample), math.ceil(width / downsample)
        self.floor = floor
        self.error_maps = torch.ones(n_images, self.h, self.w)
        self.updated_at = torch.full((n_images,), -1, dtype=torch.long)  # iteration of the last refresh

    @property
    def ready(self) -> bool:
        return bool((self.updated_at >= 0).any())

    def block_pixels(self) -> torch.Tensor:
        """(h * w, 2) pixel coordinates (column, row) of the blocks' centres, fractional, such that the
        ray-generator's +0.5 lands on the block centre."""
        rows = torch.arange(self.h, dtype=torch.float32) * self.N + min(self.N, self.height) / 2 - 0.5
        cols = torch.arange(self.w, dtype=torch.float32) * self.N + min(self.N, self.width) / 2 - 0.5
        rr, cc = torch.meshgrid(
            rows.clamp(max=self.height - 1), cols.clamp(max=self.width - 1), indexing="ij"
        )
        return torch.stack([cc.reshape(-1), rr.reshape(-1)], dim=-1)

    def downsample_mask(self, mask: torch.Tensor) -> torch.Tensor:
        """(H, W) bool/uint8 mask -> (h, w) block averages in [0, 1]."""
        m = mask.float()[None, None]
        pad_h, pad_w = self.h * self.N - self.height, self.w * self.N - self.width
        if pad_h or pad_w:  # blocks at the border average only their real pixels
            ones = torch.nn.functional.pad(torch.ones_like(m), (0, pad_w, 0, pad_h))
            m = torch.nn.functional.pad(m, (0, pad_w, 0, pad_h))
            return (torch.nn.functional.avg_pool2d(m, self.N) / torch.nn.functional.avg_pool2d(ones, self.N))[
                0, 0
            ]
        return torch.nn.functional.avg_pool2d(m, self.N)[0, 0]

    def update(
        self, image_id: int, rendered_down: torch.Tensor, mask_down: torch.Tensor, iteration: int
    ) -> None:
        self.error_maps[image_id] = (rendered_down.reshape(self.h, self.w).cpu() - mask_down.cpu()).abs()
        self.updated_at[image_id] = iteration

    def stalest(self, k: int) -> torch.Tensor:
        """The k images refreshed longest ago (never-refreshed first)."""
        return torch.argsort(self.updated_at, stable=True)[:k]

    def sample(self, image_ids: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
        """-> (len(image_ids) * n, 3) rows of (image, column, row) drawn from each image's PDF."""
        B = image_ids.shape[0]
        err = self.error_maps[image_ids].reshape(B, -1) + self.floor
        # blocks at the border are smaller: weight each block's PDF mass by its pixel count
        block = torch.multinomial(
            err * self._block_area().reshape(1, -1), n, replacement=True, generator=generator
        )
        by, bx = block // self.w, block % self.w
        r0, c0 = by * self.N, bx * self.N
        bh = (self.height - r0).clamp(max=self.N)
        bw = (self.width - c0).clamp(max=self.N)
        rows = r0 + (torch.rand(B, n, generator=generator) * bh).long()
        cols = c0 + (torch.rand(B, n, generator=generator) * bw).long()
        ids = image_ids[:, None].expand(B, n)
        return torch.stack([ids, cols, rows], dim=-1).reshape(-1, 3)

    def _block_area(self) -> torch.Tensor:
        rows = (self.height - torch.arange(self.h) * self.N).clamp(max=self.N)
        cols = (self.width - torch.arange(self.w) * self.N).clamp(max=self.N)
        return (rows[:, None] * cols[None, :]).float()

    def state_dict(self) -> dict:
        return {"error_maps": self.error_maps.clone(), "updated_at": self.updated_at.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.error_maps.copy_(state["error_maps"])
        self.updated_at.copy_(state["updated_at"])
