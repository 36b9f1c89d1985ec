"""The pixel samplers against their distributions (Sec. II-C): a chi-square test of many draws against
the PDF each must follow. A sampler that draws from a rotated, transposed or ignored error map, or
not uniformly inside a block, fails here."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import chisquare

from softnerf.train.samplers import ErrorGuidedPixelSampler, SilhouetteBoxSampler, UniformPixelSampler

H, W, N = 45, 65, 10  # 5 x 7 blocks, the last row and column cut by the border (5 and 5 pixels)
DRAWS = 400_000


def _pixel_counts(idx: torch.Tensor) -> np.ndarray:
    flat = (idx[:, 2] * W + idx[:, 1]).numpy()
    return np.bincount(flat, minlength=H * W).astype(np.float64)


def _p(counts: np.ndarray, pdf: np.ndarray | None = None) -> float:
    """The chi-square test's p-value of the counts against a PDF (default: uniform)."""
    pdf = np.full(len(counts), 1.0) if pdf is None else np.asarray(pdf, dtype=np.float64)
    return float(chisquare(counts, pdf * (counts.sum() / pdf.sum())).pvalue)


def _known_map() -> torch.Tensor:
    """A synthetic error map: a bright patch in the top-left corner block, a dimmer one at the bottom
    edge, a gradient elsewhere; not symmetric under rotation or transposition."""
    err = torch.linspace(0.0, 0.05, 35).reshape(5, 7)
    err[0, 0] = 1.0
    err[4, 2] = 0.4
    return err


def _expected_pdf(err: torch.Tensor, floor: float) -> np.ndarray:
    """The up-sampled PDF over pixels: each block's error (plus the floor) spread over its pixels."""
    rows = np.minimum(np.arange(H) // N, err.shape[0] - 1)
    cols = np.minimum(np.arange(W) // N, err.shape[1] - 1)
    pdf = (err.double().numpy() + floor)[rows[:, None], cols[None, :]]
    return (pdf / pdf.sum()).reshape(-1)


def _draw_error_guided(err: torch.Tensor, floor: float = 1e-3) -> np.ndarray:
    sampler = ErrorGuidedPixelSampler(2, H, W, N, floor)
    # the map comes from a render and a mask, as in training: |rendered - mask| per block
    mask_down = torch.zeros(5, 7)
    mask_down[0, 0] = 1.0
    rendered = (mask_down - err).abs()  # so |rendered - mask_down| = err
    sampler.update(1, rendered.reshape(-1), mask_down, iteration=0)
    gen = torch.Generator().manual_seed(0)
    idx = sampler.sample(torch.ones(DRAWS // 1000, dtype=torch.long), 1000, gen)
    assert (idx[:, 0] == 1).all()
    return _pixel_counts(idx)


def test_error_guided_rays_land_in_proportion_to_the_error_map():
    err = _known_map()
    counts = _draw_error_guided(err)
    assert _p(counts, _expected_pdf(err, 1e-3)) > 1e-3
    # the bright corner block gets its share: (1 + floor) / total mass, over its 100 pixels
    corner = counts.reshape(H, W)[:N, :N].sum() / counts.sum()
    assert corner == pytest.approx(_expected_pdf(err, 1e-3).reshape(H, W)[:N, :N].sum(), abs=0.005)


@pytest.mark.parametrize(
    "wrong",
    [lambda e: torch.rot90(e, 2), lambda e: e.flip(1), lambda e: torch.ones_like(e)],
    ids=["rotated-180", "mirrored", "ignored"],
)
def test_the_same_test_rejects_a_sampler_that_reads_the_map_wrongly(wrong):
    """The oracle above is sharp: draws from a wrongly read map fail it."""
    err = _known_map()
    counts = _draw_error_guided(wrong(err))
    assert _p(counts, _expected_pdf(err, 1e-3)) < 1e-12


def test_a_zero_map_draws_uniformly_by_the_floor():
    counts = _draw_error_guided(torch.zeros(5, 7))
    assert _p(counts) > 1e-3


def test_uniform_rays_cover_every_pixel_alike():
    gen = torch.Generator().manual_seed(1)
    idx = UniformPixelSampler(H, W).sample(torch.zeros(DRAWS // 1000, dtype=torch.long), 1000, gen)
    counts = _pixel_counts(idx)
    assert counts.min() > 0 and _p(counts) > 1e-3


def test_box_rays_are_uniform_inside_the_grown_box():
    masks = torch.zeros(1, H, W, dtype=torch.uint8)
    masks[0, 10:20, 30:50] = 1  # 10 x 20, grown by 0.25 x its larger side (5 px): rows 5..24, columns 25..54
    sampler = SilhouetteBoxSampler(masks, margin=0.25)
    c0, r0, c1, r1 = sampler.boxes[0].tolist()
    assert (c0, r0, c1, r1) == (25, 5, 55, 25)
    gen = torch.Generator().manual_seed(2)
    counts = _pixel_counts(sampler.sample(torch.zeros(200, dtype=torch.long), 1000, gen)).reshape(H, W)
    inside = counts[r0:r1, c0:c1]
    assert counts.sum() == inside.sum()  # nothing outside the box
    assert _p(inside.reshape(-1)) > 1e-3
