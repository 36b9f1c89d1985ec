"""3D-aware motion planning on a trained self-model, measured by the simulator.

For each test configuration of a simulated dataset, the target is the simulator's centreline of that
configuration (transforms.json `configs[].centerline`, else simulated from robot.json); the planner
sees only the centreline (`softnerf.tasks.planning.plan`, sampling + gradient refinement); the planned
cable lengths are simulated and the achieved centreline compared with the target. Reports the median
and worst tip error, the mean centreline error and the seconds per plan; the goal (issue 5): median
tip error < 5 mm and < 10 s per plan on this CPU.

    .venv/bin/python benchmarks/planning.py --data data/default --run runs/fast \
        [--configs 21] [--out benchmarks/planning.json] [--threads 1]

Writes the JSON at --out, a markdown summary next to it (.md) and Fig. 6-like pictures of the best
and the worst plan (.best.png, .worst.png).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch


def targets(dataset, split: str, limit: int | None, spec) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(config id, cable lengths, target centreline) of a split's configurations."""
    from softnerf.robot import simulate_shape

    out = []
    for config, cables in list(dataset.configs(split).items())[:limit]:
        info = dataset.config_info(config)
        centerline = info.get("centerline")
        if centerline is None:
            centerline = simulate_shape(spec, cables).centerline
        out.append((config, np.asarray(cables), np.asarray(centerline, dtype=np.float64)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="simulated dataset (with robot.json)")
    parser.add_argument("--run", type=Path, required=True, help="trained run folder or model .pt")
    parser.add_argument("--split", default="test")
    parser.add_argument("--configs", type=int, default=None, help="at most this many configurations")
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--refine-steps", type=int, default=100)
    parser.add_argument("--points", type=int, default=32)
    parser.add_argument("--inside-floor", type=float, default=None, help="PlanConfig.inside_floor (m)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/planning.json"))
    args = parser.parse_args()

    from softnerf.data import load_dataset
    from softnerf.model import SelfModel
    from softnerf.robot import TrunkSpec
    from softnerf.tasks.damage import finite_json
    from softnerf.tasks.planning import PlanConfig, beyond_tip_points, plan_and_check, plan_score, plot_plan
    from softnerf.utils import atomic_write_text

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    dataset = load_dataset(args.data)
    if dataset.robot is None:
        raise SystemExit(f"{args.data}: no robot.json; the benchmark needs the simulator")
    spec = TrunkSpec.from_dict(dataset.robot, source=str(args.data / "robot.json"))
    model = SelfModel.load(args.run, device=args.device)
    cfg = PlanConfig(
        points=args.points,
        samples=args.samples,
        rounds=args.rounds,
        refine_steps=args.refine_steps,
        inside_floor=args.inside_floor,
        seed=args.seed,
    )
    rows = []
    details = {}
    print(
        f"{'config':>6} {'tip mm':>8} {'mean mm':>8} {'max mm':>8} {'sampling tip':>12} {'s':>6} "
        "inside score<=truth's"
    )
    for config, cables, target in targets(dataset, args.split, args.configs, spec):
        t0 = time.perf_counter()
        result, report = plan_and_check(model, target, spec, cfg)
        # the model's score of the true cable lengths: a plan scoring worse means the search failed,
        # one scoring better while far off means the model is wrong there
        query = np.concatenate(
            [result.points, beyond_tip_points(result.points, cfg.tip_clearance, cfg.tip_points)]
        )
        true_score = float(
            plan_score(model.sdf(query, cables), cfg.outside_weight, cfg.tip_points, cfg.inside_floor)
        )
        row = {
            "config": config,
            "tip_error_mm": report["tip_error_mm"],
            "mean_centerline_error_mm": report["mean_centerline_error_mm"],
            "max_centerline_error_mm": report["max_centerline_error_mm"],
            "sampling_tip_error_mm": report["sampling_check"]["tip_error_mm"],
            "seconds": result.seconds,
            "sampling_seconds": result.sampling["seconds"],
            "refine_seconds": result.refined.get("seconds", 0.0),
            "seconds_with_check": time.perf_counter() - t0,
            "score": result.score,
            "true_cables_score": true_score,
            "search_found_at_least_the_truth": result.score <= true_score + 1e-6,
            "sdf_sum": result.sdf_sum,
            "all_points_inside": result.inside,
            "planned_cables": result.cable_lengths.tolist(),
            "true_cables": cables.tolist(),
        }
        rows.append(row)
        details[config] = (result, report, target)
        print(
            f"{config:>6} {row['tip_error_mm']:>8.2f} {row['mean_centerline_error_mm']:>8.2f} "
            f"{row['max_centerline_error_mm']:>8.2f} {row['sampling_tip_error_mm']:>12.2f} "
            f"{row['seconds']:>6.1f} {row['all_points_inside']!s:>6} {row['search_found_at_least_the_truth']}"
        )
    if not rows:
        raise SystemExit(f"{args.data}: no configurations in split {args.split!r}")
    tips = np.array([r["tip_error_mm"] for r in rows])
    secs = np.array([r["seconds"] for r in rows])
    summary = {
        "plans": len(rows),
        "median_tip_error_mm": float(np.median(tips)),
        "worst_tip_error_mm": float(tips.max()),
        "median_sampling_tip_error_mm": float(np.median([r["sampling_tip_error_mm"] for r in rows])),
        "median_mean_centerline_error_mm": float(np.median([r["mean_centerline_error_mm"] for r in rows])),
        "median_seconds": float(np.median(secs)),
        "median_sampling_seconds": float(np.median([r["sampling_seconds"] for r in rows])),
        "median_refine_seconds": float(np.median([r["refine_seconds"] for r in rows])),
        "search_at_least_truth_share": float(np.mean([r["search_found_at_least_the_truth"] for r in rows])),
        "max_seconds": float(secs.max()),
        "goal_median_tip_below_5mm": bool(np.median(tips) < 5.0),
        "goal_below_10s_per_plan": bool(np.median(secs) < 10.0),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figures = {}
    for name, row in (("best", rows[int(tips.argmin())]), ("worst", rows[int(tips.argmax())])):
        result, report, target = details[row["config"]]
        from softnerf.robot import simulate_shape

        shapes = [(label, simulate_shape(spec, c).centerline) for label, c in result.snapshots[:-1]]
        shapes.append(("final (simulated)", np.asarray(report["achieved_centerline"])))
        path = args.out.with_suffix(f".{name}.png")
        title = f"config {row['config']}: tip error {row['tip_error_mm']:.1f} mm ({name})"
        figures[name] = str(plot_plan(path, target, shapes, result.history, title))
    record = {
        "benchmark": "planning",
        "data": str(args.data),
        "run": str(args.run),
        "split": args.split,
        "plan_config": vars(cfg),
        "model": {"method": model.method, "preset": model.config.preset, "meta": model.meta},
        "machine": {
            "platform": platform.platform(),
            "torch_threads": torch.get_num_threads(),
            "device": str(model.device),
        },
        "summary": summary,
        "rows": rows,
        "figures": figures,
    }
    atomic_write_text(args.out, json.dumps(finite_json(record), indent=2))
    md = [
        "# Planning benchmark",
        "",
        f"Data `{args.data}` ({args.split}, {len(rows)} configurations), model `{args.run}` "
        f"({model.method}, preset {model.config.preset}); {cfg.samples} samples x up to {cfg.rounds} rounds, "
        f"{cfg.refine_steps} Adam steps; {torch.get_num_threads()} torch threads on {model.device}.",
        "",
        "| median tip mm | worst tip mm | median tip, sampling only | median mean-centreline mm | "
        "median s / plan | max s |",
        "|---|---|---|---|---|---|",
        f"| {summary['median_tip_error_mm']:.2f} | {summary['worst_tip_error_mm']:.2f} | "
        f"{summary['median_sampling_tip_error_mm']:.2f} | {summary['median_mean_centerline_error_mm']:.2f} | "
        f"{summary['median_seconds']:.1f} | {summary['max_seconds']:.1f} |",
        "",
        f"Goals: median tip < 5 mm: {summary['goal_median_tip_below_5mm']}; < 10 s per plan: "
        f"{summary['goal_below_10s_per_plan']} (sampling {summary['median_sampling_seconds']:.1f} s + "
        f"refinement {summary['median_refine_seconds']:.1f} s). Plans scoring at least as well as the true "
        f"cable lengths under the model (else the search, not the model, failed): "
        f"{100 * summary['search_at_least_truth_share']:.0f} %. "
        f"Pictures: {figures['best']}, {figures['worst']}.",
    ]
    atomic_write_text(args.out.with_suffix(".md"), "\n".join(md) + "\n")
    print("\n".join(md[4:]))
    print(f"wrote {args.out} and {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
