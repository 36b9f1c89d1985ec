"""The Table II / Fig. 4 reproduction: three methods, one dataset, one budget, one report.

    from softnerf.eval.reproduce import reproduce
    results = reproduce("data/default", "runs/table2", budget="cpu")

Methods (the rows of Table II):
- `trbst`: the TRBST baseline (positional encodings, two branches, occupancy rendering without
  transmittance), trained from the masks with uniform pixel sampling; its shape is the level set
  occupancy = `cfg.trbst.occupancy_threshold` (through `SelfModel.mesh`);
- `softnerf_no_error_guide`: SoftNeRF with error-guided sampling off (the paper's ablation);
- `softnerf`: SoftNeRF.

Each method trains for the same number of iterations from the same preset and seed. During training a
callback measures, every `eval_every` iterations and at iteration 0, the 3D metrics on a few test
configurations (`eval_configs`, evenly spaced over the test split) at a cheap marching-cubes resolution
(`curve_resolution`) with fewer surface samples (`curve_points`): the Fig. 4 curves, against iterations
and against training wall-clock (the callback's own time excluded). It changes nothing in the training:
no random numbers are drawn and the model is only read. After training, `evaluate()` measures the whole
test split (Table II).

Budgets (`BUDGETS`):
- `tiny`: seconds; for tests.
- `cpu`: the `fast` preset at a third of its iterations, so that all three methods train in about
  30 minutes on a 2-core CPU (the preset itself is sized for one method in that time); the schedule
  (warm-up, coarse phase, error-map refreshes, level activation, cos-annealing) is scaled with the
  iterations so that its proportions stay the preset's. No mask metrics (views 0): rendering one
  200 x 200 view costs minutes on such a CPU (measured: 200-240 s on one loaded core), more than the
  whole 3D evaluation of a configuration; `views=1` adds them.
- `paper`: the paper's numbers (100k iterations, 10k coarse), for a GPU.

Output folder::

    OUT/report.md                 Table II side by side, Fig. 4, shapes, command, machine, times
    OUT/results.json              everything report.md is made of
    OUT/curves.csv, curves.json   the Fig. 4 data
    OUT/fig4_convergence.png      Fig. 4
    OUT/shapes_<method>.png       predicted vs ground truth for two test configurations
    OUT/runs/<method>/            a `softnerf train` run folder (config.json, log.csv, model.pt, ...)
                                  + reproduce.json (times, curve, metrics) + eval_test/metrics.json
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
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import trimesh

from softnerf.config import Config
from softnerf.config import preset as make_preset
from softnerf.eval.calibrate import (
    CURVE_CONFIGS,
    CURVE_POINTS,
    calibrate_if_possible,
    configs_with_meshes,
    labelled_points,
)
from softnerf.eval.metrics import (
    DEFAULT_POINTS,
    MESH_KEYS,
    failed_mesh_metrics,
    mean_metrics,
    point_metrics,
    sample_surface,
)
from softnerf.eval.report import command_line, label, machine_info, write_report
from softnerf.utils import atomic_write_text, pick_evenly, resolve_device

log = logging.getLogger(__name__)

FORMAT = "softnerf-reproduce/1"
METHODS: tuple[str, ...] = ("trbst", "softnerf_no_error_guide", "softnerf")
MethodName = Literal["trbst", "softnerf_no_error_guide", "softnerf"]
BudgetName = Literal["cpu", "paper", "tiny"]
CURVE_FIELDS = ["method", "iter", "seconds", "step_seconds", *MESH_KEYS, "failed"]
SCALED_SCHEDULE = ("warmup_iters", "coarse_iters", "cos_anneal_iters", "level_every", "error_refresh_every")


@dataclass(frozen=True)
class Budget:
    """How much training and evaluation a reproduction gets.

    Attributes:
        name: "tiny", "cpu" or "paper".
        preset: the model/training preset (`softnerf.config`).
        iters: iterations per method; None: the preset's times `iters_fraction`.
        iters_fraction: see `iters`.
        eval_every: iterations between curve evaluations; None: iters / `eval_points`, rounded to a
            multiple of the preset's log_every.
        eval_points: see `eval_every`.
        eval_configs: test configurations of the curve evaluations.
        curve_resolution: marching-cubes grid points per axis of the curve evaluations.
        curve_points: surface samples per mesh of the curve evaluations.
        final_resolution: grid points per axis of the final evaluation (Table II).
        final_views: views per test configuration rendered for the mask metrics (None: all).
        final_points: surface samples per mesh of the final evaluation.
        threads: CPU threads for torch (0: all cores).
        figure_width: pixels per panel of the shape pictures.
    """

    name: str
    preset: str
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


BUDGETS: dict[str, Budget] = {
    "tiny": Budget(
        name="tiny", preset="tiny", iters=30, eval_every=10, eval_configs=2, curve_resolution=32,
        curve_points=2000, final_resolution=40, final_views=1, final_points=5000, threads=1, figure_width=96,
    ),
    "cpu": Budget(
        name="cpu", preset="fast", iters_fraction=1 / 3, eval_points=10, eval_configs=3, curve_resolution=128,
        curve_points=20_000, final_resolution=256, final_views=0, final_points=DEFAULT_POINTS,
    ),
    "paper": Budget(
        name="paper", preset="paper", iters_fraction=1.0, eval_points=20, eval_configs=4,
        curve_resolution=128, curve_points=50_000, final_resolution=256, final_views=5, final_points=200_000,
    ),
}  # fmt: skip


# ---------------------------------------------------------------- configs
def scale_schedule(cfg: Config, iters: int) -> Config:
    """A copy of `cfg` trained for `iters` iterations with its schedule (warm-up, coarse phase,
    cos-annealing, level activation, error-map refreshes) scaled by iters / cfg.train.iters."""
    if iters < 1:
        raise ValueError(f"iters: must be >= 1, got {iters}")
    out = copy.deepcopy(cfg)
    factor = iters / cfg.train.iters
    out.train.iters = iters
    if factor != 1.0:
        for name in SCALED_SCHEDULE:
            setattr(out.train, name, max(1, round(getattr(cfg.train, name) * factor)))
    return out


def method_config(method: str, base: Config) -> Config:
    """The config of one row of Table II from the budget's (scaled) preset."""
    cfg = copy.deepcopy(base)
    if method == "trbst":
        cfg.method = "trbst"
        cfg.train.error_guide = False  # the baseline as published: uniform pixels
    elif method == "softnerf_no_error_guide":
        cfg.method = "softnerf"
        cfg.train.error_guide = False
    elif method == "softnerf":
        cfg.method = "softnerf"
        cfg.train.error_guide = True
    else:
        raise ValueError(f"methods: unknown method {method!r}; choose from {', '.join(METHODS)}")
    return cfg


@dataclass(frozen=True)
class Plan:
    """A budget resolved against its preset and the caller's overrides."""

    budget: Budget
    base: Config
    iters: int
    eval_every: int
    final_resolution: int
    final_views: int | None
    threads: int
    seed: int

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self.budget)
        d.update(
            iters=self.iters,
            eval_every=self.eval_every,
            final_resolution=self.final_resolution,
            final_views=self.final_views,
            threads=self.threads,
            seed=self.seed,
            scaled_schedule=self.iters != make_preset(self.budget.preset).train.iters,
            schedule={k: getattr(self.base.train, k) for k in SCALED_SCHEDULE},
        )
        return d


def make_plan(
    budget: str | Budget,
    iters: int | None = None,
    eval_every: int | None = None,
    eval_configs: int | None = None,
    resolution: int | None = None,
    curve_resolution: int | None = None,
    views: int | None = -1,
    threads: int | None = None,
    seed: int = 0,
) -> Plan:
    """Resolve a budget (name or `Budget`) and overrides into iterations, evaluation period and configs.

    `views=-1` keeps the budget's final_views (None means all views)."""
    if isinstance(budget, str):
        if budget not in BUDGETS:
            raise ValueError(f"budget: unknown budget {budget!r}; choose from {', '.join(BUDGETS)}")
        b = BUDGETS[budget]
    else:
        b = budget
    if eval_configs is not None:
        b = dataclasses.replace(b, eval_configs=eval_configs)
    if curve_resolution is not None:
        b = dataclasses.replace(b, curve_resolution=curve_resolution)
    if b.eval_configs < 1:
        raise ValueError(f"eval_configs: need at least 1 curve configuration, got {b.eval_configs}")
    if b.curve_resolution < 8:
        raise ValueError(f"curve_resolution: need at least 8, got {b.curve_resolution}")
    preset_cfg = make_preset(b.preset)
    n = iters if iters is not None else b.iters
    if n is None:
        n = max(1, round(preset_cfg.train.iters * b.iters_fraction))
    if n < 1:
        raise ValueError(f"iters: must be >= 1, got {n}")
    base = scale_schedule(preset_cfg, n)
    base.train.seed = seed
    k = eval_every if eval_every is not None else b.eval_every
    if k is None:
        step = base.train.log_every
        k = max(step, round(n / b.eval_points / step) * step)
    if k < 1:
        raise ValueError(f"eval_every: must be >= 1, got {k}")
    # The trainer calls back every log_every iterations: make the evaluations fall on those calls.
    base.train.log_every = math.gcd(base.train.log_every, k)
    res = b.final_resolution if resolution is None else resolution
    if res < 8:
        raise ValueError(f"resolution: need at least 8, got {res}")
    final_views = b.final_views if views == -1 else views
    if final_views is not None and final_views < 0:
        raise ValueError(f"views: must be >= 0 or None (all), got {final_views}")
    t = b.threads if threads is None else threads
    base.train.threads = t
    return Plan(b, base, n, k, res, final_views, t, seed)


# ---------------------------------------------------------------- the curves (Fig. 4)
def _load_mesh(path: Path) -> trimesh.Trimesh:
    mesh = trimesh.load(path, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: the ground-truth mesh has no faces")
    return mesh


@contextmanager
def denormals_kept() -> Iterator[None]:
    """Evaluate with denormal numbers kept, then flush them again (as `Trainer` sets it up).

    `setup_cpu` turns on flush-to-zero for the whole process (faster training steps), and under it
    SciPy's cKDTree (1.17, default balanced compact tree) was seen to crash (SIGSEGV) while building a
    tree of a ground-truth mesh's surface samples: every metric here runs with it off.
    """
    torch.set_flush_denormal(False)
    try:
        yield
    finally:
        torch.set_flush_denormal(True)


class FlushedQueries:
    """A model whose `mesh` and `render` run with denormals flushed (fast network queries) while the
    code around them (the metrics of `evaluate`) runs inside `denormals_kept`."""

    def __init__(self, model: Any):
        self.model = model

    def mesh(self, cable_lengths: Any, resolution: int = 256) -> Any:
        torch.set_flush_denormal(True)
        try:
            return self.model.mesh(cable_lengths, resolution=resolution)
        finally:
            torch.set_flush_denormal(False)

    def render(self, camera: Any, cable_lengths: Any, with_rgb: bool = True) -> dict[str, np.ndarray]:
        torch.set_flush_denormal(True)
        try:
            return self.model.render(camera, cable_lengths, with_rgb=with_rgb)
        finally:
            torch.set_flush_denormal(False)


def _strict(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


class CurveRecorder:
    """The Trainer callback that measures the Fig. 4 curves.

    Every `every` iterations (and at the last one) it extracts the model's mesh for each curve
    configuration and measures it against the ground truth (sampled once, seed 1; the prediction with
    seed 0, as `mesh_metrics`). `seconds` is the training wall-clock since `start()` minus the time
    spent in this callback; `step_seconds` the trainer's own step time.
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
        self.calibration_points = None  # TRBST: labelled points drawn at the first record, then reused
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
            with denormals_kept():
                self.gt_points[c] = sample_surface(_load_mesh(path), n_points, seed=1)
        self.points: list[dict[str, Any]] = []
        self.eval_seconds = 0.0  # time spent in evaluations after start()
        self._t0: float | None = None

    def start(self) -> None:
        self._t0 = time.perf_counter()
        self.eval_seconds = 0.0

    def measure(self, model: Any) -> tuple[dict[str, float], int]:
        """Mean mesh metrics over the curve configurations and the number of empty predictions."""
        preds = {c: model.mesh(np.asarray(self.lengths[c]), resolution=self.resolution) for c in self.configs}
        per_config: dict[str, dict[str, float]] = {}
        failed = 0
        with denormals_kept():
            for c, pred in preds.items():
                if pred is None or len(pred.faces) == 0 or not float(pred.area) > 0:
                    per_config[str(c)] = failed_mesh_metrics()
                    failed += 1
                else:
                    pred_points = sample_surface(pred, self.n_points, seed=0)
                    per_config[str(c)] = point_metrics(pred_points, self.gt_points[c])
        return mean_metrics(per_config), failed

    def record(self, iteration: int, model: Any, step_seconds: float) -> dict[str, Any]:
        t = time.perf_counter()
        seconds = 0.0 if self._t0 is None else t - self._t0 - self.eval_seconds
        if (
            self.calibration_points is None
            and getattr(model, "method", None) == "trbst"
            and configs_with_meshes(self.dataset)
        ):
            self.calibration_points = labelled_points(
                self.dataset, model.scene_box, configs=CURVE_CONFIGS, points=CURVE_POINTS
            )
        level = calibrate_if_possible(model, self.dataset, samples=self.calibration_points)
        mean, failed = self.measure(model)
        point = {
            "iter": int(iteration),
            "seconds": round(max(0.0, seconds), 3),
            "step_seconds": round(float(step_seconds), 3),
            **{k: _strict(mean[k]) for k in MESH_KEYS},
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


# ---------------------------------------------------------------- one method
def _now() -> str:
    return datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds")


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def _write_json(path: Path, data: Any) -> None:
    atomic_write_text(Path(path), json.dumps(data, indent=2, allow_nan=False) + "\n")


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
    from softnerf.eval.evaluate import evaluate
    from softnerf.train.trainer import Trainer, training_summary

    cfg = method_config(method, plan.base)
    started = _now()
    run.mkdir(parents=True, exist_ok=False)
    cfg.save(run / "config.json")
    _write_json(run / "dataset.json", {"data": str(Path(data).resolve())})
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
    model = trainer.train()
    train_seconds = time.perf_counter() - t1 - recorder.eval_seconds
    summary = training_summary(trainer)
    model.meta["train_error"] = summary
    level = calibrate_if_possible(model, dataset)  # TRBST: the level of its shape, on train meshes
    if level is not None:
        model.meta["occupancy_level"] = level
    model.save(run / "model.pt")
    _write_json(run / "summary.json", summary)

    t2 = time.perf_counter()
    with denormals_kept():
        result = evaluate(
            FlushedQueries(model),
            dataset,
            split="test",
            resolution=plan.final_resolution,
            out=run / "eval_test",
            views=plan.final_views,
            progress=progress,
            n_points=plan.budget.final_points,
        )
    final_seconds = time.perf_counter() - t2
    metrics_file = run / "eval_test" / "metrics.json"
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
        "train_error": summary,
        "curve": recorder.points,
        "metrics": _read_json(metrics_file)["mean"],  # the very numbers of metrics.json
        "failed_configs": failed,
        "occupancy_level": level,
    }
    _write_json(run / "reproduce.json", record)
    return record


def _method_seconds(record: dict[str, Any]) -> float:
    keys = ("setup_seconds", "train_seconds", "curve_eval_seconds", "final_eval_seconds")
    return float(sum(record.get(k, 0.0) for k in keys))


def _settings(config: dict[str, Any]) -> dict[str, Any]:
    """A config without what cannot change the result: the CPU thread count, and the other method's
    section (`trbst` for SoftNeRF, `field` for TRBST)."""
    out = copy.deepcopy(config)
    out.get("train", {}).pop("threads", None)
    out.pop("trbst" if out.get("method", "softnerf") == "softnerf" else "field", None)
    return out


def _reusable(run: Path, method: str, cfg: Config, data: Path) -> dict[str, Any] | None:
    """The finished record of a method run, if it matches; None if the run must be (re)done."""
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


# ---------------------------------------------------------------- outputs
def write_curves(records: dict[str, dict[str, Any]], out: Path) -> None:
    """OUT/curves.json ({method: [points]}) and OUT/curves.csv (one row per method and point)."""
    curves = {m: r["curve"] for m, r in records.items()}
    _write_json(out / "curves.json", curves)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CURVE_FIELDS, lineterminator="\n")
    writer.writeheader()
    for method, points in curves.items():
        for p in points:
            writer.writerow(
                {"method": method, **{k: ("" if p.get(k) is None else p[k]) for k in CURVE_FIELDS[1:]}}
            )
    atomic_write_text(out / "curves.csv", buf.getvalue())


def write_shape_figures(
    records: dict[str, dict[str, Any]], dataset: Any, out: Path, configs: Sequence[int], width: int
) -> dict[str, str]:
    """OUT/shapes_<method>.png for each method: ground truth | prediction | overlay per configuration."""
    from softnerf.eval.extract import padded_bounds
    from softnerf.eval.plots import figure_camera, plot_shapes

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
    test = dataset.configs("test")
    train = dataset.configs("train")
    first = dataset.frames[0]
    return {
        "path": str(data),
        "train_configs": len(train),
        "test_configs": len(test),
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


def reproduce(
    data: Path | str,
    out: Path | str,
    budget: BudgetName | Budget = "cpu",
    methods: Sequence[str] = METHODS,
    iters: int | None = None,
    eval_every: int | None = None,
    eval_configs: int | None = None,
    resolution: int | None = None,
    curve_resolution: int | None = None,
    views: int | None = -1,
    threads: int | None = None,
    device: str = "auto",
    seed: int = 0,
    resume: bool = False,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, Any]:
    """Train the Table II methods on one dataset with one budget, evaluate them, write the report.

    Args:
        data: a simulated dataset folder (test split with ground-truth meshes).
        out: the output folder (see the module docstring); must be new or empty unless `resume`.
        budget: "tiny", "cpu", "paper" (see `BUDGETS`) or a `Budget`.
        methods: rows of Table II to run, from `METHODS`.
        iters: iterations per method (default: the budget's); the schedule is scaled to it.
        eval_every: iterations between curve evaluations (default: the budget's).
        eval_configs: test configurations of the curve evaluations (default: the budget's).
        resolution: marching-cubes resolution of the final evaluation (default: the budget's).
        curve_resolution: marching-cubes resolution of the curve evaluations (default: the budget's).
        views: views per test configuration for the mask metrics; None: all; -1: the budget's.
        threads: torch CPU threads (default: the budget's; 0: all cores).
        device: "auto", "cpu" or "cuda".
        seed: seed of every method's initialisation and data order.
        resume: reuse the methods already finished in `out` (same settings required) and redo the rest.
        progress: progress bars.
        command: the command line to record (default: this process's).

    Returns:
        The contents of OUT/results.json: {"command", "machine", "dataset", "budget", "methods":
        {method: record}, "figures", ...}; each record's "metrics" are its eval_test/metrics.json means.

    Raises:
        FileNotFoundError: no dataset at `data`.
        FileExistsError: `out` holds files and `resume` is off.
        ValueError: bad budget, methods or dataset (no test split or no ground-truth meshes).
    """
    from softnerf.data import load_dataset
    from softnerf.eval.plots import plot_convergence

    t_start = time.perf_counter()
    started = _now()
    data, out = Path(data), Path(out)
    methods = list(methods)
    if not methods:
        raise ValueError("methods: give at least one method")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; choose from {', '.join(METHODS)}")
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods: each method once, got {methods}")
    plan = make_plan(
        budget, iters, eval_every, eval_configs, resolution, curve_resolution, views, threads, seed
    )
    if not (data / "transforms.json").is_file():
        raise FileNotFoundError(f"{data}: no dataset here (transforms.json not found)")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not resume:
        raise FileExistsError(f"{out}: output folder exists and is not empty; use --resume or another --out")
    dataset = load_dataset(data)
    test_configs = _check_dataset(dataset, data)
    curve_configs = pick_evenly(test_configs, plan.budget.eval_configs)
    figure_configs = pick_evenly(test_configs, 2)
    dev = str(resolve_device(device))
    out.mkdir(parents=True, exist_ok=True)

    threads_before = torch.get_num_threads()
    machine = machine_info(dev)  # before training: the load average is the one the run starts with
    machine["torch_threads"] = plan.threads if plan.threads > 0 else threads_before
    records: dict[str, dict[str, Any]] = {}
    reused = []
    try:
        for method in methods:
            run = out / "runs" / method
            record = _reusable(run, method, method_config(method, plan.base), data) if resume else None
            if record is not None:
                reused.append(method)
                log.warning("reproduce: reusing the finished %s run in %s", method, run)
            else:
                if run.exists():  # an unfinished run of ours: start it again
                    log.warning("reproduce: %s is unfinished; training %s again", run, method)
                    shutil.rmtree(run)
                record = train_method(method, dataset, data, run, plan, curve_configs, dev, progress)
            record["run"] = str(Path("runs") / method)
            record["metrics_file"] = str(Path("runs") / method / "eval_test" / "metrics.json")
            records[method] = record
    finally:
        torch.set_num_threads(threads_before)

    write_curves(records, out)
    plot_convergence(
        {m: r["curve"] for m, r in records.items()},
        out / "fig4_convergence.png",
        labels={m: label(m) for m in records},
        title=f"Fig. 4 on our trunk: test configurations {curve_configs}, budget {plan.budget.name}",
    )
    shapes = write_shape_figures(records, dataset, out, figure_configs, plan.budget.figure_width)
    reused_time = sum(_method_seconds(records[m]) for m in reused)
    session = time.perf_counter() - t_start
    first_start = min([started] + [records[m]["started"] for m in reused])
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
        "budget": plan.to_dict(),
        "trbst_occupancy_threshold": plan.base.trbst.occupancy_threshold,
        "curve_configs": curve_configs,
        "figure_configs": figure_configs,
        "methods": records,
        "figures": {"convergence": "fig4_convergence.png", "shapes": shapes},
    }
    _write_json(out / "results.json", results)
    write_report(results, out)
    return results


def report_from_folder(out: Path | str) -> Path:
    """Write OUT/report.md again from OUT/results.json (e.g. after a change of the report's layout)."""
    path = Path(out) / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no results.json in this folder (not a reproduction?)")
    results = _read_json(path)
    if results.get("format") != FORMAT:
        raise ValueError(f"{path}: format: expected {FORMAT!r}, got {results.get('format')!r}")
    return write_report(results, Path(out))


__all__ = [
    "BUDGETS",
    "METHODS",
    "Budget",
    "CurveRecorder",
    "Plan",
    "make_plan",
    "method_config",
    "pick_evenly",
    "report_from_folder",
    "reproduce",
    "scale_schedule",
    "train_method",
]
