"""The paper's data path over seeds: mean ± sample std of several `real_pipeline.py` runs.

Each run is one `--seed`: a new capture (cable settings, hand-held paths, blur, texture), a new COLMAP
import and new trainings, so the spread covers the whole path, held-out shape included. The runs must
agree on every other setting. Prints and writes to --out (JSON):
- the 3D table per method, alignment and group of actuations: mean ± std over the seeds, and the
  per-seed values;
- the import's checks per seed;
- the paired difference imported − true cameras on the same capture, with a paired t-test's p;
- where each held-out actuation lies against the training ones (nearest setting, inside their hull;
  `softnerf.tasks.cable_coverage`, read from the run's work folder).

    python benchmarks/real_pipeline_seeds.py data_path_3d_21_seed0.json data_path_3d_21_seed1.json \
        data_path_3d_21_seed2.json --out data_path_3d_21_seeds3.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from softnerf.eval.report import machine_info
from softnerf.experiments.table2_report import decode, format_stats, seed_stats
from softnerf.utils import json_ready, write_json

METRICS = (
    ("accuracy_cm", "Acc. cm", 3), ("completeness_cm", "Comp. cm", 3),
    ("completion_ratio_2cm", "ratio gt>p %", 1), ("completion_ratio_2cm_pred_to_gt", "ratio p>gt %", 1),
    ("chamfer_l1_cm", "Chamfer cm", 3), ("fscore_1mm", "F@1mm %", 1), ("fscore_2mm", "F@2mm %", 1),
    ("fscore_5mm", "F@5mm %", 1), ("tip_error_mm", "tip mm", 1), ("tip_along_mm", "tip along mm", 1),
)  # fmt: skip
MASKS = (("mask_mse_vs_exact", "mask MSE", 4), ("mask_iou_vs_exact", "mask IoU %", 1))
IMPORT = (
    ("frames_registered", "registered"), ("rotation_error_deg.max", "rot. max deg"),
    ("position_error_mm.max", "pos. max mm"), ("mask_iou.mean", "mask IoU"),
    ("similarity_scale", "true m / unit"), ("reprojection_error_px", "reproj. px"),
)  # fmt: skip
PER_RUN = {"seed", "work", "out", "pictures", "reuse", "threads"}  # may differ between the runs


def _load(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"{path}: cannot read a real_pipeline.py result: {exc}") from None
    for key in ("settings", "import", "held_out", "truth_3d"):
        if key not in doc:
            raise SystemExit(f"{path}: {key}: missing (not a real_pipeline.py result?)")
    return doc


def _check_same(docs: dict[Path, dict[str, Any]]) -> list[int]:
    """The runs' seeds; exits naming the file and setting where two runs differ or a seed repeats."""
    (first_path, first), *rest = docs.items()
    base = {k: v for k, v in first["settings"].items() if k not in PER_RUN}
    for path, doc in rest:
        other = {k: v for k, v in doc["settings"].items() if k not in PER_RUN}
        for key in sorted(set(base) | set(other)):
            if base.get(key) != other.get(key):
                raise SystemExit(
                    f"{path}: settings.{key}: {other.get(key)!r}, but {first_path} has {base.get(key)!r}"
                )
    seeds = [int(doc["settings"]["seed"]) for doc in docs.values()]
    for path, doc in docs.items():
        if seeds.count(int(doc["settings"]["seed"])) > 1:
            raise SystemExit(f"{path}: settings.seed: {doc['settings']['seed']} appears in two runs")
    return seeds


def _dig(doc: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        doc = doc.get(part, {}) if isinstance(doc, dict) else {}
    return doc if not isinstance(doc, dict) else None


def _coverage(doc: dict[str, Any]) -> dict[str, Any] | None:
    """Where the held-out actuations lie against the training ones (`softnerf.tasks.cable_coverage`),
    read from the run's imported dataset; None when its work folder is gone."""
    from softnerf.data import load_dataset
    from softnerf.tasks import cable_coverage

    data = Path(doc["settings"]["work"]) / "imported"
    if not (data / "transforms.json").is_file():
        return None
    ds = load_dataset(data)
    train, test = ds.configs("train"), ds.configs("test")
    ids = sorted(test)
    cov = cable_coverage(
        np.stack([train[i] for i in sorted(train)]), np.stack([test[i] for i in ids]), ds.cable_length_range
    )
    return {
        ds.config_info(i)["name"]: {"nearest": float(d), "inside_hull": bool(h)}
        for i, d, h in zip(ids, cov.nearest, cov.inside)
    }


def _paired_p(a: list[float], b: list[float]) -> float | None:
    """Two-sided p of the paired t-test of a against b (None below 2 pairs, with an inf or no spread)."""
    diff = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if diff.size < 2 or not np.isfinite(diff).all() or diff.std() == 0:
        return None
    return float(stats.ttest_1samp(diff, 0.0).pvalue)


def _stats(values: list[float]) -> dict[str, Any]:
    return {"values": values, **seed_stats(values).to_dict()}


def _cell(row: dict[str, Any], key: str, decimals: int) -> str:
    return format_stats(seed_stats(row[key]["values"]), decimals)


def summarize(docs: dict[Path, dict[str, Any]]) -> dict[str, Any]:
    seeds = _check_same(docs)
    runs = list(docs.values())
    out: dict[str, Any] = {"benchmark": "real_pipeline_seeds", "machine": machine_info(), "seeds": seeds}
    out |= {"files": [str(p) for p in docs], "settings": runs[0]["settings"]}
    out["held_out_configs"] = {str(s): d["truth_3d"]["configs"]["held_out"] for s, d in zip(seeds, runs)}
    out["held_out_coverage"] = {str(s): _coverage(d) for s, d in zip(seeds, runs)}
    out["import"] = {}
    for s, d in zip(seeds, runs):
        imp = dict(d["import"])
        share = imp.get("position_error_share_of_scene", {})
        imp["position_error_mm"] = {k: 1000 * v * imp["scene_size_m"] for k, v in share.items()}
        out["import"][str(s)] = {label: _dig(imp, key) for key, label in IMPORT}
    table: dict[str, Any] = {}
    for method in runs[0]["truth_3d"]["results"]:
        for alignment, groups in runs[0]["truth_3d"]["results"][method].items():
            if alignment == "mesh_seconds":
                continue
            for group in groups:
                per_seed = [d["truth_3d"]["results"][method][alignment][group]["mean"] for d in runs]
                table[f"{method} / {alignment} / {group}"] = {
                    key: _stats([decode(key, p.get(key)) for p in per_seed]) for key, _, _ in METRICS
                }
    out["truth_3d"] = table
    out["fig8_masks"] = {
        method: {key: _stats([d["held_out"][method][key] for d in runs]) for key, _, _ in MASKS}
        for method in runs[0]["held_out"]
    }
    # Imported against true cameras on the same capture and seed: the import's cost, paired.
    if "softnerf" in runs[0]["truth_3d"]["results"] and "softnerf_true" in runs[0]["truth_3d"]["results"]:
        paired: dict[str, Any] = {}
        for group in runs[0]["truth_3d"]["results"]["softnerf"]["similarity"]:
            imported, true = (
                table[f"softnerf / similarity / {group}"],
                table[f"softnerf_true / truth / {group}"],
            )
            diffs = {}
            for key, _, _ in METRICS:
                a, b = imported[key]["values"], true[key]["values"]
                diffs[key] = _stats([x - y for x, y in zip(a, b)]) | {"p": _paired_p(a, b)}
            paired[group] = diffs
        out["imported_minus_true"] = paired
    return out


def print_summary(summary: dict[str, Any]) -> None:
    seeds = summary["seeds"]
    print(f"seeds {seeds}; held-out actuations per seed: {summary['held_out_configs']}")
    for s, cov in summary["held_out_coverage"].items():
        side = lambda c: "inside" if c["inside_hull"] else "outside"  # noqa: E731
        where = "work folder gone" if cov is None else ", ".join(
            f"{name} {side(c)} the training hull, nearest {c['nearest']:.2f}" for name, c in cov.items()
        )  # fmt: skip
        print(f"  seed {s}: {where}")
    print("\nimport, per seed:")
    for s, row in summary["import"].items():
        print(
            f"  seed {s}: "
            + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items())
        )
    head = f"{'method / alignment / group':<36}" + "".join(f" {h:>16}" for _, h, _ in METRICS)
    print("\n3D, mean ± std over the seeds (per-seed values below):\n" + head)
    for name, row in summary["truth_3d"].items():
        print(f"{name:<36}" + "".join(f" {_cell(row, k, d):>16}" for k, _, d in METRICS))
        for i, s in enumerate(seeds):
            print(
                f"{'  seed ' + str(s):<36}"
                + "".join(f" {row[k]['values'][i]:>16.{d}f}" for k, _, d in METRICS)
            )
    if "imported_minus_true" in summary:
        print("\nimported − true cameras (same capture and seed), mean ± std:")
        for group, row in summary["imported_minus_true"].items():
            print(f"{group:<36}" + "".join(f" {_cell(row, k, d):>16}" for k, _, d in METRICS))
            ps = ["-" if row[k]["p"] is None else f"{row[k]['p']:.3f}" for k, _, _ in METRICS]
            print(f"{'  paired t-test p':<36}" + "".join(f" {p:>16}" for p in ps))
    print("\nFig. 8 on the held-out actuation (against the exact masks):")
    for method, row in summary["fig8_masks"].items():
        print(f"  {method:<16}" + "".join(f" {h} {_cell(row, k, d)}" for k, h, d in MASKS))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="real_pipeline.py JSON, one per --seed")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    if len(args.runs) < 2:
        raise SystemExit("runs: give two or more real_pipeline.py results (one per --seed)")
    summary = summarize({p: _load(p) for p in args.runs})
    print_summary(summary)
    write_json(args.out, json_ready(summary))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
