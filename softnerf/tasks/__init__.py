"""Downstream tasks on a self-model, through the public `SelfModel` API only (the plug-in):

- `softnerf.tasks.planning`: 3D-aware motion planning (shape servoing): `plan(model, centerline)`.
- `softnerf.tasks.damage`: damage detection `detect(model, dataset)` and recovery
  `recover(model, dataset, out)`, and the paper's simulated experiment `run_scenario`.
"""

from softnerf.tasks.damage import DetectionReport, RecoveryResult, detect, recover, run_scenario
from softnerf.tasks.planning import PlanConfig, PlanResult, load_centerline, plan, plan_and_check

__all__ = [
    "DetectionReport",
    "PlanConfig",
    "PlanResult",
    "RecoveryResult",
    "detect",
    "load_centerline",
    "plan",
    "plan_and_check",
    "recover",
    "run_scenario",
]
