"""Speed of `softnerf simulate` for a preset: seconds per configuration (mechanics) and per image
(rendering + PNG writing), measured on a subset and extrapolated to the whole preset.

    .venv/bin/python benchmarks/simulate_speed.py [--preset fast] [--configs 12] [--workers 2] [--full]

--full also generates the whole preset's dataset (in a temporary folder) and times it end to end.
Prints a table and writes JSON (default benchmarks/simulate_speed.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from softnerf.data.dataset import view_name
from softnerf.data.raycast import RayCaster, robot_surface
from softnerf.data.simulate import (
    PRESETS,
    _RenderJob,
    _run_jobs,
    dataset_cameras,
    sample_cable_lengths,
    simulate_dataset,
)
from softnerf.robot import TrunkSpec, simulate_shapes, workspace_box

_CPU: dict[str, float] = {}


def _cpu_seconds() -> float:
    """CPU time of this process and of its finished children (worker pools)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _timed(fn, *args, **kwargs):
    """(result, wall seconds); the CPU seconds of the call go to _CPU["last"]."""
    cpu, start = _cpu_seconds(), time.perf_counter()
    out = fn(*args, **kwargs)
    _CPU["last"] = _cpu_seconds() - cpu
    return out, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fast", choices=sorted(PRESETS))
    parser.add_argument("--configs", type=int, default=12, help="configurations in the measured subset")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--full", action="store_true", help="also time the whole preset end to end")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_suffix(".json"))
    args = parser.parse_args()

    preset = PRESETS[args.preset]
    spec = TrunkSpec()
    box, t_box = _timed(workspace_box, spec)
    cameras, _ = dataset_cameras(box, preset.views, preset.resolution)
    n = min(args.configs, preset.configs)
    lengths = sample_cable_lengths(spec.cable_length_range, preset.configs, seed=0)[:n]

    shapes, t_mech = _timed(simulate_shapes, spec, lengths, workers=args.workers)
    c_mech = _CPU["last"]
    n_mech1 = min(n, max(2, n // 3))
    _, t_mech1 = _timed(simulate_shapes, spec, lengths[:n_mech1], workers=1)

    # Rendering alone (one process, no files), then the pipeline's render + write with the pool.
    caster = RayCaster([robot_surface(shapes[0].mesh)])
    caster.render(cameras[0])
    _, t_render1 = _timed(lambda: [caster.render(c) for c in cameras])
    c_render1 = _CPU["last"]
    tmp = Path(tempfile.mkdtemp(prefix="simulate_speed."))
    try:
        for sub in ("images", "masks"):
            (tmp / sub).mkdir()
        jobs = [
            _RenderJob(
                str(tmp),
                c,
                np.asarray(s.mesh.vertices),
                np.asarray(s.mesh.faces),
                cameras,
                [view_name(c, v, preset.views) for v in range(preset.views)],
                None,
                False,
            )
            for c, s in enumerate(shapes)
        ]
        _, t_pool = _timed(_run_jobs, jobs, args.workers, False)
        c_pool = _CPU["last"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    images = n * preset.views
    per_config_mech = t_mech / n
    per_image_pool = t_pool / images
    est_total = t_box + preset.configs * per_config_mech + preset.configs * preset.views * per_image_pool
    result = {
        "preset": args.preset,
        "configs_total": preset.configs,
        "views": preset.views,
        "resolution": preset.resolution,
        "subset_configs": n,
        "workers": args.workers,
        "workspace_box_s": t_box,
        "mechanics_s_per_config": per_config_mech,
        "mechanics_cpu_s_per_config": c_mech / n,
        "mechanics_s_per_config_1_worker": t_mech1 / n_mech1,
        "render_s_per_image_1_process_no_files": t_render1 / len(cameras),
        "render_cpu_s_per_image_1_process_no_files": c_render1 / len(cameras),
        "render_and_write_s_per_image_pool": per_image_pool,
        "render_and_write_cpu_s_per_image_pool": c_pool / images,
        "load_average_1min": os.getloadavg()[0],
        "mesh_faces": int(len(shapes[0].mesh.faces)),
        "pixels_per_s_1_process": preset.resolution**2 * len(cameras) / t_render1,
        "extrapolated_total_s": est_total,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
    }
    if args.full:
        root = Path(tempfile.mkdtemp(prefix="simulate_full."))
        try:
            _, t_full = _timed(
                simulate_dataset, root / "ds", preset=args.preset, workers=args.workers, progress=False
            )
            c_full = _CPU["last"]
            size = sum(p.stat().st_size for p in (root / "ds").rglob("*") if p.is_file())
        finally:
            shutil.rmtree(root, ignore_errors=True)
        result["full_total_s"] = t_full
        result["full_total_cpu_s"] = c_full
        result["full_dataset_mb"] = size / 1e6

    rows = [
        ("workspace box (once)", f"{t_box:.2f} s"),
        (
            f"mechanics, {args.workers} workers",
            f"{per_config_mech:.3f} s / configuration (CPU {c_mech / n:.3f} s)",
        ),
        ("mechanics, 1 worker", f"{t_mech1 / n_mech1:.3f} s / configuration"),
        (
            "render only, 1 process",
            f"{1e3 * t_render1 / len(cameras):.1f} ms / image (CPU {1e3 * c_render1 / len(cameras):.1f} ms)",
        ),
        (
            f"render + PNGs, {args.workers} workers",
            f"{1e3 * per_image_pool:.1f} ms / image (CPU {1e3 * c_pool / images:.1f} ms)",
        ),
        (f"extrapolated {args.preset} total", f"{est_total:.0f} s ({est_total / 60:.1f} min)"),
    ]
    if args.full:
        rows.append(
            (
                f"measured {args.preset} total",
                f"{t_full:.0f} s (CPU {c_full:.0f} s), {result['full_dataset_mb']:.0f} MB",
            )
        )
    width = max(len(r[0]) for r in rows)
    print(
        f"simulate speed: preset {args.preset} "
        f"({preset.configs} x {preset.views} at {preset.resolution} px), "
        f"subset {n} configurations"
    )
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"  (1-minute load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores: wall times include")
    print("   other users' load; CPU times are this job's own)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
