"""bf16 autocast for the field's MLPs on this CPU (issue #13's "precision" lever): the time of one SDF
query of N points in float32 and under torch.autocast(bfloat16), and the SDF error it costs near the
surface, in one run.

    .venv/bin/python benchmarks/bf16_field.py --model RUN/model.pt [--points 262144] [--repeats 3]
        [--threads 1] [--json FILE]

Points are uniform in the normalised scene box, for one cable setting (every cable at mid-range); the
error is over the points whose float32 SDF is within 5 % of the box's half-size of the surface, in mm.
Benchmarks here are noisy: compare the two rows of one run, and read the load printed with them.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch

from softnerf.eval.report import git_version, machine_info
from softnerf.model import SelfModel
from softnerf.utils import write_json

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--points", type=int, default=262144)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=ROOT / "docs" / "results" / "speed" / "bf16_field.json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    model = SelfModel.load(args.model)
    net = model.net
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(args.points, 3, generator=gen) * 2 - 1
    mid = torch.as_tensor(model.cable_length_range.mean(axis=1), dtype=torch.float32)[None]
    f_k = net.kinematic_features(mid).expand(args.points, -1)

    def query(bf16: bool) -> torch.Tensor:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return net.sdf_normalized(x, f_k).float()

    load = os.getloadavg()[0]
    ref = query(False)
    near = ref.abs() < 0.05
    rows = {}
    for name, bf16 in (("float32", False), ("bf16 autocast", True)):
        query(bf16)  # warm-up
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            out = query(bf16)
            times.append(time.perf_counter() - t)
        err_mm = (out - ref)[near].abs() * float(net.norm.scale) * 1000
        rows[name] = {
            "seconds": min(times),
            "points_per_s": args.points / min(times),
            "max_error_mm": float(err_mm.max()),
            "mean_error_mm": float(err_mm.mean()),
        }
    ratio = rows["bf16 autocast"]["seconds"] / rows["float32"]["seconds"]
    result = {
        "benchmark": "bf16_field",
        "model": str(args.model),
        "commit": git_version(ROOT),
        "machine": machine_info(),
        "load_at_start": load,
        "threads": args.threads,
        "points": args.points,
        "near_surface_points": int(near.sum()),
        "rows": rows,
        "bf16_over_float32_time": ratio,
    }
    write_json(args.json, result)
    print(f"model {args.model}, commit {result['commit']}, {args.threads} thread(s), load {load:.1f}")
    print("| query | seconds | points/s | max error near surface (mm) | mean error (mm) |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        print(
            f"| {name} | {r['seconds']:.3f} | {r['points_per_s'] / 1e6:.2f} M | {r['max_error_mm']:.3f} "
            f"| {r['mean_error_mm']:.4f} |"
        )
    print(f"bf16 / float32 time: {ratio:.2f}")


if __name__ == "__main__":
    main()
