"""CLI commands of the evaluation stage: `softnerf eval`, `softnerf mesh`, `softnerf render` and
`softnerf bench`."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import tyro


def _check_run(run: Path) -> None:
    if not Path(run).exists():
        raise FileNotFoundError(f"{run}: run folder not found")


def evaluate(
    run: Path,
    data: Path,
    split: str = "test",
    resolution: int = 256,
    out: Path | None = None,
    views: int | None = None,
    device: str = "auto",
) -> None:
    """3D metrics (Table I: Accuracy, Completeness, Completion ratio, Chamfer-L1, F-score) and 2D mask
    metrics of a trained model on a dataset split; writes OUT/metrics.json and the predicted meshes.

    Args:
        run: the trained model's run folder.
        data: the dataset folder (transforms.json, masks/, meshes/).
        split: the split to evaluate ("test" or "train").
        resolution: grid points per axis of the predicted meshes.
        out: output folder (default: RUN/eval_SPLIT).
        views: render at most this many views per configuration for the mask metrics (default: all;
            0: 3D metrics only).
        device: "auto", "cpu" or "cuda".
    """
    from softnerf.data import load_dataset
    from softnerf.eval.evaluate import evaluate as evaluate_model
    from softnerf.model import SelfModel

    _check_run(run)
    if not Path(data).exists():
        raise FileNotFoundError(f"{data}: dataset folder not found")
    if resolution < 2:
        raise ValueError(f"--resolution: need at least 2, got {resolution}")
    model = SelfModel.load(run, device=device)
    dataset = load_dataset(data)
    target = Path(out) if out is not None else Path(run) / f"eval_{split}"
    evaluate_model(model, dataset, split=split, resolution=resolution, out=target, views=views)
    print(f"wrote {target / 'metrics.json'}")


def mesh(
    run: Path, cables: tuple[float, ...], out: Path, resolution: int = 256, device: str = "auto"
) -> None:
    """Export the model's predicted surface for given cable lengths as a .ply mesh (metres).

    Args:
        run: the trained model's run folder.
        cables: cable lengths in metres, one per cable.
        out: the .ply file to write.
        resolution: grid points per axis of the marching-cubes grid.
        device: "auto", "cpu" or "cuda".
    """
    from softnerf.model import SelfModel
    from softnerf.utils import atomic_write

    _check_run(run)
    out = Path(out)
    if out.suffix.lower() != ".ply":
        raise ValueError(f"--out: expected a .ply file name, got {out}")
    if not cables:
        raise ValueError("--cables: give one length per cable (metres)")
    if resolution < 2:
        raise ValueError(f"--resolution: need at least 2, got {resolution}")
    model = SelfModel.load(run, device=device)
    surface = model.mesh(np.asarray(cables, dtype=np.float64), resolution=resolution)
    if surface is None or len(surface.faces) == 0:
        raise ValueError(
            f"--cables {list(cables)}: the model predicts no surface in its bounds; nothing written"
        )
    atomic_write(out, lambda p: surface.export(p, file_type="ply"))
    print(f"wrote {out} ({len(surface.vertices)} vertices, {len(surface.faces)} faces)")


def render(
    run: Path,
    data: Path,
    out: Path,
    frame: int = 0,
    cables: tuple[float, ...] | None = None,
    what: Literal["rgb", "mask", "depth"] = "rgb",
    width: int | None = None,
    compare: bool = False,
    device: str = "auto",
) -> None:
    """Render the model's image from the camera of a dataset frame, for given cable lengths.

    Args:
        run: the trained model's run folder (or a model .pt file).
        data: the dataset folder whose frame gives the camera.
        out: the .png file to write.
        frame: index of the frame in the dataset's transforms.json (its camera; and its cable lengths
            when --cables is not given).
        cables: cable lengths in metres, one per cable (default: the frame's).
        what: rgb (colour), mask (accumulated opacity) or depth (colour-mapped where the mask > 0.5).
        width: render at this image width, intrinsics scaled (default: the frame's).
        compare: put the frame's own image (or mask for --what mask) on the left.
        device: "auto", "cpu" or "cuda".
    """
    from softnerf.data import load_dataset
    from softnerf.eval.plots import model_image, save_png, scaled_camera, side_by_side
    from softnerf.model import SelfModel

    _check_run(run)
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"--out: expected a .png file name, got {out}")
    if not Path(data).exists():
        raise FileNotFoundError(f"{data}: dataset folder not found")
    dataset = load_dataset(data)
    if not 0 <= frame < len(dataset.frames):
        raise ValueError(
            f"--frame: {data}/transforms.json has frames 0..{len(dataset.frames) - 1}, got {frame}"
        )
    if width is not None and width < 1:
        raise ValueError(f"--width: must be positive, got {width}")
    f = dataset.frames[frame]
    model = SelfModel.load(run, device=device)
    lengths = np.asarray(f.cable_lengths if cables is None else cables, dtype=np.float64)
    if lengths.shape != (model.num_cables,):
        raise ValueError(f"--cables: the model has {model.num_cables} cables, got {len(lengths)} values")
    camera = f.camera if width is None else scaled_camera(f.camera, width)
    image = model_image(model.render(camera, lengths), what)
    if compare:
        if what == "mask":
            ref = np.where(dataset.load_mask(f), 255, 0).astype(np.uint8)
        else:
            ref = dataset.load_image(f)
        if ref.shape[:2] != image.shape[:2]:
            from PIL import Image

            ref = np.asarray(Image.fromarray(ref).resize((image.shape[1], image.shape[0]), Image.NEAREST))
        image = side_by_side([ref, image])
    save_png(out, image)
    print(
        f"wrote {out} ({image.shape[1]} x {image.shape[0]}, {what}, cables {np.round(lengths, 5).tolist()})"
    )


def bench(
    name: tyro.conf.Positional[Literal["reproduce"]],
    data: Path,
    out: Path,
    budget: Literal["cpu", "paper", "tiny"] = "cpu",
    methods: tuple[Literal["trbst", "softnerf_no_error_guide", "softnerf"], ...] = (
        "trbst",
        "softnerf_no_error_guide",
        "softnerf",
    ),
    iters: int | None = None,
    eval_every: int | None = None,
    eval_configs: int | None = None,
    resolution: int | None = None,
    curve_resolution: int | None = None,
    views: int | None = None,
    threads: int | None = None,
    seed: int = 0,
    device: str = "auto",
    resume: bool = False,
    progress: bool = True,
) -> None:
    """Reproduction benchmarks. `reproduce`: Table II and Fig. 4: trains TRBST, SoftNeRF without
    error-guided sampling and SoftNeRF on one dataset with one budget, evaluates them on its test
    split and writes OUT/report.md (tables, figures, command, machine, times).

    Args:
        name: the benchmark: reproduce.
        data: a simulated dataset folder (`softnerf simulate`), with a test split.
        out: the output folder (new or empty, unless --resume).
        budget: tiny (seconds, tests), cpu (about 30 min on a 2-core CPU) or paper (the paper's 100k
            iterations, for a GPU).
        methods: the rows of Table II to run.
        iters: iterations per method (default: the budget's); the schedule is scaled to it.
        eval_every: iterations between the Fig. 4 evaluations (default: the budget's).
        eval_configs: test configurations of the Fig. 4 evaluations (default: the budget's).
        resolution: marching-cubes resolution of the final evaluation (default: the budget's).
        curve_resolution: marching-cubes resolution of the Fig. 4 evaluations (default: the budget's).
        views: views per test configuration for the mask metrics (default: the budget's).
        threads: torch CPU threads (default: the budget's; 0 = all cores).
        seed: seed of every method's initialisation and data order.
        device: "auto", "cpu" or "cuda".
        resume: keep the methods already finished in OUT (same options required), redo the rest.
        progress: show progress bars.
    """
    from softnerf.eval.reproduce import reproduce

    if name != "reproduce":
        raise ValueError(f"bench: unknown benchmark {name!r}; available: reproduce")
    results = reproduce(
        data,
        out,
        budget=budget,
        methods=methods,
        iters=iters,
        eval_every=eval_every,
        eval_configs=eval_configs,
        resolution=resolution,
        curve_resolution=curve_resolution,
        views=-1 if views is None else views,
        threads=threads,
        device=device,
        seed=seed,
        resume=resume,
        progress=progress,
    )
    print_summary(results)
    print(f"wrote {Path(out) / 'report.md'} ({results['total_seconds']:.0f} s)")


def print_summary(results: dict) -> None:
    """Print Table II (ours and the paper's rows) and the training times of a reproduction."""
    from softnerf.eval.report import TABLE_COLUMNS, table2_rows

    headers = ["method", "source"] + [h.split(" ↓")[0].split(" ↑")[0] for _, h, _ in TABLE_COLUMNS]
    rows = table2_rows(results)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    for method, rec in results["methods"].items():
        print(
            f"{method}: {rec['iterations']} iterations, train {rec['train_seconds']:.0f} s, "
            f"curve evals {rec['curve_eval_seconds']:.0f} s, final eval {rec['final_eval_seconds']:.0f} s"
        )
