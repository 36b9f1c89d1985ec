"""Pixel samplers: uniform, uniform inside the silhouette's box, and the error-guided adaptive sampler
of Sec. II-C, over the whole image (the paper's) or over the silhouette's box (ours).

The box sampler (ours) draws pixels uniformly from each image's silhouette bounding box, grown by a
fraction of its size: the robot covers ~1.5 % of a frame, so uniform rays mostly see background. The
trainer keeps uniform rays over the whole frame too, so the background is sampled sparsely, never not.

Error-guided sampling: each training image keeps an error map E = |M_render - M_down| at 1/N of its
resolution (M_down: the input mask averaged over N x N blocks; M_render: the model's mask rendered
through the blocks' centres). The map is up-sampled to full size by nearest neighbour (each block's
error spread over its N x N pixels) and normalised into a PDF; a pixel is drawn by choosing a block by
its error, then a pixel inside it uniformly, which is exactly a draw from the up-sampled PDF.

The box map (ours, `BoxErrorPixelSampler`) splits each image's grown silhouette box into B x B blocks
instead, so the block size follows the robot's size in the image. At 200 px with N = 20 the robot
spans 2-3 of the paper's blocks; the paper's images (1300 px, N = 20) give it about 20 times more.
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


class ConfigErrorSampler:
    """Which images a step trains on (ours; the paper draws them uniformly). Each configuration keeps a
    running mean of the mask error of its rays in the steps that drew it, |M_render - M| averaged over
    an image's rays, with weight `rate` for each new image. A share of each step's images is drawn by
    that error: a configuration with probability proportional to it, then one of its images uniformly.
    The rest are drawn uniformly over all images, so every configuration keeps being seen.

    The error is a configuration's, not an image's: with ~100 configurations x ~60 views and 8 images
    a step, an image is drawn a few times in a `fast` training, a configuration a few hundred times.
    Configurations not drawn yet keep the initial value 1 (the largest a mask error can be), so they are
    the likeliest to be drawn until they have been seen."""

    def __init__(self, configs: torch.Tensor, rate: float = 0.1):
        # configs: (n_images,) configuration id of each image
        self.config_ids, self.config_of_image = torch.unique(configs.long(), return_inverse=True)
        self.images_of = [torch.nonzero(self.config_of_image == k)[:, 0] for k in range(len(self.config_ids))]
        self.error = torch.ones(len(self.config_ids))  # per configuration, in the order of config_ids
        self.rate = rate

    def update(self, image_ids: torch.Tensor, ray_errors: torch.Tensor) -> None:
        """Fold in one step: `ray_errors` (R,) with `image_ids` (R,) the image of each ray."""
        images, inverse = torch.unique(image_ids.cpu(), return_inverse=True)
        per_image = torch.zeros(len(images)).index_add_(0, inverse, ray_errors.detach().float().cpu())
        per_image /= torch.bincount(inverse, minlength=len(images)).clamp(min=1)
        for image, err in zip(images.tolist(), per_image.tolist(), strict=True):
            k = int(self.config_of_image[image])
            self.error[k] += self.rate * (err - self.error[k])

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """n image ids: configurations drawn by their error, then an image of each uniformly."""
        configs = torch.multinomial(self.error.clamp(min=1e-6), n, replacement=True, generator=generator)
        out = []
        for k in configs.tolist():
            images = self.images_of[k]
            out.append(images[torch.randint(0, len(images), (1,), generator=generator)])
        return torch.cat(out)

    def state_dict(self) -> dict:
        return {"error": self.error.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.error.copy_(state["error"])


class BoxErrorPixelSampler(ErrorGuidedPixelSampler):
    """The error map over each image's grown silhouette box (`SilhouetteBoxSampler.boxes`): B x B blocks
    whose edges are the box's split into B near-equal integer parts (a block of a box narrower than B
    pixels can be empty: it has no area and is never drawn). Drawn as `ErrorGuidedPixelSampler` draws,
    from these edges."""

    def __init__(self, boxes: torch.Tensor, height: int, width: int, blocks: int, floor: float = 1e-3):
        # the parent's maps at N = max(height, width) are 1 x 1 blocks: replaced below, never full size
        super().__init__(boxes.shape[0], height, width, max(height, width), floor)
        self.h = self.w = int(blocks)
        self.error_maps = torch.ones(boxes.shape[0], self.h, self.w)
        steps = torch.arange(self.h + 1, dtype=torch.float64) / self.h
        c0, r0, c1, r1 = boxes.double().unbind(-1)
        self.col_edges = (c0[:, None] + steps * (c1 - c0)[:, None]).round().long()  # (n, B + 1)
        self.row_edges = (r0[:, None] + steps * (r1 - r0)[:, None]).round().long()

    def _block_edges(self, image_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.col_edges[image_ids], self.row_edges[image_ids]

    def block_pixels(self, image_id: int = 0) -> torch.Tensor:
        """(B * B, 2) pixel coordinates (column, row) of image `image_id`'s block centres, row-major."""
        cols, rows = self.col_edges[image_id].float(), self.row_edges[image_id].float()
        cc = (0.5 * (cols[:-1] + cols[1:]) - 0.5).clamp(0, self.width - 1)
        rr = (0.5 * (rows[:-1] + rows[1:]) - 0.5).clamp(0, self.height - 1)
        r, c = torch.meshgrid(rr, cc, indexing="ij")
        return torch.stack([c.reshape(-1), r.reshape(-1)], dim=-1)

    def downsample_mask(self, mask: torch.Tensor, image_id: int = 0) -> torch.Tensor:
        """(H, W) mask -> (B, B) averages over image `image_id`'s blocks (0 for an empty block)."""
        m = torch.as_tensor(mask) > 0
        integral = torch.zeros(self.height + 1, self.width + 1, dtype=torch.float64)
        integral[1:, 1:] = m.double().cumsum(0).cumsum(1)
        cols, rows = self.col_edges[image_id], self.row_edges[image_id]
        r0, r1, c0, c1 = rows[:-1, None], rows[1:, None], cols[None, :-1], cols[None, 1:]
        total = integral[r1, c1] - integral[r0, c1] - integral[r1, c0] + integral[r0, c0]
        area = ((r1 - r0) * (c1 - c0)).double()
        return torch.where(area > 0, total / area.clamp(min=1), torch.zeros_like(total)).float()
