"""Downstream tasks on a self-model, through the public `SelfModel` API only (the plug-in):

- `softnerf.tasks.planning`: 3D-aware motion planning (shape servoing): `plan(model, centerline)`.
- `softnerf.tasks.damage`: damage detection `detect(model, dataset)` and recovery
  `recover(model, dataset, out)`;
- `softnerf.tasks.coverage`: where cable settings lie against a model's training settings,
  `cable_coverage(train, queries, cable_length_range)`.

The experiments built on them (the damage scenario, the planning benchmark with its simulator check)
are in `softnerf.experiments`.
"""

from softnerf.tasks.coverage import Coverage, cable_coverage
from softnerf.tasks.damage import DetectionReport, RecoveryResult, detect, recover, store_reference
from softnerf.tasks.planning import PlanConfig, PlanResult, load_centerline, plan, plan_score

__all__ = [
    "Coverage",
    "DetectionReport",
    "PlanConfig",
    "PlanResult",
    "RecoveryResult",
    "cable_coverage",
    "detect",
    "load_centerline",
    "plan",
    "plan_score",
    "recover",
    "store_reference",
]
