"""Where a model's surface sits against the true one, along the body (docs/results/precision/README.md).

    .venv/bin/python benchmarks/surface_offset.py RUN/model.pt DATA [--configs 21] [--json FILE]

The model's signed distance (mm) at area-weighted samples of each true mesh's surface, and at the true
tip (the end face's centre, `softnerf.eval.body.fit_body`). Positive: the true surface lies outside the
predicted body (the prediction is too thin or too short there); negative: inside it (too thick or too
long). Per setting, the median over the samples whose body coordinate is in the base [0, 0.4), middle
[0.4, 0.8), last 20 % [0.8, 1] and last 3 % [0.97, 1]; then the median and mean over the settings, for
the training and the held-out settings. It needs no mesh of the prediction, so marching cubes' own
error is not in it; a metric SDF is assumed (SoftNeRF, not TRBST). The last column gives the camera's
pixel footprint at the robot's base, the scale of what the training masks can tell apart.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import trimesh

from softnerf.data import load_dataset
from softnerf.eval.body import fit_body
from softnerf.eval.metrics import sample_surface
from softnerf.eval.report import machine_info
from softnerf.model import SelfModel
from softnerf.utils import pick_evenly, write_json

PARTS = {"base": (0.0, 0.4), "middle": (0.4, 0.8), "last20": (0.8, 1.01), "last3": (0.97, 1.01)}


def offsets(model: SelfModel, mesh: trimesh.Trimesh, cables: np.ndarray, n_points: int) -> dict[str, float]:
    """The model's SDF (mm) at the mesh's surface samples, median per part of the body, and at its tip."""
    points = sample_surface(mesh, n_points, seed=0)
    body = fit_body(points)
    sdf = 1000.0 * np.asarray(model.sdf(points, cables), dtype=np.float64).ravel()
    out = {
        name: float(np.median(sdf[(body.coordinate >= a) & (body.coordinate < b)]))
        for name, (a, b) in PARTS.items()
    }
    out["tip_point"] = 1000.0 * float(np.asarray(model.sdf(body.tip[None], cables)).ravel()[0])
    return out


def pixel_mm(dataset) -> float:
    """The median over the training frames of one pixel's width (mm) at the scene origin (the base)."""
    frames = dataset.split("train")
    return float(np.median([1000.0 * np.linalg.norm(f.camera.c2w[:3, 3]) / f.camera.fx for f in frames]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("data", type=Path)
    parser.add_argument("--configs", type=int, default=21, help="settings per split, spread evenly")
    parser.add_argument("--points", type=int, default=20_000, help="surface samples per mesh")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = SelfModel.load(args.model, device="cpu")
    if not model.net.sdf_is_metric:
        parser.error(f"{args.model}: its field is not a signed distance ({model.method})")
    dataset = load_dataset(args.data)
    rows = {}
    for split in ("train", "test"):
        settings = dataset.configs(split)
        chosen = pick_evenly(settings, args.configs)
        per = {c: offsets(model, trimesh.load(dataset.mesh_path(c)), np.asarray(settings[c]), args.points)
               for c in chosen}  # fmt: skip
        keys = [*PARTS, "tip_point"]
        values = np.array([[p[k] for k in keys] for p in per.values()])
        rows[split] = {
            "settings": len(chosen),
            "median_mm": dict(zip(keys, np.median(values, 0).round(3).tolist())),
            "mean_mm": dict(zip(keys, values.mean(0).round(3).tolist())),
            "per_setting_mm": {str(c): {k: round(v, 3) for k, v in p.items()} for c, p in per.items()},
        }
    px = pixel_mm(dataset)
    print("| split | settings | base | middle | last 20 % | last 3 % | true tip point | pixel at the base |")
    print("|---|---|---|---|---|---|---|---|")
    for split, r in rows.items():
        m = r["median_mm"]
        print(f"| {split} | {r['settings']} | {m['base']:+.2f} | {m['middle']:+.2f} | {m['last20']:+.2f} | "
              f"{m['last3']:+.2f} | {m['tip_point']:+.2f} | {px:.2f} |")  # fmt: skip
    if args.json is not None:
        write_json(args.json, {"model": str(args.model), "data": str(args.data), "pixel_mm": px, "rows": rows,
                               "machine_info": machine_info("cpu")})  # fmt: skip


if __name__ == "__main__":
    main()
