"""Simulated datasets: cable lengths -> trunk shapes (softnerf.robot) -> multi-view renders on disk.

Follows the paper's simulation (Sec. III-A): quasi-random driving signals, a ring of views per signal,
some signals held out for testing, masks from the distinct greys of robot and background. Cable
lengths are drawn quasi-randomly (scrambled Halton) over the whole cable-length range; everything is
deterministic for a seed. `SimulateConfig` is the one description of a run, for `simulate_dataset` and
for `softnerf simulate`.

A run holds the dataset's lock from start to commit (a second run into the same place is refused), its
render workers die with it (even on SIGKILL), and what a killed run left there is tidied, with a
warning, by the next run into the same place (`softnerf.data.dataset.recover_target`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh
from PIL import Image, ImageDraw
from tqdm import tqdm

from softnerf.data.cameras import Camera, camera_rig, rig_radius_for_box
from softnerf.data.dataset import (
    DatasetWriter,
    check_target,
    dataset_lock,
    encode_depth,
    encode_mask,
    view_name,
    write_png,
)
from softnerf.data.settings import DESIGNS, Design, halton_settings, uniform_settings
from softnerf.data.raycast import RayCaster, make_backdrop, robot_surface
from softnerf.robot import TrunkSpec, simulate_shapes, workspace_box
from softnerf.utils import check_writable, die_with_parent, fault_point

Preset = Literal["paper", "fast", "tiny"]
"""The project's preset names (as softnerf.config's): the paper's scale, a 2-core CPU, tests."""


@dataclass(frozen=True)
class SimulatePreset:
    """Sizes of a simulated dataset.

    Attributes:
        configs: number of configurations (cable-length sets), test ones included.
        views: images per configuration.
        resolution: image width = height, pixels.
        test_configs: configurations held out for testing.
    """

    configs: int
    views: int
    resolution: int
    test_configs: int


PRESETS: dict[str, SimulatePreset] = {
    "paper": SimulatePreset(configs=123, views=65, resolution=1300, test_configs=21),
    "fast": SimulatePreset(configs=123, views=65, resolution=200, test_configs=21),
    "tiny": SimulatePreset(configs=6, views=8, resolution=64, test_configs=2),
}


@dataclass(frozen=True)
class SimulateConfig:
    """A simulated dataset: where it goes, its sizes (a preset, each size overridable) and its scene.

    Checked on construction; an error names the field.
    """

    out: Path
    """the dataset folder to create."""
    preset: Preset = "fast"
    """dataset size: paper (123 x 65 views, 1300 px, 21 test), fast (same, 200 px), tiny (6 x 8, 64 px)."""
    configs: int | None = None
    """number of configurations (cable-length sets), overriding the preset."""
    views: int | None = None
    """images per configuration, overriding the preset."""
    resolution: int | None = None
    """image width = height in pixels, overriding the preset."""
    test_configs: int | None = None
    """configurations held out for testing, overriding the preset."""
    seed: int = 0
    """seed of the cable lengths and of the choice of test configurations."""
    damage: int = 0
    """remove the trunk's last DAMAGE discs (same cameras, scene box and commands; see `damage_offset`)."""
    backdrop: bool = False
    """render a textured room around the robot (for COLMAP); masks still hold the robot only."""
    overwrite: bool = False
    """replace an existing dataset at OUT."""
    workers: int | None = None
    """processes for mechanics and rendering (default: up to 2)."""
    depth: bool = False
    """also write depth maps: depth/*.png, 16-bit, depth along each camera's viewing axis in units of 0.1 mm
    (transforms.json: depth_file_path per frame, depth_unit_scale_factor = 1e-4 metres per unit, 0 = no
    surface); nerfstudio reads them with --depth-unit-scale-factor 1e-4 (its default 1e-3 is millimetres)."""
    settings: Design = "pool"
    """how the cable settings are chosen (softnerf.data.settings): pool (one Halton pool, test and val a
    random subset of it), halton (training Halton; test and val drawn uniformly, independently of it)."""
    val_configs: int = 0
    """configurations held out for validation (split "val"): for choosing settings, never scored as test."""
    robot: Path | None = None
    """a robot.json (`TrunkSpec`: geometry, material, cables, any cable count) to simulate instead of
    the default 4-cable trunk; a dataset's own robot.json is one."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        if self.preset not in PRESETS:
            raise ValueError(f"preset: unknown preset {self.preset!r}; expected one of {', '.join(PRESETS)}")
        sizes = self.sizes()
        if sizes.configs < 1:
            raise ValueError(f"configs: must be >= 1, got {sizes.configs}")
        if sizes.views < 1:
            raise ValueError(f"views: must be >= 1, got {sizes.views}")
        if sizes.resolution < 8:
            raise ValueError(f"resolution: must be >= 8 pixels, got {sizes.resolution}")
        if not 0 <= sizes.test_configs < sizes.configs:
            raise ValueError(
                f"test_configs: must be in [0, configs - 1] = [0, {sizes.configs - 1}], "
                f"got {sizes.test_configs}"
            )
        if self.settings not in DESIGNS:
            raise ValueError(
                f"settings: unknown design {self.settings!r}; expected one of {', '.join(DESIGNS)}"
            )
        if not 0 <= self.val_configs < sizes.configs - sizes.test_configs:
            raise ValueError(
                f"val_configs: must be in [0, configs - test_configs - 1] = "
                f"[0, {sizes.configs - sizes.test_configs - 1}], got {self.val_configs}"
            )
        if self.damage < 0:
            raise ValueError(f"damage: the number of removed discs must be >= 0, got {self.damage}")

    def sizes(self) -> SimulatePreset:
        """The preset's sizes with the overrides applied. Fewer configurations than the preset's keep
        its share of test configurations unless `test_configs` is given."""
        base = PRESETS[self.preset]
        configs = base.configs if self.configs is None else self.configs
        test = base.test_configs if self.test_configs is None else self.test_configs
        if self.configs is not None and self.test_configs is None:
            test = min(test, max(0, round(configs * base.test_configs / base.configs)), configs - 1)
        return SimulatePreset(
            configs=configs,
            views=base.views if self.views is None else self.views,
            resolution=base.resolution if self.resolution is None else self.resolution,
            test_configs=test,
        )


RIG_DISTANCE_FACTOR = 2.5
"""Camera distance / radius of the scene box's bounding sphere. Farther cameras give the box (and the
robot) more pixels once the box is fitted into the image; 2.5 is within 10 % of the orthographic limit."""


sample_cable_lengths = halton_settings  # (n, C) scrambled Halton over the range; the "pool" design's pool


def choose_test_configs(n_configs: int, n_test: int, seed: int = 0) -> np.ndarray:
    """Sorted ids of the held-out configurations: a seeded random subset of range(n_configs)."""
    rng = np.random.default_rng([seed, 1])
    return np.sort(rng.choice(n_configs, size=n_test, replace=False))


def dataset_settings(
    length_range: np.ndarray, n_configs: int, n_test: int, n_val: int, design: str, seed: int
) -> tuple[np.ndarray, list[str]]:
    """(configs, C) cable lengths and each configuration's split, for a design (softnerf.data.settings).
    "pool": a Halton pool, test ids as `choose_test_configs` (unchanged), val a seeded subset of the rest.
    "halton": Halton training settings, then the uniform test settings, then the validation ones."""
    if design == "pool":
        lengths = halton_settings(length_range, n_configs, seed)
        splits = ["train"] * n_configs
        for c in choose_test_configs(n_configs, n_test, seed):
            splits[c] = "test"
        rest = [c for c in range(n_configs) if splits[c] == "train"]
        for c in np.random.default_rng([seed, 3]).choice(rest, size=n_val, replace=False):
            splits[int(c)] = "val"
        return lengths, splits
    n_train = n_configs - n_test - n_val
    held = uniform_settings(length_range, n_test + n_val, seed)
    lengths = np.vstack([halton_settings(length_range, n_train, seed), held])
    return lengths, ["train"] * n_train + ["test"] * n_test + ["val"] * n_val


def dataset_cameras(scene_box: np.ndarray, views: int, resolution: int) -> tuple[list[Camera], float]:
    """The rig of a simulated dataset: `views` cameras around the scene box, the box fitting every image."""
    box = np.asarray(scene_box, dtype=np.float64)
    radius = rig_radius_for_box(box, RIG_DISTANCE_FACTOR)
    cameras = camera_rig(box.mean(axis=0), radius, n_views=views, width=resolution, box=box)
    return cameras, radius


@dataclass(frozen=True)
class _RenderJob:
    root: str
    config: int
    vertices: np.ndarray
    faces: np.ndarray
    cameras: list[Camera]
    names: list[str]
    backdrop: tuple[tuple[float, float, float], float] | None  # (centre, half size)
    depth: bool


def _render_config(job: _RenderJob) -> list[int]:
    """Render and write every view of one configuration; returns the robot's pixel count per view."""
    mesh = trimesh.Trimesh(job.vertices, job.faces, process=False)
    surfaces = [robot_surface(mesh)]
    if job.backdrop is not None:
        surfaces.append(make_backdrop(job.backdrop[0], job.backdrop[1]))
    caster = RayCaster(surfaces)
    root = Path(job.root)
    counts = []
    for camera, name in zip(job.cameras, job.names):
        result = caster.render(camera)
        write_png(root / "images" / f"{name}.png", result.rgb)
        write_png(root / "masks" / f"{name}.png", encode_mask(result.mask))
        if job.depth:
            write_png(root / "depth" / f"{name}.png", encode_depth(result.depth))
        counts.append(int(result.mask.sum()))
    return counts


def contact_sheet(
    tiles: Sequence[Sequence[np.ndarray]],
    row_labels: Sequence[str],
    col_labels: Sequence[str],
    tile: int = 128,
) -> np.ndarray:
    """A grid of RGB images (rows x columns), each resized to `tile` pixels, with text labels."""
    label_h, label_w, pad = 14, 44, 2
    rows, cols = len(tiles), max(len(r) for r in tiles)
    sheet = Image.new("RGB", (label_w + cols * (tile + pad), label_h + rows * (tile + pad)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for j, text in enumerate(col_labels):
        draw.text((label_w + j * (tile + pad) + 2, 1), text, fill=(0, 0, 0))
    for i, row in enumerate(tiles):
        y = label_h + i * (tile + pad)
        draw.text((2, y + tile // 2 - 6), row_labels[i], fill=(0, 0, 0))
        for j, img in enumerate(row):
            im = Image.fromarray(img).resize((tile, tile), Image.Resampling.BILINEAR)
            sheet.paste(im, (label_w + j * (tile + pad), y))
    return np.asarray(sheet)


def simulate_dataset(
    config: SimulateConfig | str | os.PathLike[str],
    *,
    progress: bool = True,
    spec: TrunkSpec | None = None,
    **fields: Any,
) -> Path:
    """Simulate the trunk under quasi-random cable lengths and write a multi-view dataset.

    Args:
        config: the run (`SimulateConfig`), or its `out` folder with the other fields as keywords:
            `simulate_dataset(out, preset="tiny", seed=3)`.
        progress: show progress bars.
        spec: the intact robot's spec (default `TrunkSpec()`).
        **fields: `SimulateConfig` fields (with a config: replace those fields).

    Returns:
        the dataset folder.
    """
    if isinstance(config, SimulateConfig):
        cfg = dataclasses.replace(config, **fields) if fields else config
    else:
        cfg = SimulateConfig(out=Path(config), **fields)
    out = cfg.out
    check_target(out, cfg.overwrite)
    check_writable(out.parent, "folder")
    with dataset_lock(out):  # from the first check to the commit: one writer per place
        return _simulate_locked(cfg, spec, progress)


def _simulate_locked(cfg: SimulateConfig, spec: TrunkSpec | None, progress: bool) -> Path:
    sizes = cfg.sizes()
    n_configs, n_views, res, n_test = sizes.configs, sizes.views, sizes.resolution, sizes.test_configs
    damage, depth, backdrop = cfg.damage, cfg.depth, cfg.backdrop
    out = cfg.out
    workers = min(2, os.cpu_count() or 1) if cfg.workers is None else max(1, cfg.workers)

    if spec is None:
        spec = TrunkSpec() if cfg.robot is None else TrunkSpec.load(cfg.robot)
    intact = spec
    spec = intact.damaged(damage) if damage else intact
    # Commands live in the intact trunk's range; a damaged trunk's winches pull the same amounts, so
    # its physical cable lengths are the commands less the lost rest length (see `damage_offset`).
    length_range = np.asarray(intact.cable_length_range, dtype=np.float64)
    offset = damage_offset(intact, spec)
    scene_box = np.asarray(workspace_box(spec), dtype=np.float64)
    lengths, splits = dataset_settings(
        length_range, n_configs, n_test, cfg.val_configs, cfg.settings, cfg.seed
    )
    cameras, radius = dataset_cameras(scene_box, n_views, res)
    names = [[view_name(c, v, n_views) for v in range(n_views)] for c in range(n_configs)]

    settings = {
        "preset": cfg.preset,
        "configs": n_configs,
        "views": n_views,
        "resolution": res,
        "test_configs": n_test,
        "seed": cfg.seed,
        "damage": damage,
        "backdrop": backdrop,
        "depth": depth,
        "val_configs": cfg.val_configs,
        "settings": cfg.settings,
        "sampler": {
            "pool": "scrambled Halton over cable_length_range",
            "halton": "training: scrambled Halton; test, val: uniform over cable_length_range",
        }[cfg.settings],
        "damage_offset": offset.tolist(),
        "rig": {"center": scene_box.mean(axis=0).tolist(), "radius": radius, "views": n_views},
    }
    writer = DatasetWriter(
        out,
        cable_names=list(spec.cable_names),
        cable_length_range=length_range,
        scene_box=scene_box,
        overwrite=cfg.overwrite,
        meta={"source": "simulation", "simulation": settings},
    )  # tidies what a killed run left at `out` (and says so), then checks the target again
    shapes = simulate_shapes(spec, lengths - offset, workers=workers, progress=progress)
    with writer:
        if depth:
            writer.path("depth").mkdir()
        backdrop_args = (tuple(scene_box.mean(axis=0).tolist()), 2.0 * radius) if backdrop else None
        jobs = [
            _RenderJob(
                str(writer.path("")),
                c,
                np.asarray(shape.mesh.vertices),
                np.asarray(shape.mesh.faces),
                cameras,
                names[c],
                backdrop_args,
                depth,
            )
            for c, shape in enumerate(shapes)
        ]
        counts = _run_jobs(jobs, workers, progress)
        for c, shape in enumerate(shapes):
            split = splits[c]
            writer.write_mesh(c, shape.mesh)
            writer.add_config(
                c,
                cable_lengths=lengths[c].tolist(),
                split=split,
                physical_cable_lengths=(lengths[c] - offset).tolist(),
                achieved_cable_lengths=np.asarray(shape.cable_lengths).tolist(),
                tensions=np.asarray(shape.tensions).tolist(),
                centerline=np.asarray(shape.centerline).tolist(),
                converged=bool(shape.converged),
                robot_pixels=counts[c],
            )
            for v, camera in enumerate(cameras):
                writer.add_frame(
                    camera=camera,
                    cable_lengths=lengths[c],
                    config=c,
                    split=split,
                    view=v,
                    image=f"images/{names[c][v]}.png",
                    mask=f"masks/{names[c][v]}.png",
                    depth=f"depth/{names[c][v]}.png" if depth else None,
                )
        writer.write_robot(spec.to_dict())
        _write_preview(writer, names, [c for c in range(n_configs) if splits[c] == "test"])
    return out


def damage_offset(intact: TrunkSpec, damaged: TrunkSpec) -> np.ndarray:
    """(C,) metres to subtract from an intact-trunk command to drive a damaged trunk the same way.

    The cables of a damaged trunk end at its new tip, so they are shorter at rest; the winches still
    pull in the same amount for the same command. The offset is the difference of the two trunks' rest
    cable lengths, which is the shift between their cable-length ranges. Zero when undamaged.
    """
    a = np.asarray(intact.cable_length_range, dtype=np.float64)
    b = np.asarray(damaged.cable_length_range, dtype=np.float64)
    return a[:, 0] - b[:, 0]


def _run_jobs(jobs: list[_RenderJob], workers: int, progress: bool) -> list[list[int]]:
    bar = tqdm(total=len(jobs), desc="render", unit="config", disable=not progress)
    results: list[list[int]] = []
    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                results.append(_render_config(job))
                bar.update()
                fault_point("simulate.render")
        else:
            # the workers die with this process, even when it is killed (else they go on writing
            # into the temporary folder, then block forever)
            with ProcessPoolExecutor(
                max_workers=min(workers, len(jobs)), initializer=die_with_parent, initargs=(os.getpid(),)
            ) as pool:
                for counts in pool.map(_render_config, jobs):
                    results.append(counts)
                    bar.update()
                    fault_point("simulate.render")
    finally:
        bar.close()
    return results


def _write_preview(writer: DatasetWriter, names: list[list[str]], test_ids: list[int]) -> None:
    """preview.png: up to 4 configurations (a test one included) x up to 6 views."""
    n_configs, n_views = len(names), len(names[0])
    rows = sorted(set(np.linspace(0, n_configs - 1, min(4, n_configs)).round().astype(int).tolist()))
    if test_ids and not set(rows) & set(test_ids):
        rows = sorted(set(rows[:-1]) | {test_ids[0]})
    cols = sorted(set(np.linspace(0, n_views - 1, min(6, n_views)).round().astype(int).tolist()))
    tiles = []
    for c in rows:
        row = []
        for v in cols:
            with Image.open(writer.path(f"images/{names[c][v]}.png")) as im:
                row.append(np.asarray(im.convert("RGB")))
        tiles.append(row)
    labels = [f"c{c:03d}{'*' if c in test_ids else ''}" for c in rows]
    sheet = contact_sheet(
        tiles, labels, [f"v{v:02d}" for v in cols], tile=min(160, max(64, len(tiles[0][0])))
    )
    write_png(writer.path("preview.png"), sheet)
