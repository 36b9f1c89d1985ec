"""Does the held-out tip error follow how far a setting lies from the training settings?
(docs/results/precision/README.md)

    .venv/bin/python benchmarks/cable_coverage.py DATA [PRECISION_JSON ...] [--planning PLANNING_JSON ...]
        [--json FILE]

For each held-out setting of DATA: the distance to the nearest training setting and whether it lies in
the training settings' convex hull, in the normalised cable space (`softnerf.tasks.coverage`). For each
row of each JSON written by benchmarks/precision.py on DATA: the tip error's median and worst inside
and outside the hull, and its Spearman rank correlation with the nearest-setting distance. For each
JSON of benchmarks/planning.py: how many plans and how many of their true cable lengths lie inside the
hull, and the plans' tip error by where the true lengths lie. No training and no rendering: the tip
errors are the JSON's own.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from softnerf.data import load_dataset
from softnerf.eval.report import machine_info
from softnerf.tasks import cable_coverage
from softnerf.utils import write_json


def median_worst(tip: np.ndarray) -> list[float] | None:
    return [float(np.median(tip)), float(tip.max())] if len(tip) else None


def _cell(pair: list[float] | None) -> str:
    return "-" if pair is None else f"{pair[0]:.1f} / {pair[1]:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path)
    parser.add_argument("results", type=Path, nargs="*", help="JSON files of benchmarks/precision.py")
    parser.add_argument(
        "--planning", type=Path, nargs="*", default=[], help="JSON files of benchmarks/planning.py"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    dataset = load_dataset(args.data)
    train, test = dataset.configs("train"), dataset.configs("test")
    if not test:
        parser.error(f"{args.data}: the dataset has no test split")
    ids = sorted(test)
    train_cables = np.stack([train[i] for i in sorted(train)])
    cov = cable_coverage(train_cables, np.stack([test[i] for i in ids]), dataset.cable_length_range)
    out = {
        "benchmark": "cable_coverage",
        "machine": machine_info(),
        "data": str(args.data),
        "train_settings": len(train),
        "settings": {
            str(i): {"nearest": float(d), "inside_hull": bool(h)}
            for i, d, h in zip(ids, cov.nearest, cov.inside)
        },  # fmt: skip
        "rows": {},
    }
    inside = cov.inside
    span = f"{cov.nearest.min():.2f}-{cov.nearest.max():.2f}"
    print(f"{args.data}: {len(train)} training settings; {int(inside.sum())} of {len(ids)} held-out "
          f"settings inside their hull; nearest training setting at {span}")  # fmt: skip
    print("| results | row | tip median / worst in the hull (mm) | outside (mm) | Spearman, tip ~ nearest |")
    print("|---|---|---|---|---|")
    for path in args.results:
        results = json.loads(path.read_text())
        for name, row in results["rows"].items():
            per = row["per_config"]
            missing = [i for i in ids if str(i) not in per]
            if missing:
                raise SystemExit(f"{path}: rows.{name}.per_config has no configuration {missing[0]}")
            tip = np.array([per[str(i)]["tip_error_mm"] for i in ids], dtype=np.float64)
            record = {
                "inside": median_worst(tip[inside]),
                "outside": median_worst(tip[~inside]),
                "spearman_nearest": float(spearmanr(cov.nearest, tip)[0]),
                **{k: results.get(k) for k in ("commit", "iters", "seed")},
            }
            out["rows"][f"{path.name}:{name}"] = record
            cells = [_cell(record["inside"]), _cell(record["outside"]), f"{record['spearman_nearest']:.2f}"]
            print(f"| {path.name} | {name} | {' | '.join(cells)} |")
    for path in args.planning:
        plans = json.loads(path.read_text())["rows"]
        planned = cable_coverage(train_cables, np.array([p["planned_cables"] for p in plans]),
                                 dataset.cable_length_range)  # fmt: skip
        truth = cable_coverage(
            train_cables, np.array([p["true_cables"] for p in plans]), dataset.cable_length_range
        )
        tip = np.array([p["tip_error_mm"] for p in plans], dtype=np.float64)
        record = {
            "plans": len(plans),
            "plans_inside_hull": int(planned.inside.sum()),
            "truths_inside_hull": int(truth.inside.sum()),
            "tip_truth_inside": median_worst(tip[truth.inside]),
            "tip_truth_outside": median_worst(tip[~truth.inside]),
        }
        out.setdefault("planning", {})[path.name] = record
        n_plans, n_truths = record["plans_inside_hull"], record["truths_inside_hull"]
        split = f"{_cell(record['tip_truth_inside'])}, outside {_cell(record['tip_truth_outside'])}"
        print(f"{path.name}: {n_plans} of {len(plans)} plans and {n_truths} of their truths inside the "
              f"hull; plan tip error median / worst (mm) where the truth is inside {split}")  # fmt: skip
    if args.json is not None:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
