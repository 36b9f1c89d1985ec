"""Table II / Fig. 4 reproduction: TRBST vs SoftNeRF w/o error-guide vs SoftNeRF on one dataset.

A thin script over `softnerf.eval.reproduce.reproduce` (the same as `softnerf bench reproduce`): trains
the three methods with the same budget, evaluates them on the test split, prints Table II (ours and
the paper's rows) and writes OUT/report.md, OUT/results.json (the JSON of this benchmark), curves and
figures.

    .venv/bin/python benchmarks/reproduce_table2.py --data data/default --out runs/table2 --budget cpu
"""

from __future__ import annotations

import argparse
from pathlib import Path

from softnerf.eval.commands import print_summary
from softnerf.eval.reproduce import BUDGETS, METHODS, reproduce


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="simulated dataset folder (with a test split)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/reproduce_table2"), help="output folder")
    ap.add_argument("--budget", choices=sorted(BUDGETS), default="cpu")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--iters", type=int, default=None, help="iterations per method (default: the budget's)")
    ap.add_argument("--eval-every", type=int, default=None, help="iterations between Fig. 4 evaluations")
    ap.add_argument("--eval-configs", type=int, default=None, help="test configurations of the curves")
    ap.add_argument("--resolution", type=int, default=None, help="marching cubes of the final evaluation")
    ap.add_argument("--views", type=int, default=None, help="views per test configuration (mask metrics)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (0 = all cores)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--resume", action="store_true", help="reuse the finished methods in --out")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    results = reproduce(
        args.data,
        args.out,
        budget=args.budget,
        methods=args.methods,
        iters=args.iters,
        eval_every=args.eval_every,
        eval_configs=args.eval_configs,
        resolution=args.resolution,
        views=-1 if args.views is None else args.views,
        threads=args.threads,
        device=args.device,
        resume=args.resume,
        progress=not args.no_progress,
    )
    print_summary(results)
    print(
        f"wrote {args.out / 'report.md'} and {args.out / 'results.json'} ({results['total_seconds']:.0f} s)"
    )


if __name__ == "__main__":
    main()
