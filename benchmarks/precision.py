"""The precision goal table (issue #12): train each row on a dataset, score its test configurations.

    .venv/bin/python benchmarks/precision.py --data DATA --out DIR [--rows fast,paper_field]
        [--iters N] [--seed S] [--resolution 256] [--threads 1] [--parallel] [--json FILE]

Rows (each a config made from the `fast` preset, trained with `--iters` and its schedule scaled):
- `fast`: the preset as it is at this commit;
- `paper_field`: the `fast` preset as it was before the precision levers (a2fa80f): no silhouette-box
  rays, the NeuS sharpness at the MLP rate; the paper's field (F_k concatenated) in both;
- `backbone`: `fast` with each point unbent along a cable-driven centre line of constant-curvature
  arcs (`field.backbone`, model.backbone); `backbone_only`: the same with no F_k at the decoder;
  `backbone_12`: 12 arcs instead of 6; `backbone_lr`: the warp at 5x the MLPs' learning rate
  (`train.lr_backbone` 5e-3), `backbone_lr3` at 3x (3e-3);
- `precise`: the `precise` preset (the same config as `backbone_lr3`, under its own preset name).

Rows of options since deleted as measured no gain (config_error, mask_sdf, deformation, warp_only,
box_error_map, cable_jitter) are in git history and docs/results/precision/README.md.

Each row trains in its own process (`softnerf train`, one thread unless `--threads`), then
`softnerf eval` meshes every test configuration at `--resolution`^3 and scores it
(docs/results/metrics.md). Prints the goal table with one column per row and writes DIR/precision.json.
Benchmarks here are noisy: training times are for the load printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from softnerf.eval.report import git_version, machine_info
from softnerf.utils import write_json

ROOT = Path(__file__).resolve().parents[1]
ROWS = {
    "fast": [],
    "paper_field": ["--train.box-rays", "0", "--train.lr-variance", "None"],
    "backbone": ["--field.backbone"],
    "backbone_only": ["--field.backbone", "--field.no-kinematic-concat"],
    "backbone_12": ["--field.backbone", "--field.backbone-segments", "12"],
    "backbone_lr": ["--field.backbone", "--train.lr-backbone", "5e-3"],
    "backbone_lr3": ["--field.backbone", "--train.lr-backbone", "3e-3"],
    "precise": ["--preset", "precise"],
}  # fmt: skip
# (metric key, statistic, label, goal, direction) of the goal table
GOALS = [
    ("fscore_2mm", "mean", "F-score at 2 mm, mean (%)", 92.0, "min"),
    ("tip_error_mm", "median", "tip error, median (mm)", 2.0, "max"),
    ("tip_error_mm", "worst", "tip error, worst (mm)", 6.0, "max"),
    ("fscore_1mm", "mean", "F-score at 1 mm, mean (%)", None, None),
    ("fscore_5mm", "mean", "F-score at 5 mm, mean (%)", None, None),
    ("completeness_last20_mm", "mean", "last 20 % completeness, mean (mm)", None, None),
    ("completion_ratio_2cm", "mean", "completion ratio 2 cm, gt->pred (%)", None, None),
    ("completion_ratio_2cm_pred_to_gt", "mean", "completion ratio 2 cm, pred->gt (%)", None, None),
]


def run_row(name: str, args: argparse.Namespace) -> dict:
    run = args.out / name
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    train = [
        sys.executable, "-m", "softnerf.cli", "train", "--data", str(args.data), "--out", str(run),
        "--preset", "fast", "--train.threads", str(args.threads), "--no-progress", *ROWS[name],
    ]  # fmt: skip
    if args.iters:
        train += ["--iters", str(args.iters)]
    if args.seed is not None:
        train += ["--train.seed", str(args.seed)]
    t0 = time.perf_counter()
    subprocess.run(train, check=True, env=env, cwd=ROOT)
    t_train = time.perf_counter() - t0
    evaluate = [
        sys.executable, "-m", "softnerf.cli", "eval", "--run", str(run), "--data", str(args.data),
        "--split", "test", "--resolution", str(args.resolution), "--views", "0", "--out", str(run / "eval"),
    ]  # fmt: skip
    subprocess.run(evaluate, check=True, env=env, cwd=ROOT)
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    return {
        "options": ROWS[name],
        "train_wall_s": t_train,
        "train_step_s": summary.get("train_seconds"),
        "iterations": summary.get("iterations"),
        "mean": metrics["mean"],
        "median": metrics["median"],
        "worst": metrics["worst"],
        "per_config": metrics["per_config"],
    }


def table(rows: dict[str, dict]) -> str:
    names = list(rows)
    lines = ["| figure | goal | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for key, stat, label, goal, direction in GOALS:
        goal_txt = "" if goal is None else ("<= " if direction == "max" else ">= ") + f"{goal:g}"
        cells = [f"{rows[n][stat].get(key, float('nan')):.1f}" for n in names]
        lines.append(f"| {label} | {goal_txt} | " + " | ".join(cells) + " |")
    cells = [f"{rows[n]['train_wall_s'] / 60:.1f}" for n in names]
    lines.append("| training wall time (min) | | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--rows", default="fast,paper_field")
    p.add_argument("--iters", type=int, default=None, help="iterations per row (default: the preset's)")
    p.add_argument("--seed", type=int, default=None, help="train.seed of every row (default: the preset's)")
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--parallel", action="store_true", help="run the rows at once (one process each)")
    p.add_argument("--json", type=Path, default=None, help="default: OUT/precision.json")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.rows.split(",") if n.strip()]
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        p.error(f"--rows: unknown row {unknown[0]!r}; choose from {', '.join(ROWS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    commit = git_version(ROOT)  # the tree the trainings start from (it may change while they run)
    with ThreadPoolExecutor(max_workers=len(names) if args.parallel else 1) as pool:
        rows = dict(zip(names, pool.map(lambda n: run_row(n, args), names), strict=True))
    result = {
        "benchmark": "precision",
        "data": str(args.data),
        "commit": commit,
        "commit_at_end": git_version(ROOT),
        "machine": machine_info(),
        "load_at_start": load,
        "iters": args.iters,
        "seed": args.seed,
        "resolution": args.resolution,
        "threads": args.threads,
        "rows": rows,
    }
    write_json(args.json or args.out / "precision.json", result)
    print(f"data {args.data}, commit {result['commit']}, load at start {load:.1f}")
    print(table(rows))


if __name__ == "__main__":
    main()
