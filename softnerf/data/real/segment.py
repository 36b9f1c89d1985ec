"""Robot masks from RGB frames, behind one interface: `Segmenter.__call__(rgb) -> (H, W) bool`.

- `ColorKey`: colour keying. Automatic: HSV thresholds of the background learnt from the image border
  (per channel the range holding 99 % of the border pixels, hue as an arc of its circle, widened by a
  margin); every pixel outside that range is robot. It needs a background whose colours differ from the
  robot's in at least one channel, e.g. a saturated, textured backdrop behind a white or grey robot.
  A robot that reaches the frame's edge puts its own colours into the border; when the key then finds
  no robot, the border is learnt again without the side(s) whose pixels disagree with the other sides.
  Given: an HSV range of the robot's colour (OpenCV scale: H 0-179, S and V 0-255). Then components
  smaller than `min_area` are dropped and small holes filled.
- `GrabCut`: OpenCV's GrabCut initialised from the colour key (sure robot = the eroded key, probable
  robot = the key, probable background = a ring around it, sure background = the rest).
- `SamSegmenter`: a SAM-family model from the `segment-anything` package and a checkpoint file the user
  supplies (never downloaded), prompted with the colour key's box and interior points.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from PIL import Image, ImageDraw

from softnerf.data.optional import optional_import
from softnerf.utils import resolve_device


class Segmenter(Protocol):
    """Anything that turns an RGB frame (H, W, 3) uint8 into a robot mask (H, W) bool."""

    name: str

    def __call__(self, rgb: np.ndarray) -> np.ndarray: ...


def _cv2() -> Any:
    return optional_import("cv2", "segmentation")


def disc(radius: int) -> np.ndarray:
    """The elliptic structuring element of `radius` pixels (a (2r + 1)-pixel disc)."""
    cv2 = _cv2()
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """`mask` (bool) grown by `radius` pixels with a disc; unchanged when radius <= 0."""
    if radius <= 0:
        return mask
    return _cv2().dilate(np.asarray(mask, dtype=np.uint8), disc(radius)).astype(bool)


def to_hsv(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 -> HSV uint8 in OpenCV's scale (H 0-179, S 0-255, V 0-255)."""
    cv2 = _cv2()
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)


def clean_mask(mask: np.ndarray, min_area: int, max_hole: int, keep_ratio: float = 0.0) -> np.ndarray:
    """Drop connected components smaller than `min_area` pixels or than `keep_ratio` x the largest one, and
    fill holes smaller than `max_hole` pixels."""
    cv2 = _cv2()
    m = np.asarray(mask, dtype=np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = np.zeros(n, dtype=bool)
    if n > 1:
        areas = stats[1:, cv2.CC_STAT_AREA]
        keep[1:] = (areas >= min_area) & (areas >= keep_ratio * areas.max())
    out = keep[labels]
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~out).astype(np.uint8), connectivity=4)
    h, w = out.shape
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        touches_border = x == 0 or y == 0 or x + bw == w or y + bh == h
        if area < max_hole and not touches_border:
            out[labels == k] = True
    return out


@dataclass
class ColorKey:
    """Colour keying against the background (see the module docstring).

    Attributes:
        hsv_low, hsv_high: the robot's colour range (OpenCV HSV; hue may wrap: low H > high H); None =
            learn the background's range from the border pixels.
        border: width of the border used to learn the background, as a share of the shorter side.
        coverage: share of the border pixels inside the learnt range, per channel (the rest is noise).
        margin: (H, S, V) widening of the learnt range on each side (OpenCV units).
        max_hue_arc: the hue is thresholded only when the border's hues fit in an arc this long (a plain
            coloured backdrop; OpenCV units, 180 = the full circle); a many-coloured one is keyed on S, V.
        min_area: smallest kept component, as a share of the image area.
        keep_ratio: components smaller than this share of the largest one are dropped too.
        max_hole: largest filled hole, as a share of the image area.
        balance: (automatic mode) second pass: the S / V threshold between background and robot is moved
            this share of the way to the first pass's robot median, so that pixels half covered by the
            robot split evenly (0 = off; the default suits H.264 frames of the simulated capture).
    """

    hsv_low: tuple[int, int, int] | None = None
    hsv_high: tuple[int, int, int] | None = None
    border: float = 0.04
    coverage: float = 0.99
    margin: tuple[int, int, int] = (4, 20, 20)
    max_hue_arc: int = 60
    min_area: float = 2e-4
    keep_ratio: float = 0.2
    max_hole: float = 5e-4
    balance: float = 0.3
    name: str = "color"

    def __post_init__(self) -> None:
        if (self.hsv_low is None) != (self.hsv_high is None):
            raise ValueError("hsv_low, hsv_high: give both (the robot's HSV range) or neither (automatic)")
        for label, v in (("hsv_low", self.hsv_low), ("hsv_high", self.hsv_high)):
            if v is not None and (len(v) != 3 or not all(0 <= x <= 255 for x in v) or v[0] > 179):
                raise ValueError(f"{label}: expected (H 0-179, S 0-255, V 0-255), got {v}")
        if not 0.0 < self.border < 0.5:
            raise ValueError(f"border: must be in (0, 0.5), got {self.border}")
        if not 0.5 < self.coverage <= 1.0:
            raise ValueError(f"coverage: must be in (0.5, 1], got {self.coverage}")

    def _border_width(self, h: int, w: int) -> int:
        return max(1, int(round(self.border * min(h, w))))

    def _sides(self, hsv: np.ndarray) -> list[np.ndarray]:
        """The border's pixels, per side (top, bottom, left, right; corners in top and bottom): (n, 3)."""
        h, w = hsv.shape[:2]
        b = self._border_width(h, w)
        strips = (hsv[:b], hsv[h - b :], hsv[b : h - b, :b], hsv[b : h - b, w - b :])
        return [s.reshape(-1, 3).astype(np.int64) for s in strips]

    def background_range(
        self, hsv: np.ndarray, sides: tuple[int, ...] = (0, 1, 2, 3)
    ) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """The background's HSV range learnt from the border (the given sides of it: 0 top, 1 bottom,
        2 left, 3 right): per channel the central `coverage` of the border pixels (for hue, the shortest
        arc of the circle holding them), widened by `margin`."""
        strips = self._sides(hsv)
        return self._range(np.concatenate([strips[k] for k in sides]))

    def _range(self, px: np.ndarray) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        tail = 100.0 * (1.0 - self.coverage) / 2.0
        lo_s, hi_s = np.percentile(px[:, 1], [tail, 100.0 - tail])
        lo_v, hi_v = np.percentile(px[:, 2], [tail, 100.0 - tail])
        lo_h, hi_h = _hue_arc(px[:, 0], self.coverage)
        mh, ms, mv = self.margin
        if (hi_h - lo_h) % 180 > self.max_hue_arc:  # a many-coloured background: no hue threshold
            lo_h, hi_h = 0, 179
        else:
            lo_h, hi_h = (lo_h - mh) % 180, (hi_h + mh) % 180
        low = (int(lo_h), int(max(0, lo_s - ms)), int(max(0, lo_v - mv)))
        high = (int(hi_h), int(min(255, hi_s + ms)), int(min(255, hi_v + mv)))
        return low, high

    def raw(self, rgb: np.ndarray, sides: tuple[int, ...] = (0, 1, 2, 3)) -> np.ndarray:
        """The key before cleaning, the background learnt from the given border sides: True = robot."""
        hsv = to_hsv(rgb)
        if self.hsv_low is not None:
            return _in_range(hsv, self.hsv_low, self.hsv_high)  # type: ignore[arg-type]
        low, high = self.background_range(hsv, sides)
        robot = ~_in_range(hsv, low, high)
        if self.balance > 0 and robot.any():
            low, high = self._balanced(hsv, robot, low, high)
            robot = ~_in_range(hsv, low, high)
        return robot

    def _balanced(
        self, hsv: np.ndarray, robot: np.ndarray, low: tuple[int, int, int], high: tuple[int, int, int]
    ) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """Move the S and V thresholds that separate the robot `balance` of the way to the robot's median
        (from the background's bound before the margin), so that the mask is not dilated."""
        area = robot.shape[0] * robot.shape[1]
        core = clean_mask(robot, int(self.min_area * area), 0, self.keep_ratio)
        if core.sum() < 20:
            return low, high
        lo, hi = list(low), list(high)
        for c in (1, 2):
            median = float(np.median(hsv[core][:, c]))
            if median < lo[c]:
                bound = lo[c] + self.margin[c]
                lo[c] = int(round(bound + self.balance * (median - bound)))
            elif median > hi[c]:
                bound = hi[c] - self.margin[c]
                hi[c] = int(round(bound + self.balance * (median - bound)))
        return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])

    def disagreeing_sides(self, hsv: np.ndarray) -> list[int]:
        """Border sides ordered by the share of their pixels outside the range learnt from the other
        three, largest first; only those above twice the share that `coverage` leaves out."""
        strips = self._sides(hsv)
        shares = []
        for k in range(4):
            low, high = self._range(np.concatenate([strips[j] for j in range(4) if j != k]))
            shares.append(1.0 - float(_in_range(strips[k][None], low, high).mean()))
        order = sorted(range(4), key=lambda k: -shares[k])
        return [k for k in order if shares[k] > 2.0 * (1.0 - self.coverage)]

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        area = rgb.shape[0] * rgb.shape[1]
        sizes = int(self.min_area * area), int(self.max_hole * area), self.keep_ratio
        mask = clean_mask(self.raw(rgb), *sizes)
        if self.hsv_low is None and not mask.any():  # the robot may reach the edge: see the module doc
            sides = [0, 1, 2, 3]
            for k in self.disagreeing_sides(to_hsv(rgb))[:2]:
                sides.remove(k)
                again = clean_mask(self.raw(rgb, tuple(sides)), *sizes)
                if self._enters_through(again, [j for j in range(4) if j not in sides]):
                    return again
        return mask

    def _enters_through(self, mask: np.ndarray, removed: list[int]) -> bool:
        """A robot entering through the removed sides covers part of their strips, not most of them (a
        strip of another colour, e.g. a floor along the bottom, would be all "robot")."""
        if not mask.any():
            return False
        h, w = mask.shape
        b = self._border_width(h, w)
        strips = (mask[:b], mask[h - b :], mask[:, :b], mask[:, w - b :])
        shares = [float(strips[k].mean()) for k in removed]
        return max(shares) > 0.0 and all(s < 0.5 for s in shares)


def _hue_arc(hue: np.ndarray, coverage: float) -> tuple[int, int]:
    """(start, end) of the shortest arc of the hue circle (0-179) holding `coverage` of the values."""
    counts = np.bincount(hue, minlength=180)[:180]
    need = coverage * counts.sum()
    doubled = np.concatenate([counts, counts])
    cum = np.concatenate([[0], np.cumsum(doubled)])
    best = (0, 179)
    for length in range(1, 181):
        sums = cum[length : length + 180] - cum[:180]
        start = int(np.argmax(sums))
        if sums[start] >= need:
            best = (start, (start + length - 1) % 180)
            break
    return best


def _in_range(hsv: np.ndarray, low: tuple[int, int, int], high: tuple[int, int, int]) -> np.ndarray:
    h, s, v = (hsv[..., k].astype(np.int64) for k in range(3))
    if low[0] <= high[0]:
        hue_ok = (h >= low[0]) & (h <= high[0])
    else:  # the hue range wraps through red
        hue_ok = (h >= low[0]) | (h <= high[0])
    return hue_ok & (s >= low[1]) & (s <= high[1]) & (v >= low[2]) & (v <= high[2])


@dataclass
class GrabCut:
    """GrabCut refinement of an initial mask (OpenCV), on a padded box around it.

    Attributes:
        initial: the segmenter giving the initial mask (default: automatic colour keying).
        iterations: GrabCut iterations.
        band: width of the uncertain band around the initial mask's boundary, share of the shorter side.
    """

    initial: Segmenter | None = None
    iterations: int = 4
    band: float = 0.015
    name: str = "grabcut"

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        cv2 = _cv2()
        init = (self.initial or ColorKey())(rgb)
        h, w = init.shape
        if not init.any():
            return init
        r = max(2, int(round(self.band * min(h, w))))
        sure_fg = cv2.erode(init.astype(np.uint8), disc(r)).astype(bool)
        near = dilate(init, r)
        gc = np.full((h, w), cv2.GC_BGD, dtype=np.uint8)
        gc[near] = cv2.GC_PR_BGD
        gc[init] = cv2.GC_PR_FGD
        gc[sure_fg] = cv2.GC_FGD
        ys, xs = np.nonzero(near)
        pad = 4 * r
        y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
        x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
        crop = np.ascontiguousarray(cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2BGR))
        sub = np.ascontiguousarray(gc[y0:y1, x0:x1])
        bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
        try:
            cv2.grabCut(crop, sub, None, bgd, fgd, self.iterations, cv2.GC_INIT_WITH_MASK)
        except cv2.error:  # e.g. no background sample in the crop: keep the initial mask
            return init
        out = np.zeros((h, w), dtype=bool)
        out[y0:y1, x0:x1] = (sub == cv2.GC_FGD) | (sub == cv2.GC_PR_FGD)
        area = h * w
        return clean_mask(out, int(2e-4 * area), int(5e-4 * area), 0.2)


SAM_MODEL_TYPES: tuple[str, ...] = ("vit_h", "vit_l", "vit_b")


def sam_model_type(checkpoint: Path) -> str:
    """The SAM model type from the checkpoint's file name (the official names hold vit_h / vit_l / vit_b)."""
    for kind in SAM_MODEL_TYPES:
        if kind in checkpoint.name.lower():
            return kind
    raise ValueError(
        f"{checkpoint}: cannot tell the SAM model type from the file name; give it "
        f"(sam_model = one of {', '.join(SAM_MODEL_TYPES)})"
    )


class SamSegmenter:
    """Segment Anything (the `segment-anything` package) prompted by a box and interior points.

    The prompt comes from `prompt` (default: automatic colour keying): its bounding box, padded by 5 %, and
    the `points` interior points farthest from its boundary. With an empty prompt, the central half of the
    image is the box. The highest-scoring of SAM's three masks is kept.
    """

    name = "sam"

    def __init__(
        self,
        checkpoint: str | os.PathLike[str],
        model_type: str | None = None,
        device: str = "auto",
        prompt: Segmenter | None = None,
        points: int = 3,
    ):
        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise FileNotFoundError(
                f"{checkpoint}: SAM checkpoint not found (sam_checkpoint); SoftNeRF never downloads weights: "
                "download one yourself (e.g. sam_vit_b_01ec64.pth from the segment-anything project) "
                "and pass its path"
            )
        sam = optional_import("segment_anything", "segment=sam", install="pip install segment-anything")
        kind = model_type or sam_model_type(checkpoint)
        if kind not in sam.sam_model_registry:
            raise ValueError(
                f"sam_model: unknown SAM model type {kind!r}; one of {sorted(sam.sam_model_registry)}"
            )
        model = sam.sam_model_registry[kind](checkpoint=str(checkpoint)).to(resolve_device(device))
        self.predictor = sam.SamPredictor(model)
        self.prompt = prompt or ColorKey()
        self.points = points

    def prompts(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(box [x0, y0, x1, y1], points (P, 2) as (x, y) or None) for SAM."""
        return sam_prompts(self.prompt(rgb), self.points)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        box, points = self.prompts(rgb)
        self.predictor.set_image(np.ascontiguousarray(rgb))
        masks, scores, _ = self.predictor.predict(
            point_coords=points,
            point_labels=None if points is None else np.ones(len(points), dtype=np.int64),
            box=box,
            multimask_output=True,
        )
        return np.asarray(masks[int(np.argmax(scores))], dtype=bool)


def sam_prompts(mask: np.ndarray, n_points: int = 3) -> tuple[np.ndarray, np.ndarray | None]:
    """A SAM box prompt (padded bounding box of `mask`) and up to `n_points` interior points, spread out:
    the most interior point first, then each next the most interior one away from those chosen."""
    cv2 = _cv2()
    h, w = mask.shape
    if not mask.any():
        return np.array([w / 4, h / 4, 3 * w / 4, 3 * h / 4], dtype=np.float64), None
    ys, xs = np.nonzero(mask)
    pad_x, pad_y = 0.05 * (xs.max() - xs.min() + 1), 0.05 * (ys.max() - ys.min() + 1)
    box = np.array(
        [max(0, xs.min() - pad_x), max(0, ys.min() - pad_y), min(w - 1, xs.max() + pad_x),
         min(h - 1, ys.max() + pad_y)], dtype=np.float64,
    )  # fmt: skip
    if n_points <= 0:
        return box, None
    depth = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    spread = max(h, w) / 8.0
    points = []
    score = depth.copy()
    for _ in range(n_points):
        y, x = np.unravel_index(int(np.argmax(score)), score.shape)
        if score[y, x] <= 0:
            break
        points.append((x, y))
        yy, xx = np.ogrid[:h, :w]
        score = score * (1.0 - np.exp(-((yy - y) ** 2 + (xx - x) ** 2) / (2 * spread**2)))
    return box, np.array(points, dtype=np.float64)


def make_segmenter(
    method: str,
    sam_checkpoint: str | os.PathLike[str] | None = None,
    hsv_low: tuple[int, int, int] | None = None,
    hsv_high: tuple[int, int, int] | None = None,
    sam_model: str | None = None,
) -> Segmenter:
    """The segmenter of a method name: "color", "grabcut" or "sam" (which needs `sam_checkpoint`)."""
    key = ColorKey(hsv_low=hsv_low, hsv_high=hsv_high)
    if method == "color":
        return key
    if method == "grabcut":
        return GrabCut(initial=key)
    if method == "sam":
        if sam_checkpoint is None:
            raise ValueError(
                "sam_checkpoint: segment=sam needs a checkpoint file (--sam-checkpoint PATH); SoftNeRF never "
                "downloads weights"
            )
        return SamSegmenter(sam_checkpoint, model_type=sam_model, prompt=key)
    raise ValueError(f"segment: unknown method {method!r}; expected color, grabcut or sam")


def overlay(rgb: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int] = (255, 40, 40)) -> np.ndarray:
    """The frame with the mask tinted and its outline drawn, for a quick look."""
    cv2 = _cv2()
    out = rgb.astype(np.float32).copy()
    out[mask] = 0.55 * out[mask] + 0.45 * np.asarray(colour, dtype=np.float32)
    out = out.astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, (255, 255, 0), 1)
    return out


def mask_contact_sheet(
    rows: list[tuple[str, list[tuple[np.ndarray, np.ndarray]]]], tile_width: int = 192, max_cols: int = 6
) -> np.ndarray:
    """A sheet of mask overlays: one row per actuation (label, [(rgb, mask), ...]), up to `max_cols`
    evenly spaced frames each, tiles `tile_width` wide (aspect kept)."""
    cv2 = _cv2()
    label_w, pad = 48, 2
    first = rows[0][1][0][0]
    tile_h = int(round(first.shape[0] * tile_width / first.shape[1]))
    cols = min(max_cols, max(len(r[1]) for r in rows))
    sheet = Image.new(
        "RGB", (label_w + cols * (tile_width + pad), len(rows) * (tile_h + pad)), (255, 255, 255)
    )
    draw = ImageDraw.Draw(sheet)
    for i, (label, items) in enumerate(rows):
        y = i * (tile_h + pad)
        draw.text((2, y + tile_h // 2 - 6), label, fill=(0, 0, 0))
        picks = np.unique(np.linspace(0, len(items) - 1, min(cols, len(items))).round().astype(int))
        for j, k in enumerate(picks):
            rgb, mask = items[k]
            tile = cv2.resize(overlay(rgb, mask), (tile_width, tile_h), interpolation=cv2.INTER_AREA)
            sheet.paste(Image.fromarray(tile), (label_w + j * (tile_width + pad), y))
    return np.asarray(sheet)
