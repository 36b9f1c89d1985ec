"""Mesh extraction cost: dense grid vs coarse-to-fine, on a trunk-sized field with an MLP's cost.

The field is a capsule the size of the trunk (19.5 cm long, 9 mm radius) plus a small random MLP's
output (amplitude <= 1 mm), so every query pays for a 4 x 128 MLP on a frequency encoding, as the
self-model's SDF decoder does (the real model adds the hash grid's lookups: more per query, the same
number of queries). The grid spans the trunk's workspace, as a self-model's mesh() would.

    .venv/bin/python benchmarks/mesh_extraction.py [--resolution 256] [--out benchmarks/mesh_extraction.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from softnerf.render.mesh import grid_to_mesh, sample_grid

BOUNDS = np.array([[-0.02, -0.11, -0.11], [0.21, 0.11, 0.11]])
LENGTH, RADIUS = 0.195, 0.009


class TrunkLikeSDF(nn.Module):
    """Capsule SDF along +x plus tanh(MLP(x)) * 1 mm; the MLP is random (seeded)."""

    def __init__(self, hidden: int = 128, layers: int = 4, freqs: int = 6, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.freqs = 2.0 ** torch.arange(freqs) * 10.0
        dims = [3 + 6 * freqs] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.Softplus(beta=100)]
        self.mlp = nn.Sequential(*mods, nn.Linear(hidden, 1))

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        a = p.new_tensor([0.0, 0.0, 0.0])
        b = p.new_tensor([LENGTH, 0.0, 0.0])
        t = ((p - a) @ (b - a) / (b - a).dot(b - a)).clamp(0, 1)
        capsule = (p - (a + t[:, None] * (b - a))).norm(dim=-1) - RADIUS
        x = p[:, :, None] * self.freqs.to(p.device)
        enc = torch.cat([p, torch.sin(x).flatten(1), torch.cos(x).flatten(1)], dim=-1)
        return capsule + 1e-3 * torch.tanh(self.mlp(enc)[:, 0])


def run(resolution: int, dense: bool, chunk: int, coarse_resolution: int) -> dict:
    field = TrunkLikeSDF().eval()
    probe = torch.rand(2**16, 3) * 0.2
    with torch.no_grad():
        field(probe)
        t = time.perf_counter()
        field(probe)
        us_per_query = (time.perf_counter() - t) / len(probe) * 1e6
    rows = {}
    modes = [("coarse_to_fine", True)] + ([("dense", False)] if dense else [])
    for name, ctf in modes:
        t0 = time.perf_counter()
        grid = sample_grid(
            field, BOUNDS, resolution, chunk=chunk, coarse_to_fine=ctf, coarse_resolution=coarse_resolution
        )
        t1 = time.perf_counter()
        mesh = grid_to_mesh(grid)
        t2 = time.perf_counter()
        rows[name] = {
            "seconds_total": t2 - t0,
            "seconds_field": t1 - t0,
            "seconds_marching_cubes": t2 - t1,
            "sdf_queries": int(grid.n_queries),
            "faces": len(mesh.faces),
            "area_m2": float(mesh.area),
            "volume_m3": float(mesh.volume),
            "_vertices": np.sort(mesh.vertices, axis=0),
        }
    result = {
        "resolution": resolution,
        "coarse_resolution": coarse_resolution,
        "bounds_m": BOUNDS.tolist(),
        "us_per_query": us_per_query,
        "torch_threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "modes": rows,
    }
    if dense:
        a, b = rows["coarse_to_fine"]["_vertices"], rows["dense"]["_vertices"]
        same = a.shape == b.shape
        result["meshes_identical"] = bool(same and np.array_equal(a, b))
        result["max_sorted_vertex_diff_m"] = float(np.abs(a - b).max()) if same else None
        result["speedup"] = rows["dense"]["seconds_total"] / rows["coarse_to_fine"]["seconds_total"]
        result["query_ratio"] = rows["dense"]["sdf_queries"] / rows["coarse_to_fine"]["sdf_queries"]
    for r in rows.values():
        r.pop("_vertices")
    return result


def print_table(res: dict) -> None:
    print(
        f"{res['resolution']}^3 grid over the trunk workspace; field {res['us_per_query']:.2f} us/query "
        f"({res['torch_threads']} torch threads)"
    )
    print(f"{'mode':<16}{'queries':>12}{'field s':>10}{'MC s':>8}{'total s':>10}{'faces':>10}")
    for name, r in res["modes"].items():
        print(
            f"{name:<16}{r['sdf_queries']:>12,}{r['seconds_field']:>10.2f}{r['seconds_marching_cubes']:>8.2f}"
            f"{r['seconds_total']:>10.2f}{r['faces']:>10,}"
        )
    if "speedup" in res:
        print(
            f"speed-up {res['speedup']:.1f}x, {res['query_ratio']:.1f}x fewer queries, "
            f"meshes identical: {res['meshes_identical']}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--coarse-resolution", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=2**18)
    ap.add_argument("--no-dense", action="store_true", help="skip the dense extraction")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_suffix(".json"))
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    res = run(args.resolution, not args.no_dense, args.chunk, args.coarse_resolution)
    print_table(res)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps(res, indent=2) + "\n")
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
