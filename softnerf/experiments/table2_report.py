"""`report.md` of a Table II / Fig. 4 reproduction, written from its `results.json`.

Table II side by side (our rows, the paper's for reference), our Chamfer-L1, F-scores and mask
metrics, the budget and the measured times, Fig. 4 and the shape pictures, the command, the machine
and the code version. Every number is read from `results.json` (whose metrics are those of each
row's `eval_test/metrics.json`), none typed in. The rows are those of `softnerf.experiments.reproduce.ROWS`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from softnerf.eval.report import format_value, markdown_table
from softnerf.utils import atomic_write_text

ROW_LABELS = {
    "trbst": "TRBST (baseline)",
    "softnerf_no_error_guide": "w/o error-guide",
    "softnerf": "SoftNeRF",
}
SHORT_LABELS = {"trbst": "TRBST"}  # in running text
ROW_COLORS = {"trbst": "tab:red", "softnerf_no_error_guide": "tab:orange", "softnerf": "tab:blue"}
ROW_NOTES = {
    "trbst": "TRBST runs here with two changes of ours, without which it learned nothing at this budget: "
    "softplus for relu in its density, and the BCE silhouette loss of Eq. 8 for its MSE (`TRBSTConfig`).",
}
PAPER_TABLE2 = {
    # Table II of the paper (simulation): Accuracy (cm), Completeness (cm), Completion ratio (%).
    "trbst": {"accuracy_cm": 0.314, "completeness_cm": 0.915, "completion_ratio_2cm": 90.112},
    "softnerf_no_error_guide": {
        "accuracy_cm": 0.232,
        "completeness_cm": 0.803,
        "completion_ratio_2cm": 93.732,
    },
    "softnerf": {"accuracy_cm": 0.241, "completeness_cm": 0.766, "completion_ratio_2cm": 95.375},
}
TABLE_COLUMNS = (
    # (metrics key, header, decimals)
    ("accuracy_cm", "Acc. (cm) ↓", 3),
    ("completeness_cm", "Comp. (cm) ↓", 3),
    ("completion_ratio_2cm", "Comp. ratio (%) ↑", 3),
    ("chamfer_l1_cm", "Chamfer-L1 (cm) ↓", 3),
    ("fscore_2mm", "F@2mm (%) ↑", 3),
    ("fscore_5mm", "F@5mm (%) ↑", 3),
    ("mask_mse", "mask MSE ↓", 5),
    ("mask_iou", "mask IoU (%) ↑", 3),
)
LOWER_IS_BETTER = {"accuracy_cm", "completeness_cm", "chamfer_l1_cm", "mask_mse"}


def label(row: str) -> str:
    return ROW_LABELS.get(row, row)


def table2_rows(results: Mapping[str, Any]) -> list[list[str]]:
    """Our rows (in the order of `results["methods"]`), then the paper's rows."""
    rows = []
    for method, record in results["methods"].items():
        metrics = record.get("metrics", {})
        rows.append([label(method), "ours"] + [format_value(metrics.get(k), d) for k, _, d in TABLE_COLUMNS])
    for method, paper in PAPER_TABLE2.items():
        rows.append([label(method), "paper"] + [format_value(paper.get(k), d) for k, _, d in TABLE_COLUMNS])
    return rows


def _seconds(s: float | None) -> str:
    if s is None:
        return "–"
    s = float(s)
    return f"{s:.0f} s ({s / 60:.1f} min)" if s >= 60 else f"{s:.1f} s"


def _timing_rows(results: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for method, r in results["methods"].items():
        iters = int(r.get("iterations", 0))
        train = r.get("train_seconds")
        per_iter = f"{1000 * float(train) / iters:.0f}" if train is not None and iters else "–"
        rows.append(
            [
                label(method),
                str(iters),
                _seconds(train),
                _seconds(r.get("step_seconds")),
                per_iter,
                _seconds(r.get("setup_seconds")),
                _seconds(r.get("curve_eval_seconds")),
                _seconds(r.get("final_eval_seconds")),
            ]
        )
    return rows


def _first_reaching(curve: list[Mapping[str, Any]], key: str, level: float) -> Mapping[str, Any] | None:
    for point in curve:
        v = point.get(key)
        if v is not None and math.isfinite(float(v)) and float(v) >= level:
            return point
    return None


def _better(key: str, a: float | None, b: float | None) -> str:
    """'better' / 'worse' / 'equal' of a against b for a metric; 'n/a' if either is not measured."""
    if a is None or b is None or math.isnan(float(a)) or math.isnan(float(b)):
        return "n/a"
    a, b = float(a), float(b)
    if a == b:
        return "equal"
    return "better" if (a < b) == (key in LOWER_IS_BETTER) else "worse"


def comparisons(results: Mapping[str, Any]) -> list[str]:
    """Plain statements of what the numbers say: SoftNeRF vs TRBST, the ablation, the paper's goal."""
    methods = results["methods"]
    out = []
    keys = ("accuracy_cm", "completeness_cm", "completion_ratio_2cm", "chamfer_l1_cm", "fscore_5mm")
    pairs = [
        ("softnerf", "trbst"),
        ("softnerf", "softnerf_no_error_guide"),
        ("softnerf_no_error_guide", "trbst"),
    ]
    for a, b in pairs:
        if a not in methods or b not in methods:
            continue
        ma, mb = methods[a].get("metrics", {}), methods[b].get("metrics", {})
        parts = []
        for key in keys:
            verdict = _better(key, ma.get(key), mb.get(key))
            name = next(h for k, h, _ in TABLE_COLUMNS if k == key).split(" (")[0]
            parts.append(f"{name} {format_value(ma.get(key))} vs {format_value(mb.get(key))} ({verdict})")
        out.append(f"- {label(a)} vs {label(b)}: " + "; ".join(parts) + ".")
    if "softnerf" in methods:
        ours = methods["softnerf"].get("metrics", {})
        goal = PAPER_TABLE2["softnerf"]
        parts = []
        for key in ("accuracy_cm", "completeness_cm", "completion_ratio_2cm"):
            v = ours.get(key)
            met = _better(key, v, goal[key]) in ("better", "equal")
            gap = (
                ""
                if v is None or not math.isfinite(float(v))
                else f", difference {float(v) - goal[key]:+.3f}"
            )
            name = next(h for k, h, _ in TABLE_COLUMNS if k == key).split(" (")[0]
            parts.append(f"{name} {format_value(v)} vs {goal[key]:.3f} ({'met' if met else 'not met'}{gap})")
        out.append("- Goal (SoftNeRF at least the paper's SoftNeRF numbers): " + "; ".join(parts) + ".")
    return out


def render_report(results: Mapping[str, Any]) -> str:
    """The Markdown text of report.md from a reproduction's results (see `reproduce`)."""
    budget = results["budget"]
    ds = results["dataset"]
    machine = results["machine"]
    figures = results.get("figures", {})
    lines = [
        "# Table II / Fig. 4 reproduction: shape prediction on unseen cable lengths",
        "",
        f"- Command: `{results['command']}`",
        f"- Started {results['started']}, finished {results['finished']}; total time "
        f"{_seconds(results['total_seconds'])} (training, evaluations and figures"
        + (", summed over resumed sessions" if results.get("resumed") else "")
        + ").",
        f"- Machine: {machine['cpu']}, {machine['cores']} cores, torch {machine['torch']} "
        f"({machine['torch_threads']} threads), device {machine['device']}"
        + (f" ({machine['gpu']})" if machine.get("gpu") else "")
        + (f", load average at the start {machine['load_average']}" if machine.get("load_average") else "")
        + f"; Python {machine['python']}, {machine['platform']}.",
        f"- Code: {machine.get('code_version') or 'unknown version'}.",
        f"- Dataset: `{ds['path']}`: {ds['train_configs']} training configurations "
        f"({ds['train_images']} images), {ds['test_configs']} test configurations, "
        f"{ds['views']} views of {ds['width']} x {ds['height']} px.",
        f"- Budget `{budget['name']}`: preset `{budget['preset']}`, {budget['iters']} iterations for every "
        f"method, the same dataset, seed {budget.get('seed', 0)}; schedule "
        + (
            "scaled from the preset's to these iterations"
            if budget.get("scaled_schedule")
            else "the preset's"
        )
        + "".join(f", {k} {v}" for k, v in budget.get("schedule", {}).items())
        + " (SoftNeRF and its ablation are the same run until coarse_iters: error-guided sampling starts "
        "there).",
        "",
        "## Table II (test split)",
        "",
        "Accuracy: mean distance from predicted-surface points to the nearest ground-truth point; "
        "Completeness: mean distance from ground-truth points to the nearest predicted point; "
        "Completion ratio: share of ground-truth points within 2 cm of the prediction "
        f"({budget['final_points']} surface samples per mesh, marching cubes at "
        f"{budget['final_resolution']}^3 in the scene box). Chamfer-L1 = (Acc + Comp) / 2; F-scores at "
        "2 and 5 mm (our trunk is 19.5 cm long, so 2 cm is lenient). Mask MSE and IoU: "
        + (
            "every view of the test configurations."
            if budget.get("final_views") is None
            else "not measured (budget views 0)."
            if budget["final_views"] == 0
            else f"{budget['final_views']} view(s) per test configuration."
        )
        + " The paper's rows are its Table II (its own simulated trunk, 100k iterations on a GPU), for "
        "reference only: a different robot and dataset.",
        "",
        markdown_table(["Method", "Source"] + [h for _, h, _ in TABLE_COLUMNS], table2_rows(results)),
        "",
        "Means over the test configurations; a configuration whose predicted mesh is empty counts 0 % in the "
        "ratios and is left out of the distance means (see the failed counts below).",
        "",
    ]
    failed = {m: r.get("failed_configs", []) for m, r in results["methods"].items()}
    if any(failed.values()):
        lines += [
            "Failed (empty) predictions: "
            + "; ".join(f"{label(m)}: {len(f)} of {ds['test_configs']}" for m, f in failed.items())
            + ".",
            "",
        ]
    for method, record in results["methods"].items():
        level = record.get("occupancy_level")
        if not level:
            continue
        curve = results.get("curve_calibration")
        lines += [
            f"{SHORT_LABELS.get(method, label(method))}'s shape is its occupancy level set at "
            f"{level['level']:.3g}, the level with the best inside-IoU ({level['iou']:.3f}) on "
            f"{len(level['configs'])} training configurations' meshes (`SelfModel.calibrate_surface`"
            + (
                f"; the Fig. 4 points calibrate it the same way on {curve['configs']} of them"
                if curve
                else ""
            )
            + "). "
            + ROW_NOTES.get(method, ""),
            "",
        ]
    lines += ["## What the numbers say", "", *comparisons(results), ""]
    lines += [
        "## Training budget and measured times",
        "",
        "Train wall-clock: from the first to the last iteration, curve evaluations excluded (error-map "
        "refreshes, logging and checkpoints included); step time: the optimiser steps alone "
        "(`Trainer.elapsed`). Setup: loading the images and initialising the model.",
        "",
        markdown_table(
            [
                "Method",
                "iterations",
                "train wall-clock",
                "step time",
                "ms / iter",
                "setup",
                "curve evals",
                "final eval",
            ],
            _timing_rows(results),
        ),  # fmt: skip
        "",
    ]
    curve_cfg = results.get("curve_configs", [])
    lines += [
        "## Fig. 4: convergence",
        "",
        f"Every {budget['eval_every']} iterations (and at iteration 0) the completion ratio, Accuracy and "
        f"Completeness were measured on {len(curve_cfg)} test configuration(s) {curve_cfg} at marching-cubes "
        f"resolution {budget['curve_resolution']}^3 with {budget['curve_points']} surface samples: cheaper "
        "than the final evaluation, so the curves' last points differ a little from Table II.",
        "",
    ]
    if figures.get("convergence"):
        lines += [f"![Fig. 4]({figures['convergence']})", ""]
    reach = []
    for method, r in results["methods"].items():
        for level in (50.0, 90.0, 95.0):
            p = _first_reaching(r.get("curve", []), "completion_ratio_2cm", level)
            reach.append((method, level, p))
    rows = []
    for method in results["methods"]:
        cells = [label(method)]
        for level in (50.0, 90.0, 95.0):
            p = next(q for m, lv, q in reach if m == method and lv == level)
            cells.append("never" if p is None else f"{int(p['iter'])} it / {float(p['seconds']):.0f} s")
        rows.append(cells)
    lines += [
        markdown_table(["Method", "ratio ≥ 50 %", "ratio ≥ 90 %", "ratio ≥ 95 %"], rows),
        "",
        "(first evaluation at which the curve configurations' mean completion ratio reached the level)",
        "",
    ]
    shapes = figures.get("shapes", {})
    if shapes:
        lines += [
            "## Predicted vs ground-truth shapes (Fig. 3)",
            "",
            f"Test configurations {results.get('figure_configs', [])}, rendered with the dataset's ray "
            "caster from one oblique view; right: the two silhouettes overlaid.",
            "",
        ]
        for method, path in shapes.items():
            lines += [f"### {label(method)}", "", f"![{label(method)}]({path})", ""]
    lines += [
        "## Files",
        "",
        "- `results.json`: everything above; `curves.csv` / `curves.json`: the Fig. 4 data.",
        *[
            f"- `{r['run']}`: the {label(m)} run (model.pt, log.csv, config.json); "
            f"metrics: `{r['metrics_file']}`."
            for m, r in results["methods"].items()
        ],
        "",
    ]
    return "\n".join(lines)


def write_report(results: Mapping[str, Any], out: Path) -> Path:
    """Write OUT/report.md (atomically) and return its path."""
    path = Path(out) / "report.md"
    atomic_write_text(path, render_report(results))
    return path


def print_summary(results: Mapping[str, Any]) -> None:
    """Print Table II (ours and the paper's rows) and the training times of a reproduction."""
    headers = ["method", "source"] + [h.split(" ↓")[0].split(" ↑")[0] for _, h, _ in TABLE_COLUMNS]
    rows = table2_rows(results)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    for method, rec in results["methods"].items():
        print(
            f"{method}: {rec['iterations']} iterations, train {rec['train_seconds']:.0f} s, "
            f"curve evals {rec['curve_eval_seconds']:.0f} s, final eval {rec['final_eval_seconds']:.0f} s"
        )


__all__ = [
    "PAPER_TABLE2",
    "ROW_COLORS",
    "ROW_LABELS",
    "TABLE_COLUMNS",
    "comparisons",
    "label",
    "print_summary",
    "render_report",
    "table2_rows",
    "write_report",
]
