"""The Table II / Fig. 4 reproduction: the rows of Table II trained on one dataset with one budget.

    from softnerf.experiments.reproduce import reproduce
    results = reproduce("data/default", "runs/table2", budget="fast", seeds=3)

Every row (`ROWS`: a named change of the budget's config) trains for the same iterations from the same
preset, once per seed: seeds `seed`, `seed` + 1, .., `seed` + `seeds` - 1 (`cfg.train.seed`, which seeds
the model's initialisation, torch's global generator and the trainer's ray-sampling generator). The runs
are made seed by seed (every row with the first seed, then every row with the next), so an interrupted
reproduction resumed with `resume` has whole seeds done. The table is the mean ± sample std over the
seeds; SoftNeRF is compared with every other row by Welch's t-test per metric (`table2_report`). A
trainer callback (`CurveRecorder`) measures the 3D metrics on a few test
configurations every `eval_every` iterations and at iteration 0, cheaply (coarse marching cubes, fewer
surface samples): the Fig. 4 curves, against iterations and against training wall-clock without the
callback's own time. It only reads the model and draws no random numbers, so the training is the same
with or without it. After training, `evaluate` measures the whole test split (Table II).

Output folder::

    OUT/report.md                 Table II (mean ± std over the seeds, the per-seed values, the tests),
                                  Fig. 4, shapes, command, commit, machine, times
    OUT/results.json              everything report.md is made of (format softnerf-reproduce/2, below)
    OUT/curves.csv                the Fig. 4 data: one line per row, seed and evaluation point
    OUT/curves.json               {row: [mean points]}: the Fig. 4 curves (see `mean_curve`)
    OUT/fig4_convergence.png      Fig. 4: the mean over the seeds with a min-max band
    OUT/shapes_<row>.png          predicted vs ground truth for two test configurations (first seed)
    OUT/runs/<row>/               with one seed (the default): the training run folder (config.json,
                                  log.csv, model.pt, ...) + reproduce.json (times, curve, metrics)
                                  + eval_test/metrics.json; the layout of softnerf-reproduce/1
    OUT/runs/<row>/seed<k>/       with `seeds` >= 2: the same, one folder per seed k

Seeds in parallel (one process or machine per seed): run seed k alone (`--seed k --out OUT_k`), move
OUT_k/runs/<row> to OUT/runs/<row>/seed<k>, then `--seeds N --resume` into OUT with the same options: it
checks each run's config and dataset, trains nothing, and writes the report over all seeds. A seed's
run is the same alone as within `--seeds N` (`train.seed` is its only seed).

results.json: {"format", "command", "machine" (with "code": the commit and whether the tree had
uncommitted changes), "dataset", "budget" (with "seeds": the list), "methods": {row: {"method", "label",
"seeds": [k, ..], "runs": {"k": the run's record (reproduce.json, + "seed", "run", "metrics_file",
"table")}, "table": {key: [value per seed]}, "summary": {key: {"n", "mean", "std", "min", "max",
"inf"}}, "curve": the mean curve}}, "significance": {"<row a> vs <row b>": {key: {"verdict", "reason",
"difference", "t", "df", "p"}}}, "figures", ...}. The table keys are `table2_report.TABLE_KEYS`; a null
per-seed value of a 3D metric is inf (an empty mesh), of a mask metric "not measured" (metrics.json's
convention). A folder written as softnerf-reproduce/1 (one seed, before --seeds) is read by
`report_from_folder` as one seed.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import io
import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import trimesh
import tyro

from softnerf.config import SCALED_SCHEDULE, Config, PresetName, TRBSTConfig, scale_schedule
from softnerf.config import preset as make_preset
from softnerf.data import load_dataset
from softnerf.data.labelled import LabelledPoints, configs_with_meshes, labelled_points
from softnerf.eval.body import fit_body
from softnerf.eval.evaluate import evaluate
from softnerf.eval.metrics import (
    DEFAULT_POINTS,
    MESH_KEYS,
    failed_mesh_metrics,
    mean_metrics,
    point_metrics,
    sample_surface,
)
from softnerf.eval.plots import figure_camera, plot_shapes
from softnerf.eval.report import SOURCE_ROOT, command_line, git_state, machine_info
from softnerf.experiments.table2_report import (
    ROW_COLORS,
    TABLE_KEYS,
    label,
    pair_comparisons,
    plot_fig4,
    reference_row,
    row_values,
    seed_stats,
    table_values,
    write_report,
)
from softnerf.model.methods.trbst import FAITHFUL_TRAIN
from softnerf.render.mesh import padded_bounds
from softnerf.train.trainer import Trainer, finish_run
from softnerf.utils import atomic_write_text, json_ready, pick_evenly, resolve_device, write_json

log = logging.getLogger(__name__)

FORMAT = "softnerf-reproduce/2"
FORMAT_V1 = "softnerf-reproduce/1"  # one seed, results["methods"][row] the run's record
CURVE_KEYS = (*MESH_KEYS, "tip_error_mm")  # the metrics of every Fig. 4 point
CURVE_FIELDS = ["method", "seed", "iter", "seconds", "step_seconds", *CURVE_KEYS, "failed"]
# the cheaper surface calibration of every Fig. 4 point (a method that calibrates its level)
CURVE_CONFIGS = 2
CURVE_POINTS = 10_000


def _with(changes: dict[str, Any]) -> Callable[[Config], Config]:
    """A row: a copy of the base config with `changes` ({"method": .., "section.field": ..})."""

    def make(base: Config) -> Config:
        cfg = copy.deepcopy(base)
        for key, value in changes.items():
            *sections, name = key.split(".")
            target = cfg
            for section in sections:
                target = getattr(target, section)
            if not hasattr(target, name):
                raise ValueError(f"ROWS: the config has no field {key!r}")
            setattr(target, name, value)
        return cfg

    return make


# The rows of Table II in the paper's order: name -> its config from the budget's (scaled) preset.
def _trbst_faithful(base: Config) -> Config:
    """TRBST as its released code does it (`TRBSTConfig.faithful`, `FAITHFUL_TRAIN`) at the budget's
    network size; its surface level comes from the training masks (`finish_run`), and its Fig. 4 points
    use the released level (0.1)."""
    sizes = {k: getattr(base.trbst, k) for k in ("pos_frequencies", "cmd_frequencies", "branch_width")}
    cfg = _with({"method": "trbst", **FAITHFUL_TRAIN})(base)
    cfg.trbst = TRBSTConfig.faithful(**sizes)
    return cfg


ROWS: dict[str, Callable[[Config], Config]] = {
    "trbst_faithful": _trbst_faithful,
    "trbst": _with({"method": "trbst", "train.error_guide": False}),  # ours: two changes (ROW_NOTES)
    "softnerf_no_error_guide": _with({"method": "softnerf", "train.error_guide": False}),  # the ablation
    "softnerf": _with({"method": "softnerf", "train.error_guide": True}),
}
METHODS: tuple[str, ...] = tuple(ROWS)
RowName = Literal[METHODS]  # type: ignore[valid-type]


@dataclass(frozen=True)
class Budget:
    """How much training and evaluation a reproduction gets (`BUDGETS`, one per preset).

    Attributes:
        name: the budget of `BUDGETS` it starts from (tiny, fast or paper).
        preset: the model and training preset (`softnerf.config`).
        iters: iterations per row; None: the preset's times `iters_fraction`. The schedule is scaled.
        iters_fraction: see `iters`.
        eval_every: iterations between the Fig. 4 evaluations; None: iters / `eval_points`, rounded to
            a multiple of the preset's log_every.
        eval_points: see `eval_every`.
        eval_configs: test configurations of the Fig. 4 evaluations.
        curve_resolution: marching-cubes grid points per axis of the Fig. 4 evaluations.
        curve_points: surface samples per mesh of the Fig. 4 evaluations.
        final_resolution: marching-cubes grid points per axis of the final evaluation (Table II).
        final_views: views per test configuration rendered for the mask metrics (None: all, 0: none).
        final_points: surface samples per mesh of the final evaluation.
        threads: torch CPU threads (0: all cores).
        figure_width: pixels per panel of the shape pictures.
        trbst_rays: rays per step of the faithful TRBST row; None: the preset's `rays_per_image`. The
            released code renders every pixel of one image per step, which a CPU cannot afford at
            200 px (40k rays); under the presets' few rays per step, mostly background, its relu field
            dies (docs/results/table2).
        trbst_patience: validations without improvement before the faithful TRBST row's rate is cut
            tenfold; None: the released 20.
        trbst_validate_every: steps between that row's validations; None: the released 1000. The
            released schedule (20 x 1000 steps) is sized for its runs of 10^5 steps and never fires in
            a few thousand.
    """

    name: Annotated[PresetName, tyro.conf.arg(name="budget")]
    preset: PresetName
    iters: int | None = None
    iters_fraction: float = 1.0
    eval_every: int | None = None
    eval_points: int = 10
    eval_configs: int = 3
    curve_resolution: int = 128
    curve_points: int = 20_000
    final_resolution: int = 256
    final_views: int | None = 1
    final_points: int = DEFAULT_POINTS
    threads: int = 0
    figure_width: int = 320
    trbst_rays: int | None = None
    trbst_patience: int | None = None
    trbst_validate_every: int | None = None

    def __post_init__(self) -> None:
        minimum = {
            "iters": 1,
            "eval_every": 1,
            "eval_points": 1,
            "eval_configs": 1,
            "curve_resolution": 8,
            "curve_points": 1,
            "final_resolution": 8,
            "final_views": 0,
            "final_points": 1,
            "threads": 0,
            "figure_width": 1,
            "trbst_rays": 1,
            "trbst_patience": 0,
            "trbst_validate_every": 1,
        }
        for name, low in minimum.items():
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int) and value >= low):
                raise ValueError(f"budget.{name}: expected an integer >= {low}, got {value!r}")
        if not self.iters_fraction > 0:
            raise ValueError(f"budget.iters_fraction: expected a number > 0, got {self.iters_fraction!r}")


BUDGETS: dict[str, Budget] = {
    "tiny": Budget(
        name="tiny", preset="tiny", iters=30, eval_every=10, eval_configs=2, curve_resolution=32,
        curve_points=2000, final_resolution=40, final_views=1, final_points=5000, threads=1, figure_width=96,
    ),
    # the preset at a third of its iterations: all three rows in the time the preset trains one
    "fast": Budget(
        name="fast", preset="fast", iters_fraction=1 / 3, eval_points=10, eval_configs=3,
        curve_resolution=128, curve_points=20_000, final_resolution=256, final_views=0,
        final_points=DEFAULT_POINTS,
    ),
    "paper": Budget(
        name="paper", preset="paper", iters_fraction=1.0, eval_points=20, eval_configs=4,
        curve_resolution=128, curve_points=50_000, final_resolution=256, final_views=5, final_points=200_000,
    ),
}  # fmt: skip


# ---------------------------------------------------------------- configs
def row_config(row: str, base: Config, budget: Budget | None = None) -> Config:
    """The config of one row of Table II from the budget's (scaled) preset; the budget's `trbst_rays`,
    `trbst_patience` and `trbst_validate_every` set the faithful TRBST row's rays per step and plateau
    schedule."""
    if row not in ROWS:
        raise ValueError(f"methods: unknown row {row!r}; choose from {', '.join(ROWS)}")
    cfg = ROWS[row](base)
    if row != "trbst_faithful" or budget is None:
        return cfg
    changes: dict[str, Any] = {}
    if budget.trbst_rays is not None:
        # the row has no error-guided rays (FAITHFUL_TRAIN), so their count only has to fit
        changes.update(
            rays_per_image=budget.trbst_rays, n_error_rays=min(cfg.train.n_error_rays, budget.trbst_rays)
        )
    if budget.trbst_patience is not None:
        changes["plateau_patience"] = budget.trbst_patience
    if budget.trbst_validate_every is not None:
        changes["validate_every"] = budget.trbst_validate_every
    cfg.train = dataclasses.replace(cfg.train, **changes)
    return cfg


@dataclass(frozen=True)
class Plan:
    """A budget resolved against its preset: the base config, iterations and evaluation period."""

    budget: Budget
    base: Config
    iters: int
    eval_every: int
    seed: int

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self.budget)
        d.update(
            iters=self.iters,
            eval_every=self.eval_every,
            seed=self.seed,
            scaled_schedule=self.iters != make_preset(self.budget.preset).train.iters,
            schedule={k: getattr(self.base.train, k) for k in SCALED_SCHEDULE},
        )
        return d


def get_budget(budget: str | Budget) -> Budget:
    if isinstance(budget, Budget):
        return budget
    if budget not in BUDGETS:
        raise ValueError(f"budget: unknown budget {budget!r}; choose from {', '.join(BUDGETS)}")
    return BUDGETS[budget]


def make_plan(budget: str | Budget, seed: int = 0) -> Plan:
    """Resolve a budget (name or `Budget`) into iterations, evaluation period and the base config."""
    b = get_budget(budget)
    preset_cfg = make_preset(b.preset)
    n = b.iters if b.iters is not None else max(1, round(preset_cfg.train.iters * b.iters_fraction))
    base = scale_schedule(preset_cfg, n)
    base.train.seed = seed
    base.train.threads = b.threads
    k = b.eval_every
    if k is None:
        step = base.train.log_every
        k = max(step, round(n / b.eval_points / step) * step)
    # The trainer calls back every log_every iterations: make the evaluations fall on those calls.
    base.train.log_every = math.gcd(base.train.log_every, k)
    return Plan(b, base, n, k, seed)


# ---------------------------------------------------------------- the curves (Fig. 4)
def _load_mesh(path: Path) -> trimesh.Trimesh:
    mesh = trimesh.load(path, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: the ground-truth mesh has no faces")
    return mesh


class CurveRecorder:
    """The Trainer callback that measures the Fig. 4 curves.

    Every `every` iterations (and at the last one) it extracts the model's mesh for each curve
    configuration and measures it against the ground truth (sampled once, seed 1; the prediction with
    seed 0, as `mesh_metrics`). A method that calibrates its surface level is calibrated first, on
    labelled points of the training meshes drawn once. `seconds` is the training wall-clock since
    `start()` minus the time spent in this callback; `step_seconds` the trainer's own step time.
    """

    def __init__(
        self,
        dataset: Any,
        configs: Sequence[int],
        resolution: int,
        n_points: int,
        every: int,
        total: int,
    ):
        self.configs = [int(c) for c in configs]
        self.dataset = dataset
        self.calibration_points: LabelledPoints | None = None
        self.lengths = dataset.configs("test")
        self.resolution = resolution
        self.n_points = n_points
        self.every = every
        self.total = total
        self.gt_points = {}
        for c in self.configs:
            path = dataset.mesh_path(c)
            if path is None:
                raise ValueError(f"{dataset.root}: test configuration {c} has no ground-truth mesh (meshes/)")
            self.gt_points[c] = sample_surface(_load_mesh(path), n_points, seed=1)
        self.gt_bodies = {c: fit_body(points) for c, points in self.gt_points.items()}
        self.points: list[dict[str, Any]] = []
        self.eval_seconds = 0.0  # time spent in evaluations after start()
        self._t0: float | None = None

    def start(self) -> None:
        self._t0 = time.perf_counter()
        self.eval_seconds = 0.0

    def measure(self, model: Any) -> tuple[dict[str, float], int]:
        """Mean mesh metrics and tip error over the curve configurations, and the number of empty
        predictions."""
        per_config: dict[str, dict[str, float]] = {}
        failed = 0
        for c in self.configs:
            pred = model.mesh(np.asarray(self.lengths[c]), resolution=self.resolution)
            if pred is None or len(pred.faces) == 0 or not float(pred.area) > 0:
                per_config[str(c)] = failed_mesh_metrics()
                failed += 1
            else:
                pred_points = sample_surface(pred, self.n_points, seed=0)
                per_config[str(c)] = point_metrics(
                    pred_points, self.gt_points[c], shape=True, gt_body=self.gt_bodies[c]
                )
        return mean_metrics(per_config), failed

    def calibrate(self, model: Any) -> dict[str, Any] | None:
        """Calibrate the model's surface level when its method has one to calibrate and the training
        split has ground-truth meshes; None otherwise."""
        if not model.calibrates_surface:
            return None
        if self.calibration_points is None:
            if not configs_with_meshes(self.dataset):
                return None
            self.calibration_points = labelled_points(
                self.dataset, model.scene_box, configs=CURVE_CONFIGS, points=CURVE_POINTS
            )
        return model.calibrate_surface(self.calibration_points)

    def record(self, iteration: int, model: Any, step_seconds: float) -> dict[str, Any]:
        t = time.perf_counter()
        seconds = 0.0 if self._t0 is None else t - self._t0 - self.eval_seconds
        level = self.calibrate(model)
        mean, failed = self.measure(model)
        point = {
            "iter": int(iteration),
            "seconds": round(max(0.0, seconds), 3),
            "step_seconds": round(float(step_seconds), 3),
            **json_ready({k: mean[k] for k in CURVE_KEYS}),  # inf (a failed mesh) -> None
            "failed": failed,
        }
        if level is not None:
            point["occupancy_level"] = level["level"]
        self.points.append(point)
        if self._t0 is not None:
            self.eval_seconds += time.perf_counter() - t
        return point

    def __call__(self, trainer: Any) -> None:
        it = trainer.iteration
        if it % self.every == 0 or it == self.total:
            if not self.points or self.points[-1]["iter"] != it:
                self.record(it, trainer.model, trainer.elapsed)


# ---------------------------------------------------------------- one row
def _now() -> str:
    return datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds")


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def train_method(
    method: str,
    dataset: Any,
    data: Path,
    run: Path,
    plan: Plan,
    curve_configs: Sequence[int],
    device: str = "auto",
    progress: bool = True,
) -> dict[str, Any]:
    """Train one row of Table II into `run` with the curve callback, evaluate it on the test split,
    and return (and write as run/reproduce.json) its record: times, curve, metrics."""
    cfg = row_config(method, plan.base, plan.budget)
    started = _now()
    run.mkdir(parents=True, exist_ok=False)
    cfg.save(run / "config.json")
    write_json(run / "dataset.json", {"data": str(Path(data).resolve())})
    t0 = time.perf_counter()
    torch.manual_seed(plan.seed)
    trainer = Trainer(cfg, dataset, out=run, device=device, progress=progress)
    setup_seconds = time.perf_counter() - t0
    recorder = CurveRecorder(
        dataset,
        curve_configs,
        plan.budget.curve_resolution,
        plan.budget.curve_points,
        plan.eval_every,
        plan.iters,
    )
    recorder.record(0, trainer.model, 0.0)
    zero_eval = time.perf_counter() - t0 - setup_seconds
    trainer.callbacks.append(recorder)
    recorder.start()
    t1 = time.perf_counter()
    trainer.train()
    train_seconds = time.perf_counter() - t1 - recorder.eval_seconds
    model = finish_run(trainer, dataset)  # RUN/model.pt, RUN/summary.json, the calibrated level

    t2 = time.perf_counter()
    result = evaluate(
        model,
        dataset,
        split="test",
        resolution=plan.budget.final_resolution,
        out=run / "eval_test",
        views=plan.budget.final_views,
        progress=progress,
        n_points=plan.budget.final_points,
    )
    final_seconds = time.perf_counter() - t2
    failed = sorted(
        (c for c, m in result["per_config"].items() if math.isinf(m.get("accuracy_cm", math.nan))), key=int
    )
    record = {
        "method": method,
        "label": label(method),
        "config": cfg.to_dict(),
        "data": str(Path(data).resolve()),
        "started": started,
        "finished": _now(),
        "iterations": trainer.iteration,
        "setup_seconds": round(setup_seconds, 3),
        "train_seconds": round(train_seconds, 3),
        "step_seconds": round(trainer.elapsed, 3),
        "curve_eval_seconds": round(recorder.eval_seconds + zero_eval, 3),
        "final_eval_seconds": round(final_seconds, 3),
        "train_error": model.meta["train_error"],
        "curve": recorder.points,
        "metrics": _read_json(run / "eval_test" / "metrics.json")["mean"],  # the very numbers of the file
        "failed_configs": failed,
        "occupancy_level": model.meta.get("occupancy_level"),
    }
    write_json(run / "reproduce.json", record, nonfinite="raise")
    return record


def _method_seconds(record: dict[str, Any]) -> float:
    keys = ("setup_seconds", "train_seconds", "curve_eval_seconds", "final_eval_seconds")
    return float(sum(record.get(k, 0.0) for k in keys))


def _settings(config: dict[str, Any]) -> dict[str, Any]:
    """A config without what cannot change the result: the CPU thread count."""
    out = copy.deepcopy(config)
    out.get("train", {}).pop("threads", None)
    return out


def _reusable(run: Path, method: str, cfg: Config, data: Path) -> dict[str, Any] | None:
    """The finished record of a row's run, if it matches; None if the run must be (re)done."""
    path = run / "reproduce.json"
    if (
        not path.is_file()
        or not (run / "model.pt").is_file()
        or not (run / "eval_test" / "metrics.json").is_file()
    ):
        return None
    record = _read_json(path)
    if _settings(record.get("config", {})) != _settings(cfg.to_dict()):
        raise ValueError(
            f"{path}: config: the finished {method} run was made with other settings; "
            "use another --out or the same budget options"
        )
    if record.get("data") != str(Path(data).resolve()):
        raise ValueError(
            f"{path}: data: the finished run used {record.get('data')}, not {Path(data).resolve()}"
        )
    return record


# ---------------------------------------------------------------- several seeds
def seed_list(seed: int = 0, seeds: int = 1) -> list[int]:
    """The seeds of a reproduction: seed, seed + 1, .., seed + seeds - 1."""
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    if not (isinstance(seeds, int) and not isinstance(seeds, bool) and seeds >= 1):
        raise ValueError(f"seeds: expected an integer >= 1, got {seeds!r}")
    return list(range(seed, seed + seeds))


def run_folder(method: str, seed: int, n_seeds: int) -> Path:
    """A run's folder relative to OUT: runs/<row> with one seed, runs/<row>/seed<k> with several."""
    return Path("runs") / method if n_seeds == 1 else Path("runs") / method / f"seed{seed}"


def _check_layout(out: Path, methods: Sequence[str], n_seeds: int) -> None:
    """Refuse to resume into a folder whose runs were laid out for another number of seeds."""
    for method in methods:
        folder = out / "runs" / method
        if n_seeds == 1 and folder.is_dir() and any(folder.glob("seed*")):
            raise ValueError(
                f"{folder}: seeds: this folder holds runs of --seeds 2 or more (seed<k>/); "
                "resume with --seeds 2 or more, or use another --out"
            )
        if n_seeds > 1 and (folder / "config.json").is_file():
            raise ValueError(
                f"{folder}: seeds: this folder holds a run of --seeds 1; "
                "resume with --seeds 1 or use another --out"
            )


def mean_curve(curves: Sequence[Sequence[dict[str, Any]]]) -> list[dict[str, Any]]:
    """The mean of several seeds' Fig. 4 curves, point by point (the same iterations required).

    One curve is returned as it is. Otherwise each point holds "iter", "n" (seeds), the mean "seconds"
    and "step_seconds", "failed" (empty curve-configuration meshes, summed over the seeds) and, for each
    metric of `CURVE_KEYS`, the mean over the seeds (None where any seed's value is None: an empty mesh
    everywhere), "<key>_min" and "<key>_max" (over the seeds that have a value) and "<key>_std" (sample
    std, None below two values or where any is missing).
    """
    curves = [list(c) for c in curves]
    if not curves:
        return []
    if len(curves) == 1:
        return [dict(p) for p in curves[0]]
    iters = [[int(p["iter"]) for p in c] for c in curves]
    if any(i != iters[0] for i in iters):
        raise ValueError(f"curve: the seeds' curves were evaluated at different iterations: {iters}")
    out = []
    for points in zip(*curves):
        point: dict[str, Any] = {"iter": int(points[0]["iter"]), "n": len(points)}
        for key in ("seconds", "step_seconds"):
            point[key] = round(float(np.mean([float(p[key]) for p in points])), 3)
        for key in CURVE_KEYS:
            values = [p.get(key) for p in points]
            present = [float(v) for v in values if v is not None]
            complete = len(present) == len(values)
            point[key] = float(np.mean(present)) if complete else None
            point[f"{key}_min"] = min(present) if present else None
            point[f"{key}_max"] = max(present) if present else None
            point[f"{key}_std"] = float(np.std(present, ddof=1)) if complete else None
        point["failed"] = int(sum(int(p.get("failed", 0)) for p in points))
        out.append(point)
    return out


def row_summary(method: str, runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """results["methods"][row] from the row's per-seed records (`runs`: str(seed) -> record with
    "table"): the seeds, the per-seed table values, their mean/std/min/max and the mean curve."""
    seeds = [int(s) for s in runs]
    table = {
        k: [r["table"][k] for r in runs.values()]
        for k in TABLE_KEYS
        if all(k in r["table"] for r in runs.values())
    }
    row: dict[str, Any] = {
        "method": method,
        "label": label(method),
        "seeds": seeds,
        "runs": runs,
        "table": table,
    }
    row["summary"] = json_ready({k: seed_stats(row_values(row, k)).to_dict() for k in table})
    row["curve"] = mean_curve([r["curve"] for r in runs.values()])
    return row


def significance(methods: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """{"<reference row> vs <row>": {key: {"verdict", "reason", "difference", "t", "df", "p"}}} of
    `table2_report.pair_comparisons` (strict JSON: non-finite numbers null)."""
    results = {"methods": methods}
    ref = reference_row(results)
    out: dict[str, Any] = {}
    for other in [m for m in methods if ref is not None and m != ref]:
        out[f"{ref} vs {other}"] = json_ready(
            {
                c["key"]: {
                    "verdict": c["verdict"],
                    "reason": c["reason"],
                    "difference": c["difference"],
                    **(c["test"] or {"t": None, "df": None, "p": None}),
                }  # fmt: skip
                for c in pair_comparisons(results, ref, other)
            }
        )
    return out


def upgrade_results(results: dict[str, Any], out: Path | None = None) -> dict[str, Any]:
    """results.json of format softnerf-reproduce/1 (one seed) as softnerf-reproduce/2: each row's record
    becomes its one seed's run; its table values are read from the run's eval_test/metrics.json in
    `out` when it is there (else the record's means: no tip error)."""
    if results.get("format") == FORMAT:
        return results
    if results.get("format") != FORMAT_V1:
        raise ValueError(f"format: expected {FORMAT!r} or {FORMAT_V1!r}, got {results.get('format')!r}")
    up = copy.deepcopy(results)
    seed = int(up.get("budget", {}).get("seed", 0))
    up["budget"]["seeds"] = [seed]
    methods = {}
    for method, record in up["methods"].items():
        metrics_file = None if out is None else Path(out) / record.get("metrics_file", "")
        if metrics_file is not None and metrics_file.is_file():
            record["table"] = table_values(_read_json(metrics_file))
        else:
            record["table"] = table_values({"mean": record.get("metrics", {})})
            record["table"] = {k: v for k, v in record["table"].items() if not k.startswith("tip_")}
        record["seed"] = seed
        methods[method] = row_summary(method, {str(seed): record})
    up["methods"] = methods
    up["significance"] = significance(methods)
    up["format"] = FORMAT
    return up


# ---------------------------------------------------------------- outputs
def write_curves(methods: dict[str, dict[str, Any]], out: Path) -> None:
    """OUT/curves.json ({row: mean curve}) and OUT/curves.csv (one line per row, seed and point)."""
    write_json(out / "curves.json", {m: row["curve"] for m, row in methods.items()}, nonfinite="raise")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CURVE_FIELDS, lineterminator="\n")
    writer.writeheader()
    for method, row in methods.items():
        for seed, record in row["runs"].items():
            for p in record["curve"]:
                cells = {k: ("" if p.get(k) is None else p[k]) for k in CURVE_FIELDS[2:]}
                writer.writerow({"method": method, "seed": seed, **cells})
    atomic_write_text(out / "curves.csv", buf.getvalue())


def write_shape_figures(
    records: dict[str, dict[str, Any]], dataset: Any, out: Path, configs: Sequence[int], width: int
) -> dict[str, str]:
    """OUT/shapes_<row>.png for each row: ground truth | prediction | overlay per configuration."""
    gts = {c: _load_mesh(dataset.mesh_path(c)) for c in configs}
    corners = np.concatenate([m.bounds for m in gts.values()])
    extent = float(np.max(corners.max(0) - corners.min(0)))
    camera = figure_camera(padded_bounds(corners, 0.05 * extent), width=width)
    paths = {}
    for method, record in records.items():
        rows = []
        for c in configs:
            path = out / record["run"] / "eval_test" / "meshes" / f"c{c:03d}.ply"
            pred = trimesh.load(path, force="mesh", process=False) if path.is_file() else None
            rows.append((f"c{c:03d}", gts[c], pred))
        name = f"shapes_{method}.png"
        plot_shapes(rows, camera, out / name, title=f"{label(method)}: predicted vs ground truth")
        paths[method] = name
    return paths


def _dataset_summary(dataset: Any, data: Path) -> dict[str, Any]:
    first = dataset.frames[0]
    return {
        "path": str(data),
        "train_configs": len(dataset.configs("train")),
        "test_configs": len(dataset.configs("test")),
        "train_images": len(dataset.split("train")),
        "views": len(dataset.frames_of(first.config)),
        "width": first.camera.width,
        "height": first.camera.height,
    }


def _check_dataset(dataset: Any, data: Path) -> list[int]:
    test = sorted(dataset.configs("test"))
    if not test:
        raise ValueError(f"{data}: the dataset has no test configurations (split 'test')")
    if not dataset.split("train"):
        raise ValueError(f"{data}: the dataset has no training frames (split 'train')")
    missing = [c for c in test if dataset.mesh_path(c) is None]
    if missing:
        raise ValueError(
            f"{data}: test configurations {missing[:5]} have no ground-truth mesh (meshes/cNNN.ply); "
            "Table II needs simulated data"
        )
    return test


def _check_methods(methods: Sequence[str]) -> list[str]:
    methods = list(methods)
    if not methods:
        raise ValueError("methods: give at least one row")
    unknown = [m for m in methods if m not in ROWS]
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; choose from {', '.join(ROWS)}")
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods: each row once, got {methods}")
    return methods


def reproduce(
    data: Path | str,
    out: Path | str,
    budget: str | Budget = "fast",
    methods: Sequence[str] = METHODS,
    device: str = "auto",
    seed: int = 0,
    seeds: int = 1,
    resume: bool = False,
    progress: bool = True,
    command: str | None = None,
    require_clean: bool = False,
) -> dict[str, Any]:
    """Train the Table II rows on one dataset with one budget and seeds, evaluate them, write the report.

    Args:
        data: a simulated dataset folder (test split with ground-truth meshes).
        out: the output folder (see the module docstring); must be new or empty unless `resume`.
        budget: "tiny", "fast", "paper" (see `BUDGETS`) or a `Budget` (e.g. one of them with
            `dataclasses.replace(BUDGETS["fast"], iters=90)`).
        methods: rows of Table II to run, from `ROWS`.
        device: "auto", "cpu" or "cuda".
        seed: the first seed (`cfg.train.seed`: initialisation, global torch generator, ray sampling).
        seeds: how many seeds every row trains with: seed, seed + 1, .., seed + seeds - 1. With one, the
            runs are OUT/runs/<row>; with more, OUT/runs/<row>/seed<k>.
        resume: reuse the runs already finished in `out` (same settings and `seeds` layout required)
            and do the rest.
        progress: progress bars.
        command: the command line to record (default: this process's).
        require_clean: refuse to start when the source tree has uncommitted changes or untracked files
            (or is not a git checkout): the report's numbers then belong to one commit.

    Returns:
        The contents of OUT/results.json (see the module docstring): "methods": {row: {"seeds", "runs":
        {seed: record}, "table", "summary", "curve"}}, "significance", "machine" (with "code"), ...; each
        run's "table" holds its eval_test/metrics.json values.

    Raises:
        FileNotFoundError: no dataset at `data`.
        FileExistsError: `out` holds files and `resume` is off.
        ValueError: bad budget, rows, seeds or dataset (no test split or no ground-truth meshes); a
            resume into another seeds layout; `require_clean` and a tree with uncommitted changes.
    """
    t_start = time.perf_counter()
    started = _now()
    data, out = Path(data), Path(out)
    methods = _check_methods(methods)
    all_seeds = seed_list(seed, seeds)
    plans = {s: make_plan(budget, s) for s in all_seeds}
    plan = plans[all_seeds[0]]
    if require_clean:
        code = git_state(SOURCE_ROOT)
        if code is None or code["dirty"]:
            what = "is not a git checkout" if code is None else f"has uncommitted changes ({code['version']})"
            raise ValueError(f"require_clean: the source tree {what}; commit first or drop --require-clean")
    if not (data / "transforms.json").is_file():
        raise FileNotFoundError(f"{data}: no dataset here (transforms.json not found)")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not resume:
        raise FileExistsError(f"{out}: output folder exists and is not empty; use --resume or another --out")
    if resume:
        _check_layout(out, methods, len(all_seeds))
    dataset = load_dataset(data)
    test_configs = _check_dataset(dataset, data)
    curve_configs = pick_evenly(test_configs, plan.budget.eval_configs)
    figure_configs = pick_evenly(test_configs, 2)
    dev = str(resolve_device(device))
    out.mkdir(parents=True, exist_ok=True)

    threads_before = torch.get_num_threads()
    machine = machine_info(dev)  # before training: the load average is the one the run starts with
    machine["torch_threads"] = plan.budget.threads if plan.budget.threads > 0 else threads_before
    runs: dict[str, dict[str, dict[str, Any]]] = {m: {} for m in methods}
    reused = []
    try:
        for s in all_seeds:  # seed by seed: an interrupted reproduction has whole seeds done
            for method in methods:
                rel = run_folder(method, s, len(all_seeds))
                run = out / rel
                cfg = row_config(method, plans[s].base, plans[s].budget)
                record = _reusable(run, method, cfg, data) if resume else None
                if record is not None:
                    reused.append(record)
                    log.warning("reproduce: reusing the finished %s run of seed %d in %s", method, s, run)
                else:
                    if run.exists():  # an unfinished run of ours: start it again
                        log.warning("reproduce: %s is unfinished; training %s again", run, method)
                        shutil.rmtree(run)
                    record = train_method(method, dataset, data, run, plans[s], curve_configs, dev, progress)
                record["seed"] = s
                record["run"] = str(rel)
                record["metrics_file"] = str(rel / "eval_test" / "metrics.json")
                record["table"] = table_values(_read_json(run / "eval_test" / "metrics.json"))
                runs[method][str(s)] = record
    finally:
        torch.set_num_threads(threads_before)

    rows = {m: row_summary(m, runs[m]) for m in methods}
    write_curves(rows, out)
    n_text = f"seed {all_seeds[0]}" if len(all_seeds) == 1 else f"{len(all_seeds)} seeds"
    plot_fig4(
        {m: r["curve"] for m, r in rows.items()},
        out / "fig4_convergence.png",
        labels={m: label(m) for m in rows},
        title=f"Fig. 4 on our trunk: test configurations {curve_configs}, budget {plan.budget.name}, "
        + n_text,
        colors=ROW_COLORS,
    )
    first_seed = {m: r["runs"][str(all_seeds[0])] for m, r in rows.items()}
    shapes = write_shape_figures(first_seed, dataset, out, figure_configs, plan.budget.figure_width)
    reused_time = sum(_method_seconds(r) for r in reused)
    session = time.perf_counter() - t_start
    first_start = min([started] + [r["started"] for r in reused])
    budget_info = plan.to_dict()
    budget_info["seeds"] = all_seeds
    results = {
        "format": FORMAT,
        "command": command if command is not None else command_line(),
        "started": first_start,
        "finished": _now(),
        "total_seconds": round(session + reused_time, 1),
        "session_seconds": round(session, 1),
        "resumed": bool(reused),
        "machine": machine,
        "dataset": _dataset_summary(dataset, data),
        "budget": budget_info,
        "trbst_occupancy_threshold": plan.base.trbst.occupancy_threshold,
        "curve_configs": curve_configs,
        "curve_calibration": {"configs": CURVE_CONFIGS, "points": CURVE_POINTS},
        "figure_configs": figure_configs,
        "methods": rows,
        "significance": significance(rows),
        "figures": {"convergence": "fig4_convergence.png", "shapes": shapes},
    }
    write_json(out / "results.json", results, nonfinite="raise")
    write_report(results, out)
    return results


def report_from_folder(out: Path | str) -> Path:
    """Write OUT/report.md again from OUT/results.json (e.g. after a change of the report's layout); a
    softnerf-reproduce/1 folder is read as one seed (`upgrade_results`)."""
    path = Path(out) / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no results.json in this folder (not a reproduction?)")
    try:
        results = upgrade_results(_read_json(path), Path(out))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    return write_report(results, Path(out))


__all__ = [
    "BUDGETS",
    "CURVE_CONFIGS",
    "CURVE_POINTS",
    "METHODS",
    "ROWS",
    "Budget",
    "CurveRecorder",
    "FORMAT",
    "Plan",
    "get_budget",
    "make_plan",
    "mean_curve",
    "report_from_folder",
    "reproduce",
    "row_config",
    "row_summary",
    "run_folder",
    "scale_schedule",
    "seed_list",
    "significance",
    "train_method",
    "upgrade_results",
    "write_curves",
]
