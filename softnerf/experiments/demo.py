"""`softnerf demo`: the quick-start job. A small simulated dataset, a short training, a report.

The report (OUT/report.md) shows the held-out configurations' predicted shapes against the true ones
(OUT/shapes_side.png, from the side, and OUT/shapes_top.png, from above) and their metrics, one row per
configuration sorted by tip error (definitions: docs/results/metrics.md). A few hundred iterations on a
laptop follow the cables only in part, so the report also scores the shipped, fully trained model
(models/trunk_fast, the same simulated trunk) on the same held-out settings, side by side and named as
such (OUT/shipped_shapes_*.png). The demo's settings are drawn with their own seed, so none of them is
one the shipped model was trained on.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from softnerf.config import preset, scale_schedule
from softnerf.data import load_dataset, simulate_dataset
from softnerf.eval.evaluate import evaluate, markdown_table, tip_summary
from softnerf.eval.plots import shape_figures
from softnerf.model import SelfModel
from softnerf.train.trainer import train_run
from softnerf.utils import atomic_write_text, write_json


def report_lines(metrics: dict[str, Any], figures: list[str]) -> list[str]:
    """The metrics part of the report: the shape figures, the per-configuration table, the tip summary
    and what the columns mean."""
    lines = [f"![predicted vs true shapes]({name})" for name in figures]
    lines += [
        "",
        "Per held-out configuration, worst tip first (then mean, median and worst over them):",
        "",
        markdown_table(metrics["per_config"], metrics),
        "",
        tip_summary(metrics) + ".",
        "",
        "tip: distance from the predicted to the true tip (the end of the body's backbone, found from each",
        "mesh alone); along: its signed part along the true tip's direction (negative: too short);",
        "base / mid / last20%: mean distance from the true surface to the prediction over the first 40 %,",
        "the next 40 % and the last 20 % of the body; F@t: F-score at t; p95: 95th-percentile distance,",
        "prediction to truth (p>g) and truth to prediction (g>p); acc / comp: Accuracy / Completeness;",
        "2cm g>p: the paper's completion ratio (true points within 2 cm of the prediction), 2cm p>g the",
        "other way. Definitions: docs/results/metrics.md.",
    ]
    return lines


SHIPPED = Path(__file__).resolve().parents[2] / "models" / "trunk_fast"
DEMO_SEED = 1  # not the `fast` dataset's seed 0, whose Halton pool the shipped model was trained on


def _shipped_lines(shipped: Path | None, dataset: Any, out: Path, device: str) -> list[str]:
    """The report's section on the shipped model scored on the demo's held-out settings (its figures as
    OUT/shipped_shapes_*.png), or one line saying why it is not there."""
    if shipped is None:
        return []
    if not (Path(shipped) / "model.pt").is_file():
        return [f"(No shipped model at {shipped}: nothing to compare with.)", ""]
    robot = Path(shipped) / "robot.json"
    if dataset.robot is None or not robot.is_file() or json.loads(robot.read_text()) != dataset.robot:
        return [f"(The shipped model {shipped} is of another robot than this dataset: not compared.)", ""]
    model = SelfModel.load(shipped, device=device)
    metrics = evaluate(model, dataset, split="test", resolution=128, out=out / "eval_shipped", views=4)
    figures = shape_figures(dataset, out / "eval_shipped", metrics["per_config"], out, prefix="shipped_")
    iters = model.meta.get("iterations")
    return [
        "## The shipped model on the same held-out settings",
        "",
        f"`{shipped}`: the `{model.config.preset}` preset trained for {iters} iterations on the full "
        "simulated dataset (its card: MODEL_CARD.md). The demo draws its settings with another seed, so "
        "none of those below was in its training data.",
        "",
        *report_lines(metrics, figures),
        "",
    ]


def demo(
    out: Path = Path("out/demo"),
    configs: int = 24,
    views: int = 24,
    resolution: int = 128,
    test_configs: int = 4,
    iters: int = 600,
    device: str = "auto",
    overwrite: bool = False,
    shipped: Path | None = SHIPPED,
) -> None:
    """Simulate a small trunk dataset, train SoftNeRF (fast preset, few iterations), evaluate it on the
    held-out configurations and write OUT/report.md with pictures of predicted against true shapes.

    Args:
        out: output folder (OUT/data, OUT/run, OUT/eval, OUT/report.md, OUT/shapes*.png).
        configs: simulated cable configurations.
        views: camera views per configuration.
        resolution: image size in pixels.
        test_configs: configurations held out for evaluation.
        iters: training iterations.
        device: auto, cpu or cuda.
        overwrite: replace an existing OUT.
        shipped: a trained model of the same robot to score on the same held-out settings beside the
            short training (default: models/trunk_fast; skipped, saying why, where it is missing or of
            another robot).
    """
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out}: exists and is not empty; pass --overwrite or another --out")
        shutil.rmtree(out)
    t0 = time.perf_counter()
    data = simulate_dataset(
        out / "data", preset="fast", configs=configs, views=views, resolution=resolution,
        test_configs=test_configs, seed=DEMO_SEED,
    )  # fmt: skip
    t_sim = time.perf_counter() - t0
    cfg = scale_schedule(preset("fast"), iters)
    model = train_run(data, out / "run", cfg, device=device)
    t_train = time.perf_counter() - t0 - t_sim
    dataset = load_dataset(data)
    metrics = evaluate(model, dataset, split="test", resolution=128, out=out / "eval", views=4)
    figures = shape_figures(dataset, out / "eval", metrics["per_config"], out)
    t_eval = time.perf_counter() - t0 - t_sim - t_train
    beside = _shipped_lines(shipped, dataset, out, device)
    lines = [
        "# SoftNeRF demo report",
        "",
        f"Dataset: {configs} configurations x {views} views at {resolution} px ({test_configs} held out), "
        f"simulated in {t_sim:.0f} s: `{data}` (contact sheet: `data/preview.png`).",
        f"Training: SoftNeRF, `fast` preset, {iters} iterations in {t_train:.0f} s on {model.device}.",
        f"Evaluation on the held-out configurations (meshes at 128^3, 4 views each) in {t_eval:.0f} s.",
        "",
        *report_lines(metrics, figures),
        "",
        *beside,
        "A demo-sized run: see docs/results for the full-size numbers.",
    ]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    write_json(out / "metrics.json", metrics)
    print("\n".join(lines))
    print(f"\nreport: {out / 'report.md'}")
