"""`softnerf demo`: the quick-start job. A small simulated dataset, a short training, a report."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from softnerf.config import preset
from softnerf.data import load_dataset, simulate_dataset
from softnerf.eval.evaluate import evaluate
from softnerf.train.trainer import train_run
from softnerf.utils import atomic_write_text, write_json


def demo(
    out: Path = Path("out/demo"),
    configs: int = 24,
    views: int = 24,
    resolution: int = 128,
    test_configs: int = 4,
    iters: int = 600,
    device: str = "auto",
    overwrite: bool = False,
) -> None:
    """Simulate a small trunk dataset, train SoftNeRF (fast preset, few iterations), evaluate it on the
    held-out configurations and write OUT/report.md.

    Args:
        out: output folder (OUT/data, OUT/run, OUT/report.md).
        configs: simulated cable configurations.
        views: camera views per configuration.
        resolution: image size in pixels.
        test_configs: configurations held out for evaluation.
        iters: training iterations.
        device: auto, cpu or cuda.
        overwrite: replace an existing OUT.
    """
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out}: exists and is not empty; pass --overwrite or another --out")
        shutil.rmtree(out)
    t0 = time.perf_counter()
    data = simulate_dataset(
        out / "data", preset="fast", configs=configs, views=views, resolution=resolution,
        test_configs=test_configs, seed=0,
    )  # fmt: skip
    t_sim = time.perf_counter() - t0
    cfg = preset("fast")
    cfg.train.iters = iters
    model = train_run(data, out / "run", cfg, device=device)
    t_train = time.perf_counter() - t0 - t_sim
    metrics = evaluate(model, load_dataset(data), split="test", resolution=128, out=out / "eval", views=4)
    t_eval = time.perf_counter() - t0 - t_sim - t_train
    mean = metrics["mean"]
    lines = [
        "# SoftNeRF demo report",
        "",
        f"Dataset: {configs} configurations x {views} views at {resolution} px ({test_configs} held out), "
        f"simulated in {t_sim:.0f} s: `{data}` (contact sheet: `data/preview.png`).",
        f"Training: SoftNeRF, `fast` preset, {iters} iterations in {t_train:.0f} s on {model.device}.",
        f"Evaluation on the held-out configurations (meshes at 128^3, 4 views each) in {t_eval:.0f} s.",
        "",
        "| metric | value |",
        "|---|---|",
        *[f"| {k} | {v:.3f} |" for k, v in mean.items()],
        "",
        "Accuracy: mean distance from the predicted surface to the ground truth; Completeness: from the",
        "ground truth to the prediction; Completion ratio: share of ground-truth points within 2 cm (cm, %).",
        "A demo-sized run: see docs/results for the full-size numbers.",
    ]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    write_json(out / "metrics.json", metrics)
    print("\n".join(lines))
    print(f"\nreport: {out / 'report.md'}")
