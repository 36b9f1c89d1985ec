"""Speed of the hash grid on the CPU: the pure-PyTorch path against the fused kernel (model/hash_kernel.py).

    .venv/bin/python benchmarks/hash_grid.py [--preset fast] [--points 24576] [--reps 5] [--threads 1,2]
                                             [--out docs/results/speed/hash_grid.json]

Workloads, each in points/s (median of --reps; both paths take turns in every repetition, each timed on
its second consecutive call):
- forward:  F_g(x) under torch.inference_mode() (renders, meshes, the SDF-only search);
- fwd+bwd:  F_g(x), then the backward to the table and to x;
- train:    a training step's grid part: F_g(x), sdf = F_g(x) . w, dSDF/dx with create_graph=True, and the
            backward of mean(sdf^2) + mean((|dSDF/dx| - 1)^2) (the Eikonal term: the double backward to the
            table, to w and to x).
Points: "rays" (512 rays x 48 sorted samples over half the unit cube, as a training step sees them; set by
--points) and "uniform" (i.i.d. in [0, 1]^3, the cache's worst case). The machine's load average is
recorded before and after: benchmarks on a shared machine are noisy, compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from softnerf.config import preset
from softnerf.model import hash_kernel
from softnerf.model.encoders import HashGrid

WORKLOADS = ("forward", "fwd+bwd", "train")


def make_points(kind: str, n: int, gen: torch.Generator) -> torch.Tensor:
    if kind == "uniform":
        return torch.rand(n, 3, generator=gen)
    samples = 48
    rays = max(1, n // samples)
    origin = 0.2 + 0.6 * torch.rand(rays, 1, 3, generator=gen)
    direction = torch.nn.functional.normalize(torch.randn(rays, 1, 3, generator=gen), dim=-1)
    t = torch.linspace(-0.25, 0.25, samples)[None, :, None]
    return (origin + t * direction).reshape(-1, 3).clamp(0.0, 1.0).contiguous()


def run(workload: str, grid: HashGrid, head: torch.nn.Parameter, x0: torch.Tensor, g: torch.Tensor) -> None:
    grid.table.grad = None
    head.grad = None
    if workload == "forward":
        with torch.inference_mode():
            grid(x0)
    elif workload == "fwd+bwd":
        x = x0.detach().requires_grad_(True)
        grid(x).backward(g)
    else:
        x = x0.detach().requires_grad_(True)
        sdf = grid(x) @ head
        (grad,) = torch.autograd.grad(sdf.sum(), x, create_graph=True)
        loss = sdf.square().mean() + (grad.norm(dim=-1) - 1.0).square().mean()
        loss.backward()


def bench(grid: HashGrid, head, x0: torch.Tensor, reps: int) -> dict:
    g = torch.randn(x0.shape[0], grid.output_dim, generator=torch.Generator().manual_seed(1))
    times: dict[tuple[str, str], list[float]] = {}
    backends = {"torch": "off", "kernel": "on"}
    for _ in range(reps):
        for workload in WORKLOADS:
            for name, mode in backends.items():
                grid.kernel = mode
                # an untimed call first: the memory allocator then serves this path's buffers as it does
                # in a loop of its own (right after the other path's large buffers it pages memory in
                # afresh, which a training run does not see)
                run(workload, grid, head, x0, g)
                t0 = time.perf_counter()
                run(workload, grid, head, x0, g)
                times.setdefault((workload, name), []).append(time.perf_counter() - t0)
    out = {}
    for workload in WORKLOADS:
        row = {}
        for name in backends:
            ts = times[(workload, name)]
            row[name] = {"median_s": statistics.median(ts), "min_s": min(ts),
                         "points_per_s": x0.shape[0] / statistics.median(ts)}  # fmt: skip
        row["speedup"] = row["torch"]["median_s"] / row["kernel"]["median_s"]
        out[workload] = row
    return out


def check(grid: HashGrid, x0: torch.Tensor) -> float:
    """Largest relative difference of the two paths' forward (a sanity check of what is timed)."""
    with torch.inference_mode():
        grid.kernel = "off"
        ref = grid(x0)
        grid.kernel = "on"
        out = grid(x0)
    return float((out - ref).abs().max() / ref.abs().max().clamp_min(1e-30))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--points", type=int, default=24576, help="points per call (a `fast` step renders 24576)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--kinds", default="rays,uniform")
    ap.add_argument("--out", type=Path, default=Path("docs/results/speed/hash_grid.json"))
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    hash_kernel.available(required=True)  # build (or load the cached build) before any timing
    load_before = os.getloadavg()
    torch.manual_seed(0)
    cfg = preset(args.preset).field.hash_grid
    grid = HashGrid(cfg)
    with torch.no_grad():
        grid.table.uniform_(-0.1, 0.1)  # trained-like magnitudes rather than the 1e-4 init
    head = torch.nn.Parameter(torch.randn(grid.output_dim, generator=torch.Generator().manual_seed(2)))
    gen = torch.Generator().manual_seed(0)
    rows = []
    for kind in args.kinds.split(","):
        x0 = make_points(kind, args.points, gen)
        err = check(grid, x0)
        for threads in (int(t) for t in args.threads.split(",")):
            torch.set_num_threads(threads)
            res = bench(grid, head, x0, args.reps)
            for workload, r in res.items():
                rows.append({"points": kind, "n": x0.shape[0], "threads": threads, "workload": workload,
                             "torch": r["torch"], "kernel": r["kernel"], "speedup": r["speedup"],
                             "forward_rel_diff": err})  # fmt: skip
    load_after = os.getloadavg()
    print(f"hash grid, preset {args.preset}: {cfg.n_levels} levels x {cfg.features_per_level} features, "
          f"table 2^{cfg.log2_table_size}, R {cfg.base_resolution}..{cfg.max_resolution}")  # fmt: skip
    print(f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f} ({os.cpu_count()} CPUs)")
    head = ("points", "thr", "workload", "torch pts/s", "kernel pts/s", "speedup")
    print("{:8s} {:>3s} {:9s} {:>12s} {:>13s} {:>8s}".format(*head))
    for r in rows:
        print(
            f"{r['points']:8s} {r['threads']:3d} {r['workload']:9s} {r['torch']['points_per_s']:12.0f} "
            f"{r['kernel']['points_per_s']:13.0f} {r['speedup']:7.1f}x"
        )
    info = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "preset": args.preset,
        "grid": {
            "n_levels": cfg.n_levels,
            "features_per_level": cfg.features_per_level,
            "log2_table_size": cfg.log2_table_size,
            "base_resolution": cfg.base_resolution,
            "max_resolution": cfg.max_resolution,
        },
        "reps": args.reps,
        "load_average_before": load_before,
        "load_average_after": load_after,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"info": info, "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
