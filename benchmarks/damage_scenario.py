"""The paper's damage experiment (Sec. III-C) on the simulator, end to end.

Train on the intact trunk (or take a trained --run), simulate fresh data of the intact trunk and data
of the trunk without its last 2 discs, detect on both (the fresh data must NOT be flagged, the damaged
must), recover by training on the damaged data, and report the detection margins and the 3D metrics
on the damaged robot's held-out configurations before and after recovery
(`softnerf.experiments.damage_scenario.run_scenario`).

Full scale (the lead's run, once the fast model is good):
    .venv/bin/python benchmarks/damage_scenario.py --data data/default --run runs/fast --iters 5000
Small scale (minutes; proves the pipeline):
    .venv/bin/python benchmarks/damage_scenario.py --work /tmp/dmg --simulate-configs 8 --views 6 \
        --resolution 128 --train-preset tiny --train-iters 300 --iters 100 --eval-every 50 --threads 1

Writes the JSON at --out (default benchmarks/damage_scenario.json), a markdown summary next to it
(.md), and the scenario's folder (--work: data, recovered model, curve.csv / curve.png).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from softnerf.config import preset
from softnerf.data import simulate_dataset
from softnerf.eval.report import machine_info
from softnerf.experiments.damage_scenario import run_scenario, scenario_markdown
from softnerf.tasks.damage import DEFAULT_THRESHOLD
from softnerf.train.trainer import train_run
from softnerf.utils import atomic_write_text, resolve_device, write_json


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--data", type=Path, default=None, help="intact dataset (default: simulate into --work)"
    )
    parser.add_argument("--run", type=Path, default=None, help="trained run (default: train into --work)")
    parser.add_argument("--work", type=Path, default=Path("benchmarks/damage_scenario_work"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/damage_scenario.json"))
    parser.add_argument("--damage", type=int, default=2, help="terminal discs removed")
    parser.add_argument("--simulate-preset", default="tiny", help="preset of the intact data it simulates")
    parser.add_argument("--simulate-configs", type=int, default=None)
    parser.add_argument("--views", type=int, default=None, help="views per configuration of simulated data")
    parser.add_argument("--resolution", type=int, default=None)
    parser.add_argument("--train-preset", default="tiny", choices=["tiny", "fast", "paper"])
    parser.add_argument("--train-iters", type=int, default=None)
    parser.add_argument("--iters", type=int, default=5000, help="recovery iterations")
    parser.add_argument("--eval-every", type=int, default=1000)
    parser.add_argument(
        "--threshold", type=float, default=None, help="default: the module's DEFAULT_THRESHOLD"
    )
    parser.add_argument("--detect-views", type=int, default=4, help="views per configuration for detection")
    parser.add_argument("--max-configs", type=int, default=32, help="configurations used for detection")
    parser.add_argument("--downsample", type=int, default=None, help="N of the point measure (default: auto)")
    parser.add_argument("--mesh-configs", type=int, default=3)
    parser.add_argument("--mesh-resolution", type=int, default=128)
    parser.add_argument("--seed", type=int, default=1, help="seed of the new datasets")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    progress = not args.no_progress
    t0 = time.perf_counter()
    args.work.mkdir(parents=True, exist_ok=True)
    data = args.data
    if data is None:
        data = args.work / "data_intact"
        if not (data / "transforms.json").is_file():
            simulate_dataset(
                data, preset=args.simulate_preset, configs=args.simulate_configs, views=args.views,
                resolution=args.resolution, seed=0, progress=progress,
            )  # fmt: skip
    run = args.run
    train_seconds = None
    if run is None:
        run = args.work / "run_intact"
        if not (run / "model.pt").is_file():
            cfg = preset(args.train_preset)
            if args.train_iters is not None:
                cfg.train.iters = args.train_iters
            cfg.train.threads = args.threads
            t1 = time.perf_counter()
            train_run(data, run, cfg, device=args.device, progress=progress)
            train_seconds = time.perf_counter() - t1
    threshold = DEFAULT_THRESHOLD if args.threshold is None else args.threshold
    report = run_scenario(
        run, data, args.work / "scenario", damage=args.damage, iters=args.iters, eval_every=args.eval_every,
        threshold=threshold, views=args.detect_views, max_configs=args.max_configs, seed=args.seed,
        downsample=args.downsample,
        mesh_configs=args.mesh_configs, mesh_resolution=args.mesh_resolution, device=args.device,
        progress=progress,
    )  # fmt: skip
    record = {
        "benchmark": "damage_scenario",
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "intact_data": str(data),
        "run": str(run),
        "train_seconds": train_seconds,
        "machine": machine_info(str(resolve_device(args.device))),  # with the commit ("code_version")
        "seconds": round(time.perf_counter() - t0, 1),
        "report": report,
    }
    write_json(args.out, record)
    md = scenario_markdown(report)
    atomic_write_text(args.out.with_suffix(".md"), md)
    print(md)
    print(f"wrote {args.out} and {args.out.with_suffix('.md')} ({record['seconds']} s)")


if __name__ == "__main__":
    main()
