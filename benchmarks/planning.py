"""3D-aware motion planning on a trained self-model, measured by the simulator.

For each test configuration of a simulated dataset, the target is the simulator's centreline of that
configuration; the planner sees only the centreline (`softnerf.tasks.planning.plan`, sampling + gradient
refinement); the planned cable lengths are simulated and the achieved centreline compared with the
target (`softnerf.experiments.planning_benchmark.run_benchmark`). Reports the median and worst tip
error, the mean centreline error and the seconds per plan; the goal (issue 5): median tip error < 5 mm
and < 10 s per plan on this CPU.

    .venv/bin/python benchmarks/planning.py --data data/default --run runs/fast [--configs 21]
    (also --out benchmarks/planning.json, --threads 1, and the planner's --samples 1000 etc.)

Writes the JSON at --out, a markdown summary next to it (.md) and Fig. 6-like pictures of the best
and the worst plan (.best.png, .worst.png). The planner's options are `PlanConfig`'s.
"""

from __future__ import annotations

import tyro

from softnerf.experiments.planning_benchmark import run_benchmark


def main() -> None:
    try:
        tyro.cli(run_benchmark, description=__doc__)
    except ValueError as exc:
        raise SystemExit(f"planning benchmark: {exc}") from exc


if __name__ == "__main__":
    main()
