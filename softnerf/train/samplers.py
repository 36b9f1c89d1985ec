"""Pixel samplers: uniform, uniform inside the silhouette's box, and the error-guided adaptive sampler
of Sec. II-C.

The box sampler (ours) draws pixels uniformly from each image's silhouette bounding box, grown by a
fraction of its size: the robot covers ~1.5 % of a frame, so uniform rays mostly see background. The
trainer keeps uniform rays over the whole frame too, so the background is sampled sparsely, never not.

Error-guided sampling: each training image keeps an error map E = |M_render - M_down| at 1/N of its
resolution (M_down: the input mask averaged over N x N blocks; M_render: the model's mask rendered
through the blocks' centres). The map is up-sampled to full size by nearest neighbour (each block's
error spread over its N x N pixels) and normalised into a PDF; a pixel is drawn by choosing a block by
its error, then a pixel inside it uniformly, which is exactly a draw from the up-sampled PDF.
"""

from __future__ import annotations

import torch

from softnerf.data.blocks import block_average, block_centres, block_grid


class UniformPixelSampler:
    def __init__(self, height: int, width: int):
        self.height, self.width = height, width

    def sample(
        self, image_ids: torch.Tensor, n: int, generator: torch.Generator, centre_half: bool = False
    ) -> torch.Tensor:
        """-> (len(image_ids) * n, 3) rows of (image, column, row); with `centre_half`, only from the
        centre half of the image (rows and columns from a quarter to three quarters)."""
        B = image_ids.shape[0]
        r0, c0 = (round(self.height / 4), round(self.width / 4)) if centre_half else (0, 0)
        cols = torch.randint(c0, self.width - c0, (B, n), generator=generator)
        rows = torch.randint(r0, self.height - r0, (B, n), generator=generator)
        ids = image_ids[:, None].expand(B, n)
        return torch.stack([ids, cols, rows], dim=-1).reshape(-1, 3)


class SilhouetteBoxSampler:
    """Uniform pixels inside each image's silhouette box, (col0, row0, col1, row1) exclusive, grown on
    every side by `margin` times the box's larger side (clipped to the image). An empty mask's box is
    the whole image."""

    def __init__(self, masks: torch.Tensor, margin: float):
        n, height, width = masks.shape
        boxes = torch.tensor([[0, 0, width, height]] * n, dtype=torch.long)
        cols_any, rows_any = masks.amax(dim=1) > 0, masks.amax(dim=2) > 0  # (n, W), (n, H)
        for i in range(n):
            cols, rows = cols_any[i].nonzero()[:, 0], rows_any[i].nonzero()[:, 0]
            if cols.numel() == 0:
                continue
            c0, c1, r0, r1 = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
            grow = int(round(margin * max(c1 - c0, r1 - r0)))
            boxes[i] = torch.tensor([max(0, c0 - grow), max(0, r0 - grow),
                                     min(width, c1 + grow), min(height, r1 + grow)])  # fmt: skip
        self.boxes = boxes

    def sample(self, image_ids: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
        """-> (len(image_ids) * n, 3) rows of (image, column, row)."""
        B = image_ids.shape[0]
        c0, r0, c1, r1 = self.boxes[image_ids].unbind(-1)
        cols = c0[:, None] + (torch.rand(B, n, generator=generator) * (c1 - c0)[:, None]).long()
        rows = r0[:, None] + (torch.rand(B, n, generator=generator) * (r1 - r0)[:, None]).long()
        ids = image_ids[:, None].expand(B, n)
        return torch.stack([ids, cols, rows], dim=-1).reshape(-1, 3)


class ErrorGuidedPixelSampler:
    def __init__(self, n_images: int, height: int, width: int, downsample: int, floor: float = 1e-3):
        self.height, self.width, self.N = height, width, downsample
        self.h, self.w = block_grid(height, width, downsample)
        self.floor = floor
        self.error_maps = torch.ones(n_images, self.h, self.w)
        self.updated_at = torch.full((n_images,), -1, dtype=torch.long)  # iteration of the last refresh

    @property
    def ready(self) -> bool:
        return bool((self.updated_at >= 0).any())

    def block_pixels(self, image_id: int = 0) -> torch.Tensor:
        """(h * w, 2) pixel coordinates (column, row) of the blocks' centres (`block_centres`); the same
        for every image."""
        return block_centres(self.height, self.width, self.N)

    def downsample_mask(self, mask: torch.Tensor, image_id: int = 0) -> torch.Tensor:
        """(H, W) bool/uint8 mask -> (h, w) block averages in [0, 1]."""
        return block_average(mask, self.N)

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
        col_edges, row_edges = self._block_edges(image_ids)
        widths, heights = col_edges[:, 1:] - col_edges[:, :-1], row_edges[:, 1:] - row_edges[:, :-1]
        # blocks differ in size (at the border, or in a box): weight each block's PDF mass by its pixels
        area = (heights[:, :, None] * widths[:, None, :]).reshape(B, -1).float()
        err = self.error_maps[image_ids].reshape(B, -1) + self.floor
        block = torch.multinomial(err * area, n, replacement=True, generator=generator)
        by, bx = block // self.w, block % self.w
        rows = (
            row_edges.gather(1, by) + (torch.rand(B, n, generator=generator) * heights.gather(1, by)).long()
        )
        cols = col_edges.gather(1, bx) + (torch.rand(B, n, generator=generator) * widths.gather(1, bx)).long()
        ids = image_ids[:, None].expand(B, n)
        return torch.stack([ids, cols, rows], dim=-1).reshape(-1, 3)

    def _block_edges(self, image_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel edges of the blocks' columns (len, w + 1) and rows (len, h + 1) in these images: every
        N pixels, the last block cut by the image's border."""
        cols = (torch.arange(self.w + 1) * self.N).clamp(max=self.width)
        rows = (torch.arange(self.h + 1) * self.N).clamp(max=self.height)
        B = image_ids.shape[0]
        return cols.expand(B, -1), rows.expand(B, -1)

    def state_dict(self) -> dict:
        return {"error_maps": self.error_maps.clone(), "updated_at": self.updated_at.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.error_maps.copy_(state["error_maps"])
        self.updated_at.copy_(state["updated_at"])
