"""Inference speed of a trained self-model: a mask render and a full render of a 200 px view, a mesh
at 256^3 and a 1,000-candidate planning sweep, with 1 and 2 threads; seconds and field points/s.

    .venv/bin/python benchmarks/inference.py --run RUN --data DATA [--baseline REV] [--out FILE]

`--baseline REV` also measures the code of git revision REV (exported with `git archive` into a
temporary folder and run in a subprocess) on the same model, view and machine, and prints the ratios.
Points/s counts the points the field's SDF was evaluated at. Benchmarks here are noisy: compare the rows
of one run, and read the load printed with them.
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

import numpy as np
import torch

from softnerf.data import load_dataset
from softnerf.eval.plots import scaled_camera
from softnerf.eval.report import git_version
from softnerf.model import SelfModel
from softnerf.utils import write_json

ROOT = Path(__file__).resolve().parents[1]


class QueryCounter:
    """Counts the points the field's SDF is evaluated at (every SDF or colour query goes through
    `sdf_and_features`)."""

    def __init__(self, model: SelfModel):
        self.count = 0
        field = model.net.field
        forward = field.sdf_and_features

        def counted(x: torch.Tensor, f_k: torch.Tensor):
            self.count += x.shape[0]
            return forward(x, f_k)

        field.sdf_and_features = counted


def timed(fn, counter: QueryCounter, repeat: int) -> dict[str, float]:
    fn()  # warm-up
    counter.count = 0
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    seconds = (time.perf_counter() - t0) / repeat
    points = counter.count / repeat
    return {"seconds": seconds, "points": points, "points_per_s": points / seconds}


def measure(run: Path, data: Path, width: int, resolution: int, candidates: int, threads: list[int]) -> dict:
    model = SelfModel.load(run, device="cpu")
    dataset = load_dataset(data)
    frame = (dataset.split("test") or dataset.frames)[0]
    camera = scaled_camera(frame.camera, width)
    cables = np.asarray(frame.cable_lengths, dtype=np.float64)
    lo, hi = model.cable_length_range[:, 0], model.cable_length_range[:, 1]
    sweep = lo + (hi - lo) * np.random.default_rng(0).random((candidates, model.num_cables))
    points = np.linspace(model.scene_box[0], model.scene_box[1], 64)  # a line of query points
    counter = QueryCounter(model)
    jobs = {
        "mask_render": (lambda: model.render(camera, cables, with_rgb=False), 2),
        "full_render": (lambda: model.render(camera, cables), 2),
        "mesh": (lambda: model.mesh(cables, resolution=resolution), 1),
        "planning_sweep": (lambda: model.sdf(points, sweep), 2),
    }
    rows = []
    for n in threads:
        torch.set_num_threads(n)
        for name, (fn, repeat) in jobs.items():
            rows.append({"job": name, "threads": n, **timed(fn, counter, repeat)})
            print(f"  {name} ({n} thread(s)): {rows[-1]['seconds']:.3f} s", file=sys.stderr, flush=True)
    mask = model.render(camera, cables, with_rgb=False)["mask"]
    return {
        "rows": rows,
        "view": {"frame": frame.index, "width": camera.width, "height": camera.height},
        "mask_pixels_over_half": int((mask > 0.5).sum()),
    }


def baseline(rev: str, args: argparse.Namespace) -> dict:
    """The same measurements on the code of `rev`, in a subprocess."""
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", rev, "softnerf"], check=True, capture_output=True
        )
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        out = Path(tmp) / "baseline.json"
        options = {"--run": args.run, "--data": args.data, "--width": args.width,
                   "--resolution": args.resolution, "--candidates": args.candidates,
                   "--threads": args.threads, "--out": out}  # fmt: skip
        cmd = [sys.executable, __file__, *[str(v) for kv in options.items() for v in kv], "--inner"]
        subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": tmp})
        return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--width", type=int, default=200)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--candidates", type=int, default=1000)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--baseline", default=None, help="git revision to measure in the same run")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "speed" / "inference.json")
    ap.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    result = measure(args.run, args.data, args.width, args.resolution, args.candidates, threads)
    if args.inner:
        args.out.write_text(json.dumps(result))
        return
    result.update({
        "commit": git_version(ROOT),
        "machine": f"{os.cpu_count()} CPUs, torch {torch.__version__}",
        "load_before": os.getloadavg(),
        "run": str(args.run),
    })  # fmt: skip
    if args.baseline:
        result["baseline"] = {"rev": args.baseline, **baseline(args.baseline, args)}
    result["load_after"] = os.getloadavg()
    base = {(r["job"], r["threads"]): r for r in result.get("baseline", {}).get("rows", [])}
    print(f"{'job':<16}{'threads':>8}{'seconds':>10}{'Mpoints/s':>11}{'baseline s':>12}{'speed-up':>10}")
    for r in result["rows"]:
        b = base.get((r["job"], r["threads"]))
        extra = f"{b['seconds']:>12.3f}{b['seconds'] / r['seconds']:>9.1f}x" if b else ""
        print(f"{r['job']:<16}{r['threads']:>8}{r['seconds']:>10.3f}{r['points_per_s'] / 1e6:>11.3f}{extra}")
    print(f"load average before / after: {result['load_before']} / {result['load_after']}")
    write_json(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
