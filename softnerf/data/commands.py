"""`softnerf simulate`: the command-line face of `simulate_dataset`; its options are `SimulateConfig`'s."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from softnerf.data.dataset import load_dataset
from softnerf.data.settings import halton_settings, uniform_settings
from softnerf.data.simulate import SimulateConfig, simulate_dataset
from softnerf.robot import TrunkSpec
from softnerf.utils import atomic_write_text, check_output_file


def simulate(config: Annotated[SimulateConfig, tyro.conf.arg(name="")]) -> None:
    """Simulate the soft trunk under quasi-random cable lengths and write a multi-view dataset."""
    start = time.perf_counter()
    path = simulate_dataset(config, progress=True)
    ds = load_dataset(path, check_images=False)
    cam = ds.frames[0].camera
    n_train, n_test, n_val = (len(ds.configs(s)) for s in ("train", "test", "val"))
    val = f", {n_val} val" if n_val else ""
    print(
        f"wrote {path}: {len(ds.configs())} configurations ({n_train} train, {n_test} test{val}) x "
        f"{len(ds.frames) // max(len(ds.configs()), 1)} views at {cam.width}x{cam.height}, "
        f"{len(ds.frames)} images, in {time.perf_counter() - start:.1f} s"
    )
    print(f"  scene box (m): {ds.scene_box.round(4).tolist()}; preview: {path / 'preview.png'}")
    unconverged = [c for c in ds.configs() if not ds.config_info(c).get("converged", True)]
    if unconverged:
        print(f"  warning: the mechanics did not converge for configurations {unconverged}")


def capture_plan(
    robot: Path | None = None,
    settings: int = 20,
    test: int = 0,
    seed: int = 0,
    out: Path | None = None,
    overwrite: bool = False,
) -> None:
    """The cable settings to film (softnerf.data.settings): a space-filling (scrambled Halton) set for
    training and, with `--test`, settings drawn uniformly over the range to hold out, as a user's next
    command is. Prints them, or writes a cables.csv for `softnerf import-video --cables` (one row per
    setting, with its split).

    Args:
        robot: the robot.json whose cable_length_range to plan in (default: the built-in trunk).
        settings: training settings to film.
        test: uniform settings to film as well and hold out.
        seed: seed of the fill and of the held-out draws.
        out: the CSV to write (refused if it exists, unless --overwrite).
        overwrite: replace an existing --out.
    """
    spec = TrunkSpec() if robot is None else TrunkSpec.load(robot)
    box = np.asarray(spec.cable_length_range, dtype=np.float64)
    if settings < 1 or test < 0:
        raise ValueError(f"settings: must be >= 1 and test >= 0, got {settings} and {test}")
    rows = np.vstack([halton_settings(box, settings, seed), uniform_settings(box, test, seed)])
    split = ["train"] * settings + ["test"] * test
    header = ["name", *spec.cable_names, "split"]
    lines = [",".join(header)] + [
        ",".join([f"setting{i:03d}", *(f"{v:.6f}" for v in row), s])
        for i, (s, row) in enumerate(zip(split, rows))
    ]
    text = "\n".join(lines) + "\n"
    if out is None:
        print(text, end="")
        return
    out = Path(out)
    check_output_file(out, overwrite)
    atomic_write_text(out, text)
    print(f"wrote {out}: {settings} settings to film{f' and {test} to hold out' if test else ''}")
