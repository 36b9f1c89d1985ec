"""Step time to the paper's quality on a dataset's test configurations, for the `fast` preset with the
fused hash-grid kernel ("kernel"), with the pure-PyTorch grid (the code before the kernel, "torch"),
and with the kernel and the schedule scaled to `--scaled-iters` ("scaled": `softnerf train --iters N`),
in one run.

    .venv/bin/python benchmarks/time_to_quality.py --data DATA [--iters 3000] [--eval-every 100]
        [--configs 5] [--resolution 128] [--threads 1] [--rows kernel,torch,scaled]
        [--scaled-iters 800] [--out FILE]

Every `--eval-every` iterations the model is meshed at `--resolution` for `--configs` test
configurations (evenly picked) and scored against their ground truth; the evaluation's time is kept out
of the clock (`experiments.reproduce.CurveRecorder`); each point also holds the precision metrics
(F-scores, tip error), so the row says where they stand when the paper's quality is reached.
The paper's quality (Table II, SoftNeRF): completion ratio >= 95.375 %, accuracy <= 0.241 cm,
completeness <= 0.766 cm, all three at one evaluation. A row stops at the first evaluation that
reaches it, or at `--iters`. Each row runs in its own process.
Benchmarks here are noisy: compare the rows of one run, and read the load printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from softnerf.config import preset, scale_schedule
from softnerf.data import load_dataset
from softnerf.eval.report import git_version
from softnerf.experiments.reproduce import CurveRecorder
from softnerf.train.trainer import Trainer
from softnerf.utils import pick_evenly, write_json

ROOT = Path(__file__).resolve().parents[1]
PAPER = {"completion_ratio_2cm": 95.375, "accuracy_cm": 0.241, "completeness_cm": 0.766}
# row -> (SOFTNERF_HASH_KERNEL, schedule): "full" is the preset's 3000-iteration schedule, cut at the
# quality; "scaled" is `softnerf train --iters N` with N = --scaled-iters (the schedule scaled to it)
ROWS = {"kernel": ("auto", "full"), "torch": ("off", "full"), "scaled": ("auto", "scaled")}


def reached(point: dict) -> bool:
    values = [point.get(k) for k in PAPER]
    if any(v is None for v in values):
        return False
    ratio, acc, comp = values
    return (
        ratio >= PAPER["completion_ratio_2cm"]
        and acc <= PAPER["accuracy_cm"]
        and comp <= PAPER["completeness_cm"]
    )


class StopAtQuality(Exception):
    pass


def run_row(args: argparse.Namespace) -> dict:
    """One training (in this process), stopping at the paper's quality."""
    dataset = load_dataset(args.data)
    cfg = preset("fast")
    if ROWS[args.row][1] == "scaled":
        cfg = scale_schedule(cfg, args.scaled_iters)
    else:
        cfg.train.iters = args.iters
    cfg.train.threads = args.threads
    torch.manual_seed(cfg.train.seed)
    trainer = Trainer(cfg, dataset, out=None, device="cpu", progress=False)
    configs = pick_evenly(dataset.configs("test"), args.configs)
    recorder = CurveRecorder(dataset, configs, args.resolution, args.points, args.eval_every, cfg.train.iters)

    def callback(t: Trainer) -> None:
        before = len(recorder.points)
        recorder(t)
        if len(recorder.points) > before:
            p = recorder.points[-1]
            print(f"  iter {p['iter']:>5}  step time {p['step_seconds']:>7.1f} s  "
                  f"ratio {p['completion_ratio_2cm']}  acc {p['accuracy_cm']}  comp {p['completeness_cm']}  "
                  f"F@2mm {p['fscore_2mm']}  tip {p['tip_error_mm']} mm",
                  flush=True)  # fmt: skip
            if reached(p):
                raise StopAtQuality

    trainer.callbacks.append(callback)
    recorder.start()
    t0 = time.perf_counter()
    try:
        trainer.train()
    except StopAtQuality:
        pass
    first = next((p for p in recorder.points if reached(p)), None)
    return {
        "kernel": os.environ.get("SOFTNERF_HASH_KERNEL", "auto"),
        "schedule_iters": cfg.train.iters,
        "iterations": trainer.iteration,
        "step_seconds": trainer.elapsed,
        "wall_seconds": time.perf_counter() - t0,
        "ms_per_step": 1000 * trainer.elapsed / max(1, trainer.iteration),
        "reached": first,
        "curve": recorder.points,
        "configs": configs,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--iters", type=int, default=3000)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--configs", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--points", type=int, default=20_000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rows", default="kernel,torch,scaled")
    ap.add_argument("--scaled-iters", type=int, default=800)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "speed" / "time_to_quality.json")
    ap.add_argument("--row-out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--row", choices=sorted(ROWS), default="kernel", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.row_out is not None:
        args.row_out.write_text(json.dumps(run_row(args)))
        return
    result = {
        "commit": git_version(ROOT),
        "data": str(args.data), "iters": args.iters, "eval_every": args.eval_every, "configs": args.configs,
        "resolution": args.resolution, "threads": args.threads, "paper": PAPER, "rows": {},
        "scaled_iters": args.scaled_iters,
        "machine": f"{os.cpu_count()} CPUs, torch {torch.__version__}",
    }  # fmt: skip
    for row in args.rows.split(","):
        kernel, schedule = ROWS[row]
        print(
            f"row {row} (SOFTNERF_HASH_KERNEL={kernel}, {schedule} schedule), load {os.getloadavg()}",
            flush=True,
        )
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "row.json"
            cmd = [sys.executable, __file__, *sys.argv[1:], "--row-out", str(out), "--row", row]
            subprocess.run(cmd, check=True, env={**os.environ, "SOFTNERF_HASH_KERNEL": kernel})
            result["rows"][row] = {**json.loads(out.read_text()), "load_after": os.getloadavg()}
    print(f"\n{'row':<8}{'ms/step':>9}{'to quality (step s)':>21}{'at iter':>9}")
    for row, r in result["rows"].items():
        first = r["reached"]
        when = f"{first['step_seconds']:>21.0f}{first['iter']:>9}" if first else f"{'not reached':>21}{'':>9}"
        print(f"{row:<8}{r['ms_per_step']:>9.0f}{when}")
    rows = result["rows"]
    if rows.get("torch", {}).get("reached"):
        base = rows["torch"]["reached"]["step_seconds"]
        result["speedup_to_quality"] = {}
        for row in ("kernel", "scaled"):
            if rows.get(row, {}).get("reached"):
                ratio = base / rows[row]["reached"]["step_seconds"]
                result["speedup_to_quality"][row] = ratio
                print(f"time to quality: {row} {ratio:.1f}x faster than the pure-PyTorch grid")
    write_json(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
