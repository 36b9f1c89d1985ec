"""Generalisation in cable space (issue #28): one preset trained on several robots, scored on settings
it never saw.

    .venv/bin/python benchmarks/generalization.py --out DIR [--robots trunk3,finger2,arm5,stubby6]
        [--preset precise] [--design halton] [--settings 20] [--views 24] [--resolution 160]
        [--test 8] [--val 4] [--iters N] [--seed S] [--parallel 2] [--json FILE]

Per robot (`examples/robots/NAME.json`, or `default` for the built-in trunk): `softnerf simulate` with
`--settings DESIGN` (training settings from the design; test and validation settings drawn uniformly
over the cable range, the same ones for every design at one seed), `softnerf train --preset PRESET`
(one thread), then `softnerf eval` on the test, validation and training splits. Choices are made on
the `val` numbers; `heldout` (the test split) is only reported.

Writes DIR/generalization.json (or --json): {"robots": [{"name", "cables", "length_m",
"train_settings", "preset", "design", "seed", "heldout": {...}, "val": {...}, "train": {...},
"train_wall_s", "in_hull"}], "commit", "dirty", "command", "machine"}; each split's record holds f1mm,
f2mm, f5mm (percent, means over settings), tip_median_mm, tip_worst_mm and wrong_direction (settings
whose predicted tip deflection is more than 45 degrees from the true one, `eval.metrics.bend_angle`).
Prints the table. Datasets are cached under DIR/data by their settings. `--gather A.json B.json ...`
trains nothing: it merges runs made separately (each robot record keeps its own commit, command and
machine) into --json and prints one table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

# this checkout's package, not whichever the environment has installed: a benchmark run from a worktree
# of another commit must record (and, in its subprocesses, run) that commit's code
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from softnerf.data.dataset import load_dataset  # noqa: E402
from softnerf.eval.metrics import WRONG_DIRECTION_DEG  # noqa: E402
from softnerf.eval.report import command_line, git_state, machine_info  # noqa: E402
from softnerf.robot import TrunkSpec  # noqa: E402
from softnerf.tasks import cable_coverage  # noqa: E402
from softnerf.utils import write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ROOT / "examples" / "robots"
SPLITS = {"heldout": "test", "val": "val", "train": "train"}


def robot_spec(name: str) -> tuple[TrunkSpec, list[str]]:
    if name == "default":
        return TrunkSpec(), []
    path = ROBOTS / f"{name}.json"
    if not path.exists():
        raise SystemExit(f"--robots: {path} does not exist")
    return TrunkSpec.load(path), ["--robot", str(path)]


def split_record(metrics: dict) -> dict:
    per = metrics["per_config"]
    angles = [m.get("bend_angle_deg") for m in per.values()]
    angles = [math.nan if a is None else float(a) for a in angles]  # NaN is written as null
    return {
        "f1mm": metrics["mean"]["fscore_1mm"],
        "f2mm": metrics["mean"]["fscore_2mm"],
        "f5mm": metrics["mean"]["fscore_5mm"],
        "tip_median_mm": metrics["median"]["tip_error_mm"],
        "tip_worst_mm": metrics["worst"]["tip_error_mm"],
        "wrong_direction": int(sum(a > WRONG_DIRECTION_DEG for a in angles if not math.isnan(a))),
        "bend_measured": int(sum(not math.isnan(a) for a in angles)),
        "settings": len(per),
        "per_setting": {
            c: {k: m.get(k) for k in ("tip_error_mm", "bend_angle_deg", "fscore_2mm")} for c, m in per.items()
        },
    }


def run_robot(name: str, args: argparse.Namespace) -> dict:
    spec, robot_args = robot_spec(name)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    configs = args.settings + args.test + args.val
    sizes = f"n{args.settings}_t{args.test}_v{args.val}_{args.views}x{args.resolution}"
    tag = f"{name}_{args.design}_{sizes}_s{args.seed}"
    data = args.out / "data" / tag
    if not (data / "transforms.json").exists():
        subprocess.run(
            [sys.executable, "-m", "softnerf.cli", "simulate", "--out", str(data), "--preset", "fast",
             "--configs", str(configs), "--test-configs", str(args.test), "--val-configs", str(args.val),
             "--views", str(args.views), "--resolution", str(args.resolution), "--settings", args.design,
             "--seed", str(args.seed), "--workers", "1", *robot_args],
            check=True, env=env, cwd=ROOT,
        )  # fmt: skip
    label = f"_{args.label}" if args.label else ""
    run = args.out / "runs" / f"{tag}_{args.preset}{label}_i{args.iters or 'preset'}_ts{args.train_seed}"
    train = [
        sys.executable, "-m", "softnerf.cli", "train", "--data", str(data), "--out", str(run),
        "--preset", args.preset, "--train.threads", "1", "--train.seed", str(args.train_seed),
        "--no-progress", *args.extra,
    ]  # fmt: skip
    if args.iters:
        train += ["--iters", str(args.iters)]
    t0 = time.perf_counter()
    if not (run / "model.pt").exists():
        subprocess.run(train, check=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    out: dict = {
        "name": name,
        "cables": len(spec.cable_angles_deg),
        "length_m": spec.length,
        "train_settings": args.settings,
        "preset": args.preset,
        "label": args.label or args.preset,
        "options": args.extra,
        "design": args.design,
        "seed": args.seed,
        "train_seed": args.train_seed,
        "iters": args.iters,
        "train_wall_s": wall,
    }
    for key, split in SPLITS.items():
        target = run / f"eval_{split}"
        if not (target / "metrics.json").exists():
            subprocess.run(
                [sys.executable, "-m", "softnerf.cli", "eval", "--run", str(run), "--data", str(data),
                 "--split", split, "--resolution", str(args.resolution_eval), "--views", "0",
                 "--out", str(target)],
                check=True, env=env, cwd=ROOT,
            )  # fmt: skip
        out[key] = split_record(json.loads((target / "metrics.json").read_text()))
    ds = load_dataset(data, check_images=False)
    train = np.array(list(ds.configs("train").values()))

    def inside(split: str) -> float:  # the share of a split's settings inside the training settings' hull
        return float(cable_coverage(train, np.array(list(ds.configs(split).values())), ds.cable_length_range)
                     .inside.mean())  # fmt: skip

    out["in_hull"] = {"heldout": inside("test"), "val": inside("val")}
    return out


def _f(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def table(robots: list[dict]) -> str:
    head = (
        "| robot | cables | length | row | design | split | F@1mm | F@2mm | F@5mm | tip median mm "
        "| tip worst mm | wrong dir. | in hull |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in robots:
        for key in ("heldout", "val", "train"):
            s = r[key]
            hull = f"{100 * r['in_hull'][key]:.0f} %" if key in r["in_hull"] else ""
            lines.append(
                f"| {r['name']} | {r['cables']} | {100 * r['length_m']:.0f} cm | "
                f"{r.get('label', r['preset'])} | {r['design']} | {key} | "
                f"{_f(s['f1mm'])} | "
                f"{_f(s['f2mm'])} | {_f(s['f5mm'])} | {_f(s['tip_median_mm'])} | {_f(s['tip_worst_mm'])} | "
                f"{s['wrong_direction']} / {s['bend_measured']} | {hull} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--robots", default="trunk3,finger2,arm5,stubby6")
    p.add_argument("--preset", default="precise")
    p.add_argument("--design", default="halton", choices=("pool", "halton"))
    p.add_argument("--settings", type=int, default=20, help="training settings per robot")
    p.add_argument("--views", type=int, default=24)
    p.add_argument("--resolution", type=int, default=160)
    p.add_argument("--resolution-eval", type=int, default=192, help="marching-cubes grid of the eval")
    p.add_argument("--test", type=int, default=8)
    p.add_argument("--val", type=int, default=4)
    p.add_argument("--iters", type=int, default=None, help="iterations (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="the dataset's seed (settings, held-out draws)")
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--label", default="", help="the row's name when `-- OPTIONS` change the preset")
    p.add_argument("--parallel", type=int, default=1, help="robots at once (one thread each)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--gather",
        type=Path,
        nargs="+",
        default=None,
        help="train nothing: merge these generalization JSONs into --json and print one table",
    )
    p.add_argument("extra", nargs="*", help="after --: more `softnerf train` options for every robot")
    args = p.parse_args(argv)
    if args.gather:
        parts = [json.loads(f.read_text()) for f in args.gather]
        merged = {
            "benchmark": "generalization",
            "robots": [{**r, "commit": part["commit"], "dirty": part["dirty"], "command": part["command"],
                        "machine": part["machine"], "load_at_start": part["load_at_start"],
                        "load_at_end": part["load_at_end"]} for part in parts for r in part["robots"]],
            "commit": sorted({part["commit"] for part in parts}),
            "dirty": any(part["dirty"] for part in parts),
            "command": command_line(),
            "machine": machine_info(),
            "gathered": [str(f) for f in args.gather],
        }  # fmt: skip
        write_json(args.json or args.out / "generalization.json", merged)
        print(table(merged["robots"]))
        return
    args.out.mkdir(parents=True, exist_ok=True)
    names = [n.strip() for n in args.robots.split(",") if n.strip()]
    state = git_state(ROOT)
    load = os.getloadavg()[0]
    with ThreadPoolExecutor(max_workers=max(1, args.parallel)) as pool:
        robots = list(pool.map(lambda n: run_robot(n, args), names))
    result = {
        "benchmark": "generalization",
        "robots": robots,
        "commit": None if state is None else state["version"].split("+")[0],
        "dirty": None if state is None else state["version"].endswith("+dirty"),
        "command": command_line(),
        "machine": machine_info(),
        "load_at_start": load,
        "load_at_end": os.getloadavg()[0],
    }
    write_json(args.json or args.out / "generalization.json", result)
    print(f"commit {result['commit']}{' (dirty)' if result['dirty'] else ''}, load {load:.1f} at start")
    print(table(robots))


if __name__ == "__main__":
    main()
