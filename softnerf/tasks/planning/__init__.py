"""3D-aware motion planning (shape servoing) on a self-model (Sec. III-D of the paper): `targets` (the
target centreline), `score` (`plan_score`), `search` (`plan`: sampling, then a gradient refinement)."""

from softnerf.tasks.planning.score import beyond_tip_points, plan_score
from softnerf.tasks.planning.search import (
    INSIDE_TOLERANCE,
    PlanConfig,
    PlanResult,
    SDFModel,
    config_score,
    plan,
    query_points,
    refine,
)
from softnerf.tasks.planning.targets import (
    MESH_SUFFIXES,
    centerline_errors,
    centerline_from_mesh,
    check_centerline,
    load_centerline,
    polyline_distances,
    resample_centerline,
)

__all__ = [
    "INSIDE_TOLERANCE",
    "MESH_SUFFIXES",
    "PlanConfig",
    "PlanResult",
    "SDFModel",
    "beyond_tip_points",
    "centerline_errors",
    "centerline_from_mesh",
    "check_centerline",
    "config_score",
    "load_centerline",
    "plan",
    "plan_score",
    "polyline_distances",
    "query_points",
    "refine",
    "resample_centerline",
]
