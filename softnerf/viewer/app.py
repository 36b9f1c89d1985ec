"""The viewer's Python side: what the page shows and what its controls do, through the `UI` adapter
(`softnerf.viewer.ui`), so that all of it runs and is tested without a browser.

- Cables: one slider per cable (mm, the model's `cable_length_range`). A move asks `MeshScheduler` for
  a coarse mesh at once and a fine one once the sliders rest for `debounce` seconds; the page says which
  resolution is shown.
- Ground truth (a simulated dataset, robot.json): the simulator's body for the same cables, overlaid
  or side by side, and the tip error: the distance between the model's tip and the simulator's, a tip
  being the point of a body's surface farthest from the base centre (the origin), found the same way on
  both meshes (`body_tip`; the model's on its largest connected piece). On the coarse mesh it is as
  coarse as the mesh (a voxel is ~5 mm at 48^3).
- Dataset: the chosen configuration's cameras as frusta with their images (train and test in two
  colours); choosing a configuration sets the sliders to its cables.
- Model view: for one camera of that configuration, its image beside the model's mask and depth and
  the error map of error-guided sampling (`ErrorGuidedPixelSampler`: |mask rendered at the block centres
  - the true mask averaged over N x N blocks|, N = the training's `error_downsample`).
- Plan: a target (a configuration's centreline, or the simulated shape of typed cables), the planner
  (`plan_and_check`), the target centreline, the plan's predicted body and the simulated result.
- Damage: a second dataset's per-view mask error (softnerf.tasks.damage, "point" measure) and verdict;
  the dataset folder typed must lie below a data root (`dataset_path`).
- Reload: the newest of RUN/model.pt and RUN/checkpoints/last.pt.

Long jobs (fine meshes, renders, plans, damage) run on background threads; `threaded=False` runs them
inline, which the tests use.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh
from PIL import Image

from softnerf.data import Dataset, load_dataset
from softnerf.eval.metrics import mask_metrics
from softnerf.experiments.planning_benchmark import Simulator, plan_and_check, predicted_centerline
from softnerf.model import SelfModel
from softnerf.robot import TrunkSpec, simulate_shape
from softnerf.tasks.commands import robot_spec, run_dataset
from softnerf.tasks.damage import damage_ratio, detect, mask_errors, select_frames, stored_reference
from softnerf.tasks.planning import PlanConfig
from softnerf.train.samplers import ErrorGuidedPixelSampler
from softnerf.viewer.ui import UI, Control

MODEL_COLOR = (235, 125, 45)
TRUTH_COLOR = (70, 130, 230)
SPLIT_COLORS = {"train": (30, 160, 80), "val": (150, 150, 150), "test": (205, 40, 160)}
TARGET_COLOR = (20, 20, 20)
PLAN_COLOR = (245, 200, 30)
PLAN_SIM_COLOR = (130, 80, 220)
RUN_FILES = ("model.pt", "checkpoints/last.pt")


@dataclass
class ViewerSettings:
    """Attributes:
    coarse: grid points per axis of the mesh shown while a slider moves.
    fine: grid points per axis of the mesh shown once the sliders rest.
    debounce: seconds without a slider move before the fine mesh is made.
    render_size: the long side (px) of the model-view renders (the camera scaled down to it).
    thumbnail: width (px) of the images on the frusta.
    frustum_scale: frustum size, metres.
    side_offset: the simulator's body side by side: shifted this far along +Y (m).
    damage_views, damage_configs: images per configuration and configurations of the damage check.
    plan: the planner's settings.
    """

    coarse: int = 48
    fine: int = 192
    debounce: float = 0.35
    render_size: int = 128
    thumbnail: int = 96
    frustum_scale: float = 0.03
    side_offset: float = 0.25
    damage_views: int = 4
    damage_configs: int = 8
    plan: PlanConfig = field(default_factory=PlanConfig)

    def __post_init__(self) -> None:
        for name in ("coarse", "fine", "render_size", "thumbnail", "damage_views", "damage_configs"):
            if int(getattr(self, name)) < 2:
                raise ValueError(f"ViewerSettings.{name}: must be >= 2, got {getattr(self, name)}")
        if self.debounce < 0:
            raise ValueError(f"ViewerSettings.debounce: must be >= 0, got {self.debounce}")


# -- inputs ----------------------------------------------------------------------------------------
def newest_checkpoint(run: str | Path) -> Path:
    """The newest of RUN/model.pt and RUN/checkpoints/last.pt (a .pt file: itself).

    Raises:
        FileNotFoundError: the path does not exist, or the folder holds neither file (not a run).
    """
    run = Path(run)
    if run.is_file():
        return run
    if not run.exists():
        raise FileNotFoundError(f"{run}: no such run folder")
    found = [run / f for f in RUN_FILES if (run / f).is_file()]
    if not found:
        raise FileNotFoundError(f"{run}: not a run folder (no {' or '.join(RUN_FILES)})")
    return max(found, key=lambda p: p.stat().st_mtime)


def open_dataset(data: str | Path, num_cables: int, run: Any = "the model") -> Dataset:
    """A dataset for a model with `num_cables` cables.

    Raises:
        FileNotFoundError / ValueError: not a dataset (the file named), or another number of cables.
    """
    dataset = load_dataset(data, check_images=False)
    if dataset.num_cables != num_cables:
        raise ValueError(
            f"{data}: the dataset has {dataset.num_cables} cables, the model of {run} has {num_cables}"
        )
    return dataset


def parse_cables_mm(text: str, num_cables: int) -> np.ndarray:
    """'183.1, 190 195 200.5' (mm, commas or spaces) -> (C,) metres.

    Raises:
        ValueError: not `num_cables` finite numbers.
    """
    parts = text.replace(",", " ").split()
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise ValueError(f"cables: expected {num_cables} numbers in mm, got {text!r}") from None
    if values.shape != (num_cables,) or not np.all(np.isfinite(values)):
        raise ValueError(f"cables: expected {num_cables} numbers in mm, got {text!r}")
    return values / 1000.0


def default_data_roots(run: str | Path | None, dataset: Dataset | None) -> list[Path]:
    """Where the page's dataset-folder box may load from by default: the folder holding the run (for a
    model file, the folder holding its folder) and the folder holding the dataset, resolved."""
    roots = []
    if run is not None:
        run = Path(run).resolve()
        roots.append((run if run.is_dir() else run.parent).parent)
    if dataset is not None:
        roots.append(Path(dataset.root).resolve().parent)
    return list(dict.fromkeys(roots))


def load_inputs(run: str | Path, data: str | Path | None = None, device: str = "auto") -> dict[str, Any]:
    """What the viewer shows, read and checked: {"model", "checkpoint", "dataset" (default: the run's
    own, from RUN/dataset.json, if it exists), "robot" (the dataset's robot.json, else the run's own or the
    one beside the model file, as a TrunkSpec; None without one), "run",
    "device"}.

    Raises:
        FileNotFoundError / ValueError: not a run, not a dataset, another number of cables.
    """
    path = newest_checkpoint(run)
    model = SelfModel.load(path, device=device)
    if data is None and Path(run).is_dir():
        data = run_dataset(Path(run))
    dataset = open_dataset(data, model.num_cables, run) if data is not None else None
    robot = None
    if dataset is not None and dataset.robot is not None:
        robot = TrunkSpec.from_dict(dataset.robot, source=str(Path(dataset.root) / "robot.json"))
    else:  # a model alone (a shipped model: models/trunk_fast): its own robot.json, if it has one
        robot = robot_spec(Path(run))
    return {"model": model, "checkpoint": path, "dataset": dataset, "robot": robot, "run": Path(run),
            "device": device}  # fmt: skip


# -- geometry --------------------------------------------------------------------------------------
def largest_piece(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The connected piece of a mesh with the most faces (the body, not a floater)."""
    if len(mesh.faces) == 0:
        return mesh
    pieces = mesh.split(only_watertight=False)
    return max(pieces, key=lambda m: len(m.faces)) if len(pieces) > 1 else mesh


def body_tip(mesh: trimesh.Trimesh, base: np.ndarray | None = None) -> np.ndarray | None:
    """The point of the surface farthest from the base centre (default the origin), or None if empty."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if len(v) == 0:
        return None
    b = np.zeros(3) if base is None else np.asarray(base, dtype=np.float64)
    return v[int(np.argmax(np.linalg.norm(v - b, axis=1)))].copy()


def opencv_pose(c2w_opengl: np.ndarray) -> np.ndarray:
    """Camera-to-world in OpenGL axes (+Y up, +Z back) -> OpenCV axes (+Y down, +Z forward)."""
    return np.asarray(c2w_opengl, dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])


def vertical_fov(camera: Any) -> float:
    return float(2.0 * np.arctan(0.5 * camera.height / camera.fy))


def scaled_camera(camera: Any, long_side: int) -> Any:
    """The camera with its image scaled so that its long side is at most `long_side` pixels."""
    s = min(1.0, long_side / max(camera.width, camera.height))
    if s >= 1.0:
        return camera
    w, h = max(1, round(camera.width * s)), max(1, round(camera.height * s))
    sx, sy = w / camera.width, h / camera.height
    return dataclasses.replace(
        camera, fx=camera.fx * sx, fy=camera.fy * sy, cx=camera.cx * sx, cy=camera.cy * sy, width=w, height=h
    )


def resize(image: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
    """An (H, W) or (H, W, 3) uint8 image resized."""
    im = Image.fromarray(np.ascontiguousarray(image))
    return np.asarray(im.resize((width, height), Image.NEAREST if nearest else Image.BILINEAR))


def heat(values: np.ndarray, vmax: float = 1.0) -> np.ndarray:
    """(H, W) values in [0, vmax] -> (H, W, 3) uint8, dark blue (0) through red to yellow (vmax)."""
    t = np.clip(np.asarray(values, dtype=np.float64) / max(vmax, 1e-12), 0.0, 1.0)
    r = np.clip(1.6 * t, 0, 1)
    g = np.clip(1.6 * t - 0.6, 0, 1)
    b = np.clip(0.45 - 0.9 * np.abs(t - 0.25), 0, 1) + 0.1 * (1 - t)
    return (255 * np.stack([r, g, b], axis=-1)).astype(np.uint8)


def error_color(ratio: float, threshold: float) -> tuple[int, int, int]:
    """Green at ratio 0 through yellow at 1 to red at the damage threshold and above."""
    t = float(np.clip(ratio / max(threshold, 1e-9), 0.0, 1.0))
    return (int(255 * min(1.0, 2 * t)), int(255 * min(1.0, 2 * (1 - t))), 40)


def error_map(model: Any, camera: Any, cable_lengths: np.ndarray, mask: np.ndarray, n: int) -> np.ndarray:
    """The error map of error-guided sampling (Sec. II-C) for one image: (h, w) blocks of N x N pixels,
    |mask rendered through the blocks' centres - the true mask averaged over each block|."""
    sampler = ErrorGuidedPixelSampler(1, int(camera.height), int(camera.width), int(n))
    cables = torch.as_tensor(np.asarray(cable_lengths), dtype=torch.float32)
    with torch.no_grad():
        out = model.render_pixels(camera, cables, sampler.block_pixels(), with_rgb=False)
    sampler.update(0, out["mask"].detach().float().cpu().clamp(0, 1), sampler.downsample_mask(mask), 0)
    return sampler.error_maps[0].numpy()


class CachedRenders:
    """A self-model whose `render_pixels` results are kept, keyed by camera, cables and pixels: the
    damage view asks `detect` for the verdict, then for the same frames' errors one by one."""

    def __init__(self, model: Any) -> None:
        self._model = model
        self._cache: dict[tuple, Any] = {}
        self.hits = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._model, name)

    def render_pixels(self, camera: Any, cable_lengths: Any, pixels: Any, **kwargs: Any) -> Any:
        key = (
            np.asarray(camera.c2w).tobytes(), camera.fx, camera.fy, camera.cx, camera.cy,
            np.asarray(torch.as_tensor(cable_lengths).cpu(), np.float32).tobytes(),
            np.asarray(torch.as_tensor(pixels).cpu()).tobytes(), tuple(sorted(kwargs.items())),
        )  # fmt: skip
        if key in self._cache:
            self.hits += 1
        else:
            self._cache[key] = self._model.render_pixels(camera, cable_lengths, pixels, **kwargs)
        return self._cache[key]


# -- scheduling ------------------------------------------------------------------------------------
class MeshScheduler:
    """Latest-wins mesh updates: `request(cables)` makes a coarse mesh as soon as the worker is free and a
    fine one when no request came for `debounce` seconds after it. `update(cables, level)` does the work
    ("coarse" or "fine"). Without a thread (`threaded=False`) a request makes the coarse mesh at once
    and `settle()` the fine one."""

    def __init__(self, update: Callable[[np.ndarray, str], Any], debounce: float, threaded: bool = True):
        self.update, self.debounce, self.threaded = update, float(debounce), threaded
        self._cond = threading.Condition()
        self._pending: np.ndarray | None = None
        self._fine: np.ndarray | None = None
        self._busy = False
        self._stop = False
        self.errors: list[str] = []
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._loop, name="softnerf-view-mesh", daemon=True)
            self._thread.start()

    def request(self, cables: np.ndarray) -> None:
        cables = np.array(cables, dtype=np.float64)
        if not self.threaded:
            self._run(cables, "coarse")
            self._fine = cables
            return
        with self._cond:
            self._pending = cables
            self._cond.notify_all()

    def settle(self, timeout: float = 60.0) -> bool:
        """Wait until the fine mesh of the last request is shown (False on timeout)."""
        if not self.threaded:
            if self._fine is not None:
                cables, self._fine = self._fine, None
                self._run(cables, "fine")
            return True
        with self._cond:
            return self._cond.wait_for(lambda: self._pending is None and not self._busy, timeout)

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _run(self, cables: np.ndarray, level: str) -> None:
        try:
            self.update(cables, level)
        except Exception as exc:  # the page shows it; the viewer keeps running
            self.errors.append(f"{level} mesh: {exc}")
            traceback.print_exc(file=sys.stderr)

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._stop)
                if self._stop:
                    return
                cables, self._pending = self._pending, None
                self._busy = True
            self._run(cables, "coarse")
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._stop, self.debounce)
                if self._pending is not None or self._stop:
                    self._busy = False
                    continue
            self._run(cables, "fine")
            with self._cond:
                self._busy = False
                self._cond.notify_all()


class TaskRunner:
    """One background job at a time (render, plan, damage, reload); inline without a thread."""

    def __init__(self, threaded: bool = True) -> None:
        self.threaded = threaded
        self.running: str | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def submit(self, name: str, job: Callable[[], Any], on_error: Callable[[str], None]) -> bool:
        """Start `job` unless another is running (then False)."""
        with self._lock:
            if self.running is not None:
                return False
            self.running = name

        def work() -> None:
            try:
                job()
            except Exception as exc:
                traceback.print_exc(file=sys.stderr)
                on_error(f"{name}: {exc}")
            finally:
                self.running = None

        if self.threaded:
            self._thread = threading.Thread(target=work, name=f"softnerf-view-{name}", daemon=True)
            self._thread.start()
        else:
            work()
        return True

    def wait(self, timeout: float = 120.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout)


# -- the app ---------------------------------------------------------------------------------------
class ViewerApp:
    """The viewer on a `UI`: `build()` lays out the page and the scene; the `on_*` methods are the
    controls' callbacks, the rest are the jobs they start (each callable directly).

    Args:
        ui: the page (`ViserUI`, or `RecordingUI` without a browser).
        model: the self-model (`SelfModel`, or an object with its public API).
        dataset: its dataset (frusta, model views, plan targets), or None.
        robot: the simulated robot (`TrunkSpec`) for the ground truth, or None.
        run: the run folder (for reloading), or None.
        settings: resolutions, debounce, planner settings.
        threaded: run meshes and jobs on background threads (False: inline, for tests).
        data_roots: the folders below which the damage box loads datasets (default:
            `default_data_roots(run, dataset)`; none without a run or dataset).
    """

    def __init__(
        self,
        ui: UI,
        model: Any,
        dataset: Dataset | None = None,
        robot: TrunkSpec | None = None,
        run: str | Path | None = None,
        settings: ViewerSettings | None = None,
        threaded: bool = True,
        device: str = "auto",
        data_roots: list[str | Path] | None = None,
    ) -> None:
        self.ui, self.model, self.dataset, self.robot = ui, model, dataset, robot
        self.run = None if run is None else Path(run)
        self.settings = settings or ViewerSettings()
        self.device = device
        roots = default_data_roots(run, dataset) if data_roots is None else data_roots
        self.data_roots = [Path(r).resolve() for r in roots]
        self.lock = threading.RLock()
        names = list(dataset.cable_names) if dataset is not None else list(model.cable_names)
        if len(names) != model.num_cables:
            raise ValueError(f"cable names: {len(names)} for a model of {model.num_cables} cables")
        self.cable_names = names
        self.range = np.asarray(model.cable_length_range, dtype=np.float64).reshape(-1, 2)
        self.cables = self.range.mean(axis=1)
        self.config: int | None = None
        self.view: Any = None  # the frame shown in the model view
        self.show_truth = robot is not None
        self.side_by_side = False
        self.shown: dict[str, Any] = {}  # what the last mesh update showed
        self.history: list[dict[str, Any]] = []  # every mesh update's record
        self.last_plan: dict[str, Any] | None = None
        self.last_damage: Any = None
        self.checkpoint: Path | None = None
        self._reference: Any = None  # the reference error (a sum, or its (excess, missing) parts)
        self._shapes: OrderedDict[bytes, Any] = OrderedDict()
        self.controls: dict[str, Control] = {}
        self.sliders: list[Control] = []
        self.scheduler = MeshScheduler(self.update_mesh, self.settings.debounce, threaded)
        self.tasks = TaskRunner(threaded)

    @classmethod
    def open(
        cls,
        ui: UI,
        run: str | Path,
        data: str | Path | None = None,
        device: str = "auto",
        settings: ViewerSettings | None = None,
        threaded: bool = True,
        data_roots: list[str | Path] | None = None,
    ) -> ViewerApp:
        """The viewer of a run folder (or model .pt) and a dataset (`load_inputs`)."""
        inputs = load_inputs(run, data, device)
        return cls.from_inputs(ui, inputs, settings, threaded, data_roots)

    @classmethod
    def from_inputs(
        cls,
        ui: UI,
        inputs: dict[str, Any],
        settings: ViewerSettings | None = None,
        threaded: bool = True,
        data_roots: list[str | Path] | None = None,
    ) -> ViewerApp:
        """The viewer of what `load_inputs` read."""
        app = cls(
            ui, inputs["model"], inputs["dataset"], inputs["robot"], inputs["run"], settings, threaded,
            inputs["device"], data_roots,
        )  # fmt: skip
        app.checkpoint = inputs["checkpoint"]
        return app

    # -- layout -------------------------------------------------------------------------------------
    def build(self) -> None:
        """Lay out the page and the scene, and ask for the first mesh."""
        ui, s = self.ui, self.settings
        self.controls["header"] = ui.markdown(self._header())
        self.controls["status"] = ui.markdown("**Mesh:** computing the first mesh ...")
        with ui.folder("Cables (mm)"):
            for i, name in enumerate(self.cable_names):
                lo, hi = np.ceil(10000 * self.range[i, 0]) / 10, np.floor(10000 * self.range[i, 1]) / 10
                self.sliders.append(
                    ui.slider(
                        f"{name} (mm)",
                        lo,
                        hi,
                        0.1,
                        round(1000 * self.cables[i], 1),
                        lambda v, i=i: self.on_slider(i, v),
                    )  # fmt: skip
                )
        with ui.folder("Ground truth (simulator)"):
            if self.robot is None:
                ui.markdown("No robot.json with this dataset or run: no simulator to compare with.")
            else:
                self.controls["truth"] = ui.checkbox("show simulator body", True, self.on_truth_toggle)
                self.controls["side"] = ui.checkbox("side by side", False, self.on_side_toggle)
                self.controls["tip"] = ui.markdown("**Tip error:** -")
        if self.dataset is not None:
            with ui.folder("Dataset"):
                labels = self.config_labels()
                self.controls["config"] = ui.dropdown("configuration", labels, labels[0], self.on_config)
                ui.markdown(
                    f"Frusta: the configuration's {len(self.dataset.frames_of(self.config_id(labels[0])))} "
                    "cameras; green = train, magenta = test. Click one for the model view."
                )
            with ui.folder("Model view"):
                self.controls["camera"] = ui.dropdown("camera", ["-"], "-", self.on_camera)
                self.controls["render"] = ui.button("render this camera", lambda _: self.on_render())
                self.controls["view_image"] = ui.image(
                    "image | model mask | model depth | error map", np.zeros((32, 128, 3), np.uint8)
                )
                self.controls["view_text"] = ui.markdown("Choose a camera and render.")
        with ui.folder("Plan"):
            targets = [f"config {c}" for c in self._plan_configs()] + ["typed cables"]
            self.controls["target"] = ui.dropdown("target", targets, targets[0], lambda _: None)
            self.controls["typed"] = ui.text("typed cables (mm)", self._mm_text(self.cables))
            self.controls["plan"] = ui.button("plan", lambda _: self.on_plan())
            self.controls["to_plan"] = ui.button(
                "set sliders to the plan", lambda _: self.on_sliders_to_plan()
            )
            self.controls["plan_text"] = ui.markdown(
                f"Planner: {s.plan.samples} samples x {s.plan.rounds} rounds, {s.plan.refine_steps} "
                "refinement steps. Black: target centreline; yellow: the plan's predicted body; "
                "purple: its simulated result."
            )
        with ui.folder("Damage"):
            self.controls["damage_data"] = ui.text("dataset folder", "")
            self.controls["damage"] = ui.button("detect damage", lambda _: self.on_damage())
            roots = " or ".join(f"`{r}`" for r in self.data_roots) or "none (no run or dataset)"
            self.controls["damage_text"] = ui.markdown(
                f"Load a second dataset of the robot: a folder below {roots} (`--data-root`)."
            )
        with ui.folder("Model"):
            self.controls["reload"] = ui.button("reload newest checkpoint", lambda _: self.on_reload())
            self.controls["reload_text"] = ui.markdown(self._checkpoint_text())
        ui.look_at(*self.home_view())
        if self.dataset is not None:
            self.select_config(self.config_id(self.controls["config"].value))
        else:
            self.scheduler.request(self.cables)

    def home_view(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, target) of the page's first view: the scene box's centre, seen from the side (-Y)
        and above, from 1.5 box sizes away (inside a dataset's camera ring, which then frames the view)."""
        box = np.asarray(self.model.scene_box, dtype=np.float64)
        centre = box.mean(axis=0)
        direction = np.array([0.2, -1.0, 0.45])
        return centre + 1.5 * float(np.max(box[1] - box[0])) * direction / np.linalg.norm(direction), centre

    def _header(self) -> str:
        cfg = self.model.config
        run = f"`{self.run}`" if self.run is not None else "in memory"
        data = f" · data `{self.dataset.root}`" if self.dataset is not None else ""
        return (
            f"**SoftNeRF** · run {run}{data} · {getattr(self.model, 'method', '?')} "
            f"({getattr(cfg, 'preset', '?')}) · {self.model.num_cables} cables"
        )

    def _checkpoint_text(self) -> str:
        if self.checkpoint is None:
            return "Model given in memory."
        when = time.strftime("%H:%M:%S", time.localtime(self.checkpoint.stat().st_mtime))
        return f"Checkpoint `{self.checkpoint}` (written {when})."

    @staticmethod
    def _mm_text(cables: np.ndarray) -> str:
        return ", ".join(f"{1000 * c:.1f}" for c in cables)

    def config_labels(self) -> list[str]:
        """Dropdown labels of the dataset's configurations, test first: "test c004"."""
        assert self.dataset is not None
        split_of = {f.config: f.split for f in self.dataset.frames}
        order = {"test": 0, "val": 1, "train": 2}
        ids = sorted(split_of, key=lambda c: (order.get(split_of[c], 3), c))
        return [f"{split_of[c]} c{c:03d}" for c in ids]

    @staticmethod
    def config_id(label: str) -> int:
        return int(label.split("c")[-1])

    def _plan_configs(self) -> list[int]:
        if self.dataset is None:
            return []
        test = list(self.dataset.configs("test"))
        return test or list(self.dataset.configs())

    # -- callbacks ----------------------------------------------------------------------------------
    def on_slider(self, i: int, value_mm: float) -> None:
        with self.lock:
            self.cables = self.cables.copy()
            self.cables[i] = float(value_mm) / 1000.0
            cables = self.cables.copy()
        self.scheduler.request(cables)

    def on_truth_toggle(self, flag: bool) -> None:
        self.show_truth = bool(flag)
        self.ui.set_visible("/truth", self.show_truth)

    def on_side_toggle(self, flag: bool) -> None:
        self.side_by_side = bool(flag)
        self.scheduler.request(self.cables.copy())

    def on_config(self, label: str) -> None:
        self.select_config(self.config_id(label))

    def on_camera(self, label: str) -> None:
        frame = self._camera_frames().get(label)
        if frame is not None:
            self.view = frame

    def on_render(self) -> None:
        self._submit("render", self.render_view, "view_text")

    def on_plan(self) -> None:
        self._submit("plan", self.run_plan, "plan_text")

    def on_sliders_to_plan(self) -> None:
        if self.last_plan is not None:
            self.set_cables(np.asarray(self.last_plan["cable_lengths"]))

    def on_damage(self) -> None:
        path = str(self.controls["damage_data"].value).strip()
        if not path:
            self.controls["damage_text"].set("Type a dataset folder first.")
            return
        self._submit("damage", lambda: self.run_damage(path), "damage_text")

    def on_reload(self) -> None:
        self._submit("reload", self.reload, "reload_text")

    def _submit(self, name: str, job: Callable[[], Any], text: str) -> None:
        out = self.controls[text]
        running = self.tasks.running
        if not self.tasks.submit(name, job, lambda msg: out.set(f"**Error** in {msg}")):
            out.set(f"Busy with {running}; try again when it is done.")
            return
        if self.tasks.threaded and self.tasks.running == name:
            out.set(f"Running {name} ...")

    # -- state changes --------------------------------------------------------------------------------
    def set_cables(self, cables: np.ndarray) -> None:
        """Move the sliders to `cables` (metres; clipped to the model's range) and update the mesh once."""
        cables = np.clip(np.asarray(cables, dtype=np.float64), self.range[:, 0], self.range[:, 1])
        if cables.shape != (self.model.num_cables,):
            raise ValueError(f"cables: expected {self.model.num_cables} values, got {cables.shape}")
        with self.lock:
            self.cables = cables.copy()
        for slider, c in zip(self.sliders, cables):
            slider.set(round(1000 * float(c), 1))
        self.scheduler.request(cables)

    def select_config(self, config: int) -> None:
        """Show configuration `config`'s cameras (frusta with images) and set the sliders to its cables."""
        assert self.dataset is not None
        frames = self.dataset.frames_of(config)
        if not frames:
            raise ValueError(f"{self.dataset.root}: no configuration {config}")
        self.config = config
        self.ui.remove("/cameras")
        s = self.settings
        for f in frames:
            cam = f.camera
            img = self.dataset.load_image(f)
            h = max(1, round(img.shape[0] * s.thumbnail / img.shape[1]))
            self.ui.frustum(
                f"/cameras/{f.split}/f{f.index:05d}", opencv_pose(cam.c2w), vertical_fov(cam),
                cam.width / cam.height, s.frustum_scale, SPLIT_COLORS.get(f.split, (120, 120, 120)),
                image=resize(img, s.thumbnail, h), on_click=lambda f=f: self.pick_view(f),
            )  # fmt: skip
        labels = list(self._camera_frames())
        if "camera" in self.controls:
            self.ui.set_options(self.controls["camera"], labels, labels[0])
        self.view = frames[0]
        self.set_cables(frames[0].cable_lengths)

    def _camera_frames(self) -> dict[str, Any]:
        if self.dataset is None or self.config is None:
            return {}
        frames = self.dataset.frames_of(self.config)
        return {f"view {k} ({f.split}, frame {f.index})": f for k, f in enumerate(frames)}

    def pick_view(self, frame: Any) -> None:
        """A frustum clicked: that camera in the model view, rendered."""
        self.view = frame
        for label, f in self._camera_frames().items():
            if f is frame and "camera" in self.controls:
                self.controls["camera"].set(label)
        self.on_render()

    # -- jobs -----------------------------------------------------------------------------------------
    def truth_shape(self, cables: np.ndarray) -> Any:
        """The simulator's shape (softnerf.robot.RobotShape) for `cables`, cached."""
        key = np.round(np.asarray(cables, dtype=np.float64), 7).tobytes()
        with self.lock:
            if key in self._shapes:
                self._shapes.move_to_end(key)
                return self._shapes[key]
        shape = simulate_shape(self.robot, np.asarray(cables, dtype=np.float64))
        with self.lock:
            self._shapes[key] = shape
            while len(self._shapes) > 64:
                self._shapes.popitem(last=False)
        return shape

    def update_mesh(self, cables: np.ndarray, level: str = "fine") -> dict[str, Any]:
        """Mesh the model at `cables` at the coarse or fine resolution and show it, with the simulator's
        body and the tip error where there is a robot. Returns the update's record (also `self.shown`)."""
        res = self.settings.coarse if level == "coarse" else self.settings.fine
        t0 = time.perf_counter()
        with self.lock:
            model = self.model
        mesh = model.mesh(np.asarray(cables), resolution=res)
        t1 = time.perf_counter()
        record: dict[str, Any] = {
            "level": level, "resolution": res, "cables": np.asarray(cables).tolist(),
            "faces": len(mesh.faces), "seconds_mesh": t1 - t0,
        }  # fmt: skip
        if len(mesh.faces):
            self.ui.mesh("/model/mesh", mesh.vertices, mesh.faces, MODEL_COLOR)
        else:
            self.ui.remove("/model")
        if self.robot is not None:
            shape = self.truth_shape(cables)
            offset = np.array([0.0, self.settings.side_offset if self.side_by_side else 0.0, 0.0])
            truth = shape.mesh
            self.ui.mesh(
                "/truth/mesh", truth.vertices, truth.faces, TRUTH_COLOR,
                opacity=None if self.side_by_side else 0.45, visible=self.show_truth, position=tuple(offset),
            )  # fmt: skip
            tip_t = body_tip(truth)
            tip_m = body_tip(largest_piece(mesh)) if len(mesh.faces) else None
            self.ui.sphere("/truth/tip", tip_t + offset, 0.003, TRUTH_COLOR)
            self.ui.set_visible("/truth", self.show_truth)
            if tip_m is not None:
                self.ui.sphere("/model/tip", tip_m, 0.003, MODEL_COLOR)
                record["tip_error_mm"] = float(1000 * np.linalg.norm(tip_m - tip_t))
            record["seconds_truth"] = time.perf_counter() - t1
            tip = record.get("tip_error_mm")
            self.controls["tip"].set(
                "**Tip error:** no predicted surface" if tip is None else
                f"**Tip error:** {tip:.1f} mm (model vs simulator, on the {res}³ mesh)"
            )  # fmt: skip
        record["seconds_total"] = time.perf_counter() - t0
        what = "coarse, while dragging" if level == "coarse" else "fine, sliders at rest"
        self.controls["status"].set(
            f"**Mesh:** {res}³ ({what}) · {record['faces']} faces · {record['seconds_total']:.2f} s"
            + ("" if record["faces"] else " · **the model predicts no surface here**")
        )
        self.shown = record
        self.history.append(record)
        return record

    def render_view(self, frame: Any = None) -> dict[str, Any]:
        """The model view of `frame` (default: the chosen camera) at the sliders' cables: its image,
        the model's mask and depth (the camera scaled to `render_size`), the error map; shown as one
        image. Returns {"mask_iou", "mask_mse", "error_map" (h, w), "image" (composite), ...}."""
        assert self.dataset is not None
        frame = frame if frame is not None else self.view
        if frame is None:
            raise ValueError("no camera chosen")
        with self.lock:
            model, cables = self.model, self.cables.copy()
        cam = scaled_camera(frame.camera, self.settings.render_size)
        out = model.render(cam, cables, with_rgb=False)
        pred = np.clip(np.asarray(out["mask"], dtype=np.float64), 0, 1)
        depth = np.asarray(out["depth"], dtype=np.float64)
        img_full = self.dataset.load_image(frame)
        mask_full = self.dataset.load_mask(frame)
        w, h = cam.width, cam.height
        img = resize(img_full, w, h)
        gt = resize((255 * mask_full).astype(np.uint8), w, h, nearest=True) > 127
        n = int(getattr(getattr(model.config, "train", None), "error_downsample", 20))
        err = error_map(model, frame.camera, cables, mask_full, n)
        err_img = resize(heat(err), w, h, nearest=True)
        hit = pred > 0.5
        d = np.zeros((h, w))
        if hit.any():
            lo, hi = np.percentile(depth[hit], [1, 99])
            d[hit] = 1.0 - 0.8 * np.clip((depth[hit] - lo) / max(hi - lo, 1e-6), 0, 1)
        depth_img = (255 * np.repeat(d[..., None], 3, axis=2)).astype(np.uint8)
        mask_img = (255 * np.repeat(pred[..., None], 3, axis=2)).astype(np.uint8)
        sep = np.full((h, 2, 3), 255, np.uint8)
        composite = np.concatenate([img, sep, mask_img, sep, depth_img, sep, err_img], axis=1)
        self.controls["view_image"].set(composite)
        m = mask_metrics(pred, gt)
        same = np.allclose(cables, frame.cable_lengths, atol=5e-5)
        self.controls["view_text"].set(
            f"Frame {frame.index} (config {frame.config}, {frame.split}) at {w}×{h} px: mask IoU "
            f"{m['mask_iou']:.1f} %, mask MSE {m['mask_mse']:.4f}. Error map at N = {n}: mean "
            f"{err.mean():.3f}, max {err.max():.2f}."
            + ("" if same else " **The sliders differ from this image's cables.**")
        )
        return {**m, "error_map": err, "image": composite, "downsample": n, "frame": frame.index}

    def plan_target(self, label: str, typed: str) -> tuple[np.ndarray, str, np.ndarray | None]:
        """(target centreline (K, 3), description, the target's cable lengths or None) of a plan target:
        "config N" (its stored centreline, else simulated) or "typed cables" (simulated; without a robot,
        the model's own predicted shape)."""
        if label.startswith("config "):
            assert self.dataset is not None
            config = int(label.split()[1])
            cables = np.asarray(self.dataset.configs()[config])
            stored = self.dataset.config_info(config).get("centerline")
            if stored is not None:
                return np.asarray(stored, dtype=np.float64), f"configuration {config}", cables
        else:
            cables = parse_cables_mm(typed, self.model.num_cables)
        if self.robot is not None:
            return simulate_shape(self.robot, cables).centerline, f"simulated shape of {label}", cables
        with self.lock:
            model = self.model
        centerline = predicted_centerline(model, cables)
        if centerline is None:
            raise ValueError("the model predicts no surface for these cables: no target")
        return centerline, f"the model's predicted shape of {label} (no simulator)", cables

    def run_plan(self, label: str | None = None, typed: str | None = None) -> dict[str, Any]:
        """Plan for the chosen target and show target, predicted body and simulated result."""
        label = label if label is not None else str(self.controls["target"].value)
        typed = typed if typed is not None else str(self.controls["typed"].value)
        target, what, target_cables = self.plan_target(label, typed)
        with self.lock:
            model = self.model
        simulator = Simulator(self.robot) if self.robot is not None else None
        result, report = plan_and_check(model, target, simulator, self.settings.plan)
        planned = np.asarray(result.cable_lengths, dtype=np.float64)
        self.ui.remove("/plan")
        self.ui.polyline("/plan/target", target, TARGET_COLOR, width=4.0)
        body = model.mesh(planned, resolution=max(self.settings.coarse, 96))
        if len(body.faces):
            self.ui.mesh("/plan/predicted", body.vertices, body.faces, PLAN_COLOR, opacity=0.6)
        if self.robot is not None:
            sim = self.truth_shape(planned).mesh
            self.ui.mesh("/plan/simulated", sim.vertices, sim.faces, PLAN_SIM_COLOR, opacity=0.6)
        text = (
            f"Target: {what}. Plan: {self._mm_text(planned)} mm in {result.seconds:.1f} s; score "
            f"{1000 * result.score:.2f} mm, all target points inside: {result.inside}."
        )
        if "tip_error_mm" in report:
            text += (
                f" Simulated: tip error **{report['tip_error_mm']:.1f} mm**, centreline mean "
                f"{report['mean_centerline_error_mm']:.1f} / max {report['max_centerline_error_mm']:.1f} mm."
            )
        if target_cables is not None:
            text += f" Target cables: {self._mm_text(target_cables)} mm."
        self.controls["plan_text"].set(text)
        self.last_plan = {**report, "cable_lengths": planned.tolist(), "target": target}
        return self.last_plan

    def reference_error(self) -> tuple[Any, str]:
        """The damage check's reference: stored in the model, else computed once on the run's dataset."""
        with self.lock:
            model = self.model
        stored = stored_reference(model, "point")
        if stored is not None:
            return None, "model.meta"
        if self._reference is not None:
            return self._reference, "the run's dataset"
        if self.dataset is None:
            raise ValueError(
                "no reference error: the model stores none and no original dataset is open (--data)"
            )
        return self.dataset, "the run's dataset"

    def dataset_path(self, text: str | Path) -> Path:
        """A dataset folder typed on the page, resolved (symlinks followed), if it lies below one of
        `data_roots`; a relative path is taken from each root in turn.

        Raises:
            ValueError: outside every root, with one message whatever the path: it never says whether
                a path outside the roots exists.
        """
        inside = []
        for root in self.data_roots:
            try:
                path = (root / text).resolve()  # an absolute `text` replaces the root
            except (OSError, RuntimeError, ValueError):  # a symlink loop, a NUL byte
                continue
            if path.is_relative_to(root):
                inside.append(path)
        if not inside:
            roots = " or ".join(str(r) for r in self.data_roots) or "none"
            raise ValueError(f"the dataset folder must lie below the data root ({roots}; --data-root)")
        return next((p for p in inside if p.is_dir()), inside[0])

    def run_damage(self, path: str | Path) -> Any:
        """The model's per-view mask error on the dataset at `path` (below a data root: `dataset_path`)
        and the detection verdict (`detect`, "point" measure); the views are drawn as frusta coloured by
        their error (green: as on the original data, red: at the damage threshold or above). The renders
        `detect` makes are kept (`CachedRenders`), so the per-view errors cost nothing more."""
        path = self.dataset_path(path)
        with self.lock:
            model = self.model
        data = open_dataset(path, model.num_cables, self.run or "the model")
        s = self.settings
        cached = CachedRenders(model)
        reference, source = self.reference_error()
        report = detect(
            cached, data, reference=reference, views=s.damage_views, max_configs=s.damage_configs,
            mesh_configs=0,
        )  # fmt: skip
        if source == "the run's dataset":
            self._reference = report.reference_parts or report.reference_error
        frames = select_frames(data, None, s.damage_views, s.damage_configs)  # the frames `detect` used
        errors = mask_errors(cached, data, frames, parts=True)  # (excess, missing) per image
        per_frame, seen = [], {c: 0 for c in errors}
        for f in frames:
            per_frame.append((f, errors[int(f.config)][seen[int(f.config)]]))
            seen[int(f.config)] += 1
        views: dict[bytes, list[tuple[Any, tuple[float, float]]]] = {}
        for f, e in per_frame:
            views.setdefault(np.round(f.camera.c2w, 4).tobytes(), []).append((f, e))
        self.ui.remove("/damage")
        rows = []
        for k, group in enumerate(views.values()):
            f0 = group[0][0]
            excess, missing = np.mean([e for _, e in group], axis=0)
            ratio = damage_ratio(excess, missing, report.reference_error, report.reference_parts)
            cam = f0.camera
            self.ui.frustum(
                f"/damage/view{k:03d}", opencv_pose(cam.c2w), vertical_fov(cam), cam.width / cam.height,
                s.frustum_scale * 1.3, error_color(ratio, report.threshold),
            )  # fmt: skip
            rows.append((ratio, float(excess + missing), k, len(group)))
        verdict = "**DAMAGE DETECTED**" if report.damaged else "**no damage detected**"
        lines = [
            f"{verdict}: ratio {report.ratio:.2f} (threshold {report.threshold:.2f}); mask MSE "
            f"{report.new_error:.5f} on {report.frames} images vs reference {report.reference_error:.5f} "
            f"({report.reference_source}). Frusta: the views by the same ratio, green (as on the original "
            "data) to red (at the threshold).",
            "",
            "| view | images | mask MSE | ratio |",
            "|---|---|---|---|",
        ]
        lines += [f"| {k} | {n} | {e:.5f} | {r:.2f} |" for r, e, k, n in sorted(rows, reverse=True)[:12]]
        self.controls["damage_text"].set("\n".join(lines))
        self.last_damage = report
        self.damage_views = [{"view": k, "images": n, "mask_mse": e, "ratio": r} for r, e, k, n in rows]
        return report

    def reload(self) -> Path:
        """Load the newest checkpoint of the run and show it."""
        if self.run is None:
            raise ValueError("no run folder to reload from")
        path = newest_checkpoint(self.run)
        model = SelfModel.load(path, device=self.device)
        if model.num_cables != self.model.num_cables:
            raise ValueError(f"{path}: {model.num_cables} cables, the viewer shows {self.model.num_cables}")
        with self.lock:
            self.model = model
            self.checkpoint = path
            self._reference = None
        self.controls["reload_text"].set(self._checkpoint_text())
        self.controls["header"].set(self._header())
        self.scheduler.request(self.cables.copy())
        return path

    def close(self) -> None:
        self.scheduler.close()
        self.ui.close()
