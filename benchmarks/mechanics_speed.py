"""Speed and key numbers of the trunk mechanics (default TrunkSpec).

Prints a table and writes JSON (--out, default benchmarks/mechanics_speed.json):
seconds per configuration over quasi-random cable settings (cold starts, warm starts along the
batch, and the 2-process pool), the rest tip sag under gravity, the bending angle of each cable at
maximum contraction, the axial compression with all cables at maximum contraction, and tensions.

    .venv/bin/python benchmarks/mechanics_speed.py [--configs 20] [--out benchmarks/mechanics_speed.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.stats import qmc

from softnerf.robot import RobotShape, TrunkSpec, simulate_shape, simulate_shapes
from softnerf.robot.mechanics import _problem


def _backbone_length(shape: RobotShape) -> float:
    return float(np.sum(np.linalg.norm(np.diff(shape.centerline, axis=0), axis=1)))


def _shape_numbers(shape: RobotShape) -> dict:
    return {
        "tip_mm": (shape.tip_position * 1000).round(2).tolist(),
        "bending_angle_deg": round(math.degrees(shape.bending_angle()), 2),
        "tensions_N": shape.tensions.round(3).tolist(),
        "max_joint_angle_deg": round(math.degrees(float(np.max(np.abs(shape.coordinates[:, :3])))), 2),
        "iterations": shape.iterations,
        "converged": shape.converged,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", type=int, default=20, help="quasi-random cable settings to time")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/mechanics_speed.json"))
    args = ap.parse_args()

    spec = TrunkSpec()
    rod = _problem(spec).rod
    rest = spec.rest_cable_lengths()
    lo, hi = spec.cable_length_range.T
    cmds = qmc.scale(qmc.Halton(d=4, scramble=True, seed=0).random(args.configs), lo, hi)

    simulate_shape(spec, hi)  # build the rod model once (cached per spec)
    t0 = time.perf_counter()
    cold = [simulate_shape(spec, c) for c in cmds]
    t_cold = (time.perf_counter() - t0) / len(cmds)
    per_config = []
    for c in cmds[:5]:
        t = time.perf_counter()
        simulate_shape(spec, c)
        per_config.append(time.perf_counter() - t)
    t0 = time.perf_counter()
    warm = simulate_shapes(spec, cmds, workers=1, warm_start=True)
    t_warm = (time.perf_counter() - t0) / len(cmds)
    t0 = time.perf_counter()
    simulate_shapes(spec, cmds, workers=2)
    t_pool = (time.perf_counter() - t0) / len(cmds)
    t0 = time.perf_counter()
    for s in cold:
        s.__dict__.pop("mesh", None)
        _ = s.mesh
    t_mesh = (time.perf_counter() - t0) / len(cold)
    max_diff = max(float(np.max(np.abs(a.centerline - b.centerline))) for a, b in zip(cold, warm))

    free = simulate_shape(spec, hi)
    at_rest = simulate_shape(spec, rest)
    singles = []
    for i in range(spec.n_cables):
        c = hi.copy()
        c[i] = lo[i]
        singles.append(simulate_shape(spec, c))
    all_pull = simulate_shape(spec, lo)
    compression = _backbone_length(free) - _backbone_length(all_pull)

    result = {
        "spec": spec.to_dict(),
        "links": rod.n_links,
        "dof": rod.n_dof,
        "mass_kg": spec.mass(),
        "configs": len(cmds),
        "seconds_per_config_cold": t_cold,
        "seconds_per_config_cold_first5": per_config,
        "seconds_per_config_warm_batch": t_warm,
        "seconds_per_config_pool2": t_pool,
        "seconds_mesh": t_mesh,
        "estimate_123_configs_pool2_s": 123 * t_pool,
        "cold_vs_warm_max_centerline_diff_m": max_diff,
        "iterations_cold": [s.iterations for s in cold],
        "converged_cold": int(sum(s.converged for s in cold)),
        "max_residual_cold": max(s.residual for s in cold),
        "max_tension_cold_N": max(float(s.tensions.max()) for s in cold),
        "rest_tip_sag_mm": -free.tip_position[2] * 1000,
        "rest_tip_sag_percent": -free.tip_position[2] / spec.length * 100,
        "tip_sag_at_rest_lengths_mm": -at_rest.tip_position[2] * 1000,
        "tensions_at_rest_lengths_N": at_rest.tensions.tolist(),
        "single_cable_max_contraction": [_shape_numbers(s) for s in singles],
        "max_bending_angle_deg": max(math.degrees(s.bending_angle()) for s in singles),
        "min_bending_angle_deg": min(math.degrees(s.bending_angle()) for s in singles),
        "all_cables_max_contraction": _shape_numbers(all_pull),
        "axial_compression_all_cables_mm": compression * 1000,
        "axial_compression_all_cables_percent": compression / _backbone_length(free) * 100,
    }

    rows = [
        ("links / dof", f"{rod.n_links} / {rod.n_dof}"),
        (
            "E (MPa), density, mass (g)",
            f"{spec.youngs_modulus / 1e6:.1f}, {spec.density:.0f}, {spec.mass() * 1e3:.1f}",
        ),
        ("s/config cold (mean)", f"{t_cold:.3f}"),
        ("s/config warm batch", f"{t_warm:.3f}"),
        ("s/config pool of 2", f"{t_pool:.3f}"),
        ("s/mesh", f"{t_mesh:.4f}"),
        ("converged cold", f"{result['converged_cold']}/{len(cmds)}"),
        (
            "iterations cold (min/mean/max)",
            "{}/{:.1f}/{}".format(
                min(result["iterations_cold"]),
                np.mean(result["iterations_cold"]),
                max(result["iterations_cold"]),
            ),
        ),
        ("cold vs warm max diff (m)", f"{max_diff:.2e}"),
        (
            "rest tip sag, all slack",
            f"{result['rest_tip_sag_mm']:.1f} mm = {result['rest_tip_sag_percent']:.1f} %",
        ),
        (
            "tip sag at rest lengths",
            f"{result['tip_sag_at_rest_lengths_mm']:.1f} mm, T={np.round(at_rest.tensions, 2)}",
        ),
    ]
    for i, s in enumerate(singles):
        rows.append(
            (
                f"cable{i} at max contraction",
                f"{math.degrees(s.bending_angle()):.1f} deg, T={s.tensions[i]:.2f} N, {s.iterations} it",
            )
        )
    rows.append(
        (
            "all 4 at max contraction",
            f"compression {compression * 1000:.1f} mm "
            f"({result['axial_compression_all_cables_percent']:.1f} %), "
            f"T={np.round(all_pull.tensions, 1)} N, "
            f"max joint {result['all_cables_max_contraction']['max_joint_angle_deg']:.0f} deg",
        )
    )
    width = max(len(r[0]) for r in rows)
    print(f"mechanics_speed ({len(cmds)} quasi-random settings, default TrunkSpec)")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{args.out.name}.", dir=args.out.parent)
    with os.fdopen(fd, "w") as fh:
        json.dump(result, fh, indent=2)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
