"""`softnerf simulate`: the command-line face of `simulate_dataset`."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal


def simulate(
    out: Path,
    preset: Literal["paper", "default", "tiny"] = "default",
    configs: int | None = None,
    views: int | None = None,
    resolution: int | None = None,
    test_configs: int | None = None,
    seed: int = 0,
    damage: int = 0,
    backdrop: bool = False,
    overwrite: bool = False,
    workers: int | None = None,
    depth: bool = False,
) -> None:
    """Simulate the soft trunk under quasi-random cable lengths and write a multi-view dataset.

    Args:
        out: the dataset folder to create.
        preset: dataset size: paper (123 configurations x 65 views at 1300 px, 21 for testing), default
            (the same counts at 200 px, CPU-friendly) or tiny (6 x 8 at 64 px, for tests).
        configs: number of configurations (cable-length sets), overriding the preset.
        views: images per configuration, overriding the preset.
        resolution: image width = height in pixels, overriding the preset.
        test_configs: configurations held out for testing, overriding the preset.
        seed: seed of the cable lengths and of the choice of test configurations.
        damage: remove the trunk's last DAMAGE discs (damage experiments; same cameras and scene box).
        backdrop: render a textured room around the robot (for COLMAP); masks still hold the robot only.
        overwrite: replace an existing dataset at OUT.
        workers: processes for mechanics and rendering (default: up to 2).
        depth: also write 16-bit depth PNGs (depth/, nerfstudio's depth format).
    """
    from softnerf.data.dataset import load_dataset
    from softnerf.data.simulate import simulate_dataset

    start = time.perf_counter()
    path = simulate_dataset(
        out,
        preset=preset,
        configs=configs,
        views=views,
        resolution=resolution,
        test_configs=test_configs,
        seed=seed,
        damage=damage,
        backdrop=backdrop,
        overwrite=overwrite,
        workers=workers,
        progress=True,
        depth=depth,
    )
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
