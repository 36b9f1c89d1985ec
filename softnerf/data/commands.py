"""`softnerf simulate`: the command-line face of `simulate_dataset`; its options are `SimulateConfig`'s."""

from __future__ import annotations

import time
from typing import Annotated

import tyro

from softnerf.data.dataset import load_dataset
from softnerf.data.simulate import SimulateConfig, simulate_dataset


def simulate(config: Annotated[SimulateConfig, tyro.conf.arg(name="")]) -> None:
    """Simulate the soft trunk under quasi-random cable lengths and write a multi-view dataset."""
    start = time.perf_counter()
    path = simulate_dataset(config, progress=True)
    ds = load_dataset(path, check_images=False)
    cam = ds.frames[0].camera
    n_train, n_test = len(ds.configs("train")), len(ds.configs("test"))
    print(
        f"wrote {path}: {len(ds.configs())} configurations ({n_train} train, {n_test} test) x "
        f"{len(ds.frames) // max(len(ds.configs()), 1)} views at {cam.width}x{cam.height}, "
        f"{len(ds.frames)} images, in {time.perf_counter() - start:.1f} s"
    )
    print(f"  scene box (m): {ds.scene_box.round(4).tolist()}; preview: {path / 'preview.png'}")
    unconverged = [c for c in ds.configs() if not ds.config_info(c).get("converged", True)]
    if unconverged:
        print(f"  warning: the mechanics did not converge for configurations {unconverged}")
