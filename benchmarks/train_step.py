"""Training-step speed of the `fast` and `paper` presets: ms per step and rendered points per second.

    .venv/bin/python benchmarks/train_step.py [--data DIR] [--steps 10] [--threads 0] [--out FILE]

Without --data a small dataset is simulated into a temporary folder. Points/s counts the samples of the
differentiable pass (the ones that get the Eikonal double-backward), the SDF-only search samples are
reported separately. Benchmarks here are noisy: compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import torch

from softnerf.config import preset
from softnerf.data import load_dataset, simulate_dataset
from softnerf.train.trainer import Trainer


def bench(dataset, name: str, steps: int, device: str) -> dict:
    cfg = preset(name)
    cfg.field.init_fit_steps = 0  # the init fit is not what is measured
    trainer = Trainer(cfg, dataset, out=None, device=device, progress=False)
    trainer.iteration = cfg.train.coarse_iters + 1  # measure the error-guided phase, all levels on
    cfg.train.progressive_levels = False
    trainer.refresh_error_maps(torch.arange(min(8, len(trainer.data))))
    for _ in range(2):
        trainer.step()
    t0 = time.perf_counter()
    for _ in range(steps):
        trainer.step()
    dt = (time.perf_counter() - t0) / steps
    r = cfg.render
    rays = cfg.train.rays_per_image * cfg.train.images_per_iter
    rendered = (r.n_uniform if r.n_uniform_render is None else r.n_uniform_render) + r.n_importance
    search = r.n_uniform + r.n_importance - r.n_importance // max(1, r.up_sample_steps)
    return {
        "preset": name,
        "ms_per_step": 1000 * dt,
        "rays_per_step": rays,
        "rendered_points_per_step": rays * rendered,
        "rendered_points_per_s": rays * rendered / dt,
        "search_points_per_step": rays * search,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--presets", default="fast,paper")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_suffix(".json"))
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            root = simulate_dataset(Path(tmp) / "d", preset="fast", configs=4, views=8, test_configs=1,
                                    progress=False)  # fmt: skip
        dataset = load_dataset(root)
        rows = [bench(dataset, name, args.steps, args.device) for name in args.presets.split(",")]
    print(f"{'preset':8s} {'ms/step':>9s} {'rays':>6s} {'points/step':>12s} {'points/s':>10s}")
    for r in rows:
        print(
            f"{r['preset']:8s} {r['ms_per_step']:9.0f} {r['rays_per_step']:6d} "
            f"{r['rendered_points_per_step']:12d} {r['rendered_points_per_s']:10.0f}"
        )
    info = {"machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "device": args.device}  # fmt: skip
    args.out.write_text(json.dumps({"info": info, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
