"""The fused softplus (softnerf.model.activations) against torch's softplus, in one run: a `fast`
training step (ms and rendered points/s), a 200 px mask render and a 256^3 mesh of a trained model.

    .venv/bin/python benchmarks/softplus.py [--data DIR] [--model MODEL] [--steps 5] [--reps 3]
        [--threads 1] [--out FILE]

Both paths run in the same process, on the same trainer and model, alternating rep by rep (the fused
path is switched off by replacing `activations.fused_applies`), so load changes hit both alike. The
table gives the median over reps. Without --data a small dataset is simulated into a temporary folder;
without --model the mesh and render rows are skipped. Benchmarks here are noisy: compare the rows of
one run, and read the load printed with them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import softnerf.model.activations as activations
from softnerf.config import preset
from softnerf.data import load_dataset, simulate_dataset
from softnerf.eval.plots import scaled_camera
from softnerf.eval.report import git_version
from softnerf.model import SelfModel
from softnerf.train.trainer import Trainer
from softnerf.utils import write_json

ROOT = Path(__file__).resolve().parents[1]
FUSED = activations.fused_applies
PATHS = {"fused": FUSED, "torch": lambda x: False}


def timed(fn, repeat: int) -> float:
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path)
    ap.add_argument("--model", type=Path)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "speed" / "softplus.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    if not activations.hash_kernel.available():
        raise SystemExit("the fused CPU kernels could not be built here: nothing to compare")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            root = simulate_dataset(Path(tmp) / "d", preset="fast", configs=4, views=8, test_configs=1,
                                    progress=False)  # fmt: skip
        dataset = load_dataset(root)
        cfg = preset("fast")
        cfg.field.init_fit_steps = 0
        trainer = Trainer(cfg, dataset, out=None, device="cpu", progress=False)
        trainer.iteration = cfg.train.coarse_iters + 1  # the error-guided phase, all levels on
        cfg.train.progressive_levels = False
        jobs = {"train_step": (trainer.step, args.steps)}
        if args.model is not None:
            model = SelfModel.load(args.model, device="cpu")
            frame = (dataset.split("test") or dataset.frames)[0]
            camera = scaled_camera(frame.camera, 200)
            lo, hi = model.cable_length_range[:, 0], model.cable_length_range[:, 1]
            cables = np.clip(np.asarray(frame.cable_lengths), lo, hi)
            jobs["mask_render"] = (lambda: model.render(camera, cables, with_rgb=False), 2)
            jobs["mesh_256"] = (lambda: model.mesh(cables, resolution=256), 1)
        seconds: dict[str, dict[str, list[float]]] = {job: {p: [] for p in PATHS} for job in jobs}
        for job, (fn, repeat) in jobs.items():
            fn()  # warm-up (and the kernel build)
            for _ in range(args.reps):
                for path, applies in PATHS.items():
                    activations.fused_applies = applies
                    fn()
                    seconds[job][path].append(timed(fn, repeat))
            activations.fused_applies = FUSED
    r = cfg.render
    rendered = (
        cfg.train.rays_per_image
        * cfg.train.images_per_iter
        * ((r.n_uniform if r.n_uniform_render is None else r.n_uniform_render) + r.n_importance)
    )
    rows = []
    print(f"{'job':<12}{'fused s':>10}{'torch s':>10}{'speed-up':>10}")
    for job, by_path in seconds.items():
        fused, plain = statistics.median(by_path["fused"]), statistics.median(by_path["torch"])
        row = {"job": job, "fused_s": fused, "torch_s": plain, "speedup": plain / fused, "all": by_path}
        if job == "train_step":
            row["rendered_points_per_s"] = {"fused": rendered / fused, "torch": rendered / plain}
        rows.append(row)
        print(f"{job:<12}{fused:>10.3f}{plain:>10.3f}{plain / fused:>9.2f}x")
    if "train_step" in seconds:
        pts = rows[0]["rendered_points_per_s"]
        print(f"train step rendered points/s: fused {pts['fused']:.0f}, torch {pts['torch']:.0f}")
    load_after = os.getloadavg()
    print(f"load average before / after: {load_before} / {load_after}")
    write_json(args.out, {
        "commit": git_version(ROOT), "threads": args.threads, "reps": args.reps, "steps": args.steps,
        "data": str(args.data) if args.data else "simulated (4 x 8 views)",
        "model": str(args.model) if args.model else None,
        "machine": f"{os.cpu_count()} CPUs, torch {torch.__version__}",
        "load_before": load_before, "load_after": load_after, "rows": rows,
    })  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
