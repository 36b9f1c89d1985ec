"""How well a backbone model's warp registers the true bodies (`field.backbone`).
(docs/results/precision/README.md)

    .venv/bin/python benchmarks/warp_registration.py RUN/model.pt DATA [--json FILE]

The simulator's surface of 8 training settings (20,000 points each) is unbent by the model's learned
warp into its canonical frame. If the warp were exact, the unbent bodies would coincide. For each pair
of neighbouring settings, prints the median distance from one unbent body to the other's nearest
point, in mm, over the base (first 20 % of the canonical length), the middle and the last 20 %. The
sampling alone gives about 0.35 mm (the spacing of 20,000 points on the trunk).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from softnerf.data import load_dataset
from softnerf.eval.report import machine_info
from softnerf.model import SelfModel
from softnerf.utils import write_json

REGIONS = {"base_mm": (0.0, 0.2), "middle_mm": (0.2, 0.8), "last20_mm": (0.8, 1.01)}


def unbent_bodies(model: SelfModel, dataset, configs: list[int], n_points: int = 20000) -> list[np.ndarray]:
    """Each setting's true surface points, unbent by the model, in mm in the base frame (axial last)."""
    net, field = model.net, model.net.field
    out = []
    for c in configs:
        mesh = trimesh.load(dataset.mesh_path(c))
        points = torch.tensor(mesh.sample(n_points, seed=0), dtype=torch.float32)
        cables = torch.tensor(dataset.configs("train")[c][None], dtype=torch.float32)
        with torch.no_grad():
            f_k = field.kinematic_features(net.norm.cables(cables))
            canonical, _ = field.warp(net.norm.points(points), f_k)
            p0, r0 = field.backbone.base_pose()
            out.append(((canonical - p0) @ r0).numpy() * float(net.norm.scale) * 1000.0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("data", type=Path)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = SelfModel.load(args.model)
    if getattr(model.net.field, "backbone", None) is None:
        parser.error(f"{args.model}: not a backbone model (field.backbone is off)")
    dataset = load_dataset(args.data)
    train = sorted(dataset.configs("train"))
    configs = train[:: max(1, len(train) // 8)][:8]
    bodies = unbent_bodies(model, dataset, configs)
    length = max(float(b[:, 2].max()) for b in bodies)
    pairs = []
    for i in range(len(bodies)):
        for j in range(i + 1, min(i + 3, len(bodies))):
            dist, _ = cKDTree(bodies[j]).query(bodies[i])
            axial = bodies[i][:, 2]
            row = {"configs": [int(configs[i]), int(configs[j])]}
            for key, (lo, hi) in REGIONS.items():
                row[key] = float(np.median(dist[(axial >= lo * length) & (axial < hi * length)]))
            pairs.append(row)
            print(f"{configs[i]:4d} {configs[j]:4d}  " + "  ".join(f"{k} {row[k]:.2f}" for k in REGIONS))
    median = {k: float(np.median([p[k] for p in pairs])) for k in REGIONS}
    print("median over the pairs: " + ", ".join(f"{k} {v:.2f}" for k, v in median.items()))
    if args.json:
        write_json(args.json, {
            "benchmark": "warp_registration", "model": str(args.model), "data": str(args.data),
            "machine": machine_info(), "pairs": pairs, "median": median,
        })  # fmt: skip


if __name__ == "__main__":
    main()
