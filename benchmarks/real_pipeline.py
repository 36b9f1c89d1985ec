"""The real-robot pipeline end to end on a simulated phone capture (the paper's Sec. III-E / Fig. 8).

Stages (each timed):
  1. capture: `simulate_capture`: A actuations, one hand-held video each (textured room, blur, H.264);
  2. import: `import_capture` (sharp frames, colour-key masks, pycolmap poses, normalisation), the last
     actuation held out; checked against the truth: registered frames, pose errors after a similarity
     alignment, mask IoU;
  3. a "true" dataset with the same images but the true cameras and exact masks (metres, the robot's
     frame);
  4. training (`--preset`, `--iters`): SoftNeRF and TRBST on the imported dataset, SoftNeRF on the true one;
  5. Fig. 8: mask MSE / IoU on the held-out actuation, against the exact masks (and, for the imported
     models, against the colour-keyed input masks), and pictures of predicted vs input masks;
  6. 3D (issue 17): each model meshed at the held-out actuation and at `--score-train` training ones,
     mapped into the capture's true frame (`softnerf.eval.truth_frame`: applied_transform inverted, then
     the similarity between COLMAP's cameras and the true ones) and scored against the true meshes with
     `softnerf eval`'s metrics; twice for the imported models: with that similarity's fitted scale, and
     with the import's metric scale (`--scale`) kept, only position and orientation aligned.

`--seed` seeds the capture (cable settings, paths, blur, texture) and every training (train.seed).

`--reuse` keeps what a killed run finished: a complete capture and import in --work are used as they are,
a training with a checkpoint resumes (`softnerf train --resume`), one with a model is loaded, and a
held-out evaluation already written (RUN/heldout_xN.npz) is read back; work/settings.json must show the
same capture and import settings, a loaded model the same config. The 3D scores are cached too
(RUN/truth3d_rR_nN.json). Reused stages have no time in times_s
(a model's train_seconds, its step time, survives resumes).

The paper's scale is `--actuations 21 --video-frames 88 --frames 22 --width 1024 --height 576` (hours on a
2-core CPU). Prints a table; writes JSON to --out and pictures to --pictures.

    python benchmarks/real_pipeline.py --actuations 6 --frames 10 --width 480 --height 270 --iters 600

The paper's data path of issue 17 (docs/results/real_pipeline/README.md):

    python benchmarks/real_pipeline.py --actuations 12 --video-frames 24 --frames 12 --width 480 \
        --height 270 --scale truth --first-octave 0 --iters 1000
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np


def _timed(label: str, times: dict[str, float]):
    class _T:
        def __enter__(self):
            self.t = time.perf_counter()
            print(f"[{label}] ...", flush=True)

        def __exit__(self, *exc):
            times[label] = round(time.perf_counter() - self.t, 1)
            print(f"[{label}] {times[label]} s", flush=True)

    return _T()


def true_dataset(imported: Path, capture: Path, out: Path) -> Path:
    """The imported dataset's frames with the true cameras (metres) and the exact masks."""
    from softnerf.data import DatasetWriter, load_dataset
    from softnerf.data.capture import load_capture_truth

    ds = load_dataset(imported)
    truth = load_capture_truth(capture)
    writer = DatasetWriter(
        out,
        cable_names=ds.cable_names,
        cable_length_range=ds.cable_length_range,
        scene_box=np.asarray(truth.data["scene_box"]),
        overwrite=True,
        meta={"source": "simulated capture, true poses and masks", "from": str(imported)},
    )
    with writer:
        for c in ds.configs():
            info = ds.config_info(c)
            for v, (frame, index) in enumerate(zip(ds.frames_of(c), info["frames"])):
                writer.add_frame(
                    camera=truth.camera(info["name"], int(index)),
                    cable_lengths=frame.cable_lengths,
                    config=c,
                    split=frame.split,
                    image=ds.load_image(frame),
                    mask=truth.mask(info["name"], int(index)),
                    view=v,
                    name=frame.image_path.stem,
                )
            writer.add_config(c, name=info["name"], frames=info["frames"])
    return out


def train(
    data: Path, out: Path, method: str, preset: str, iters: int | None, threads: int, reuse: bool,
    seed: int = 0,
) -> Any:  # fmt: skip
    from softnerf import SelfModel
    from softnerf.config import preset as make_preset
    from softnerf.train.trainer import train_run

    cfg = make_preset(preset)
    cfg.method = method
    if iters is not None:
        cfg.train.iters = iters
    cfg.train.threads = threads
    cfg.train.seed = seed
    if method == "trbst":
        # No training meshes on this path (a real robot has none) to calibrate TRBST's level on, which
        # would leave it at the fixed 0.5: the level comes from its own training signal, the masks.
        cfg.trbst.level_from = "masks"
    # Real captures: the background is a textured room the model does not hold; colour only on the robot.
    cfg.train.color_loss_in_mask_only = True
    if reuse and (out / "model.pt").exists():
        model = SelfModel.load(out)
        if model.config.to_dict() != cfg.to_dict():
            raise SystemExit(f"{out}: --reuse: the model there was trained with other settings")
        return model
    for stale in [*out.glob("heldout_x*.npz"), *out.glob("truth3d_*.json")]:  # of the model to change
        stale.unlink()
    if reuse and (out / "checkpoints" / "last.pt").exists():
        return train_run(data, out, cfg, device="auto", resume=True, progress=False)
    if out.exists():
        shutil.rmtree(out)
    return train_run(data, out, cfg, device="auto", progress=False)


CAPTURE_SETTINGS = (
    "actuations", "video_frames", "frames", "width", "height", "k1", "seed", "first_octave", "scale",
)  # fmt: skip


def known_distance(value: str, capture: Path, name: str) -> float | None:
    """--scale as metres: None for "none"; for "truth", the largest dimension of actuation `name`'s true
    mesh (what a tape measure on the real robot would give); otherwise the number given."""
    if value == "none":
        return None
    if value == "truth":
        import trimesh

        from softnerf.data.capture import load_capture_truth
        from softnerf.data.real.normalize import point_set_diameter

        mesh = trimesh.load(load_capture_truth(capture).mesh_path(name), force="mesh", process=False)
        return point_set_diameter(np.asarray(mesh.vertices))
    try:
        return float(value)
    except ValueError:
        raise SystemExit(f"--scale: expected none, truth or metres, got {value!r}") from None


def check_reuse(work: Path, args: argparse.Namespace) -> None:
    """--reuse only where work/settings.json shows the same capture and import settings."""
    path = work / "settings.json"
    if not path.exists():
        raise SystemExit(
            f"{path}: --reuse: missing, so the capture there cannot be checked; run without --reuse"
        )
    saved = json.loads(path.read_text())
    diff = [k for k in CAPTURE_SETTINGS if saved.get(k) != getattr(args, k)]
    if diff:
        raise SystemExit(f"{path}: --reuse: made with other settings ({', '.join(diff)})")


def scaled_camera(camera: Any, factor: int) -> Any:
    """The camera at 1/factor resolution whose pixel centres are the full-resolution pixel centres
    (factor * i + factor // 2), so that mask[factor // 2 :: factor, factor // 2 :: factor] is its truth."""
    from softnerf.data import Camera

    if factor == 1:
        return camera
    return Camera(
        c2w=camera.c2w, fx=camera.fx / factor, fy=camera.fy / factor, cx=(camera.cx - 0.5) / factor,
        cy=(camera.cy - 0.5) / factor, width=camera.width // factor, height=camera.height // factor,
    )  # fmt: skip


def held_out_masks(
    model: Any, data: Path, capture: Path, factor: int
) -> tuple[dict[str, float], list[tuple]]:
    """Mask metrics of `model` on the test frames of `data` at 1/factor resolution: against the exact
    masks and against the dataset's own (input) masks."""
    from softnerf.data import load_dataset
    from softnerf.data.capture import load_capture_truth
    from softnerf.eval.metrics import mask_metrics

    ds = load_dataset(data)
    truth = load_capture_truth(capture)
    exact, given, pictures = [], [], []
    sub = (slice(factor // 2, None, factor), slice(factor // 2, None, factor))
    for c in ds.configs("test"):
        info = ds.config_info(c)
        for frame, index in zip(ds.frames_of(c), info["frames"]):
            cam = scaled_camera(frame.camera, factor)
            pred = np.clip(model.render(cam, frame.cable_lengths, with_rgb=False)["mask"], 0, 1)
            true_mask = truth.mask(info["name"], int(index))[sub][: cam.height, : cam.width]
            input_mask = ds.load_mask(frame)[sub][: cam.height, : cam.width]
            exact.append(mask_metrics(pred, true_mask))
            given.append(mask_metrics(pred, input_mask))
            pictures.append(
                (ds.load_image(frame)[sub][: cam.height, : cam.width], input_mask, pred, true_mask)
            )
    mean = lambda rows, k: float(np.mean([r[k] for r in rows]))  # noqa: E731
    return {
        "mask_mse_vs_exact": mean(exact, "mask_mse"),
        "mask_iou_vs_exact": mean(exact, "mask_iou"),
        "mask_mse_vs_input": mean(given, "mask_mse"),
        "mask_iou_vs_input": mean(given, "mask_iou"),
        "views": len(exact),
        "resolution": [cam.width, cam.height],
    }, pictures


def save_heldout(path: Path, metrics: dict[str, Any], pictures: list[tuple]) -> None:
    """The held-out evaluation of one model (metrics and picture arrays), for `--reuse`."""
    arrays = {f"p{i}_{k}": a for i, row in enumerate(pictures) for k, a in enumerate(row)}
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, metrics=json.dumps(metrics), **arrays)
    os.replace(tmp, path)


def load_heldout(path: Path) -> tuple[dict[str, Any], list[tuple]]:
    with np.load(path) as z:
        metrics = json.loads(str(z["metrics"]))
        n = len({k.split("_")[0] for k in z.files if k.startswith("p")})
        return metrics, [tuple(z[f"p{i}_{k}"] for k in range(4)) for i in range(n)]


def picture_sheet(rows: dict[str, list[tuple]], path: Path, max_views: int = 4) -> None:
    """Per method one row: input image with the input mask's outline, then predicted masks (grey) with
    the exact mask's outline (red) for up to `max_views` held-out views."""
    import cv2
    from PIL import Image

    tiles_rows = []
    for name, pics in rows.items():
        picks = np.unique(np.linspace(0, len(pics) - 1, min(max_views, len(pics))).round().astype(int))
        tiles = []
        for k in picks:
            rgb, mask, pred, exact = pics[k]
            if not tiles:
                shown = rgb.copy()
                cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
                cv2.drawContours(shown, cs, -1, (255, 255, 0), 1)
                tiles.append(shown)
            grey = np.repeat((255 * pred).astype(np.uint8)[..., None], 3, axis=-1)
            cs, _ = cv2.findContours(exact.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(grey, cs, -1, (255, 0, 0), 1)
            cv2.putText(grey, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 0), 1)
            tiles.append(grey)
        tiles_rows.append(np.concatenate(tiles, axis=1))
    width = max(r.shape[1] for r in tiles_rows)
    sheet = np.concatenate(
        [np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in tiles_rows]
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(path)


class MeshCache:
    """A model whose meshes are made once per cable setting (the 3D stage scores each twice)."""

    def __init__(self, model: Any):
        self.model, self.meshes, self.seconds = model, {}, 0.0

    def mesh(self, cable_lengths: np.ndarray, resolution: int = 256) -> Any:
        key = (tuple(np.round(np.asarray(cable_lengths, dtype=np.float64), 9)), resolution)
        if key not in self.meshes:
            t = time.perf_counter()
            self.meshes[key] = self.model.mesh(cable_lengths, resolution=resolution)
            self.seconds += time.perf_counter() - t
        return self.meshes[key].copy()


def scored_configs(data: Path, n_train: int) -> dict[str, list[int]]:
    """The held-out configurations and `n_train` evenly spaced training ones."""
    from softnerf.data import load_dataset

    ds = load_dataset(data)
    train_ids = sorted(ds.configs("train"))
    picks = np.unique(np.linspace(0, len(train_ids) - 1, n_train).round().astype(int)) if n_train else []
    return {"held_out": sorted(ds.configs("test")), "train": [train_ids[i] for i in picks]}


def truth_3d(
    model: Any, data: Path, capture: Path, alignments: dict[str, Any], configs: dict[str, list[int]],
    resolution: int, n_points: int,
) -> dict[str, Any]:  # fmt: skip
    """3D metrics of `model` in the capture's true frame, per alignment and per group of configurations
    (`softnerf.eval.truth_frame.score_in_truth_frame`)."""
    from softnerf.data import load_dataset
    from softnerf.data.capture import load_capture_truth
    from softnerf.eval.truth_frame import score_in_truth_frame

    ds, truth, cached = load_dataset(data), load_capture_truth(capture), MeshCache(model)
    out: dict[str, Any] = {}
    for label, alignment in alignments.items():
        out[label] = {
            group: score_in_truth_frame(cached, ds, truth, alignment, ids, resolution, n_points)
            for group, ids in configs.items()
            if ids
        }
    out["mesh_seconds"] = round(cached.seconds, 1)
    return out


TABLE_3D = (
    ("chamfer_l1_cm", "Chamfer cm", "{:.3f}"), ("accuracy_cm", "Acc. cm", "{:.3f}"),
    ("completeness_cm", "Comp. cm", "{:.3f}"), ("completion_ratio_2cm", "ratio gt>p %", "{:.1f}"),
    ("completion_ratio_2cm_pred_to_gt", "ratio p>gt %", "{:.1f}"), ("fscore_1mm", "F@1mm", "{:.1f}"),
    ("fscore_2mm", "F@2mm", "{:.1f}"), ("fscore_5mm", "F@5mm", "{:.1f}"),
    ("tip_error_mm", "tip mm", "{:.1f}"),
)  # fmt: skip


def print_3d(results: dict[str, Any]) -> None:
    head = f"{'method':<14} {'alignment':<10} {'configs':<9}" + "".join(f" {h:>12}" for _, h, _ in TABLE_3D)
    print(head)
    for method, scores in results.items():
        for label, groups in scores.items():
            if label == "mesh_seconds":
                continue
            for group, res in groups.items():
                values = [(res["mean"].get(k), fmt) for k, _, fmt in TABLE_3D]  # None: inf in JSON
                cells = "".join(f" {'-' if v is None else fmt.format(v):>12}" for v, fmt in values)
                print(f"{method:<14} {label:<10} {group:<9}{cells}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actuations", type=int, default=6)
    ap.add_argument("--video-frames", type=int, default=36, help="frames per simulated video")
    ap.add_argument("--frames", type=int, default=12, help="frames kept per video by the importer")
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=270)
    ap.add_argument("--k1", type=float, default=0.0, help="radial distortion of the simulated phone")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--iters", type=int, default=None, help="training iterations (default: the preset's)")
    ap.add_argument("--methods", nargs="*", default=["softnerf", "trbst", "softnerf_true"])
    ap.add_argument("--eval-scale", type=int, default=4, help="render held-out masks at 1/N resolution")
    ap.add_argument("--mesh-resolution", type=int, default=256, help="marching-cubes grid of the 3D stage")
    ap.add_argument("--points", type=int, default=50_000, help="surface samples per mesh (3D stage)")
    ap.add_argument("--score-train", type=int, default=3, help="training actuations also scored in 3D")
    ap.add_argument(
        "--scale",
        default="none",
        help="the importer's known distance: none, truth (the first actuation's largest dimension, from "
        "its true mesh) or metres",
    )
    ap.add_argument("--first-octave", type=int, default=-1, help="SIFT first octave (0 = faster)")
    ap.add_argument("--threads", type=int, default=1, help="CPU threads for SfM and training")
    ap.add_argument(
        "--seed", type=int, default=0, help="the capture's seed (path, actuations, noise) and train.seed"
    )
    ap.add_argument("--reuse", action="store_true", help="keep a finished capture/import, resume trainings")
    ap.add_argument("--work", type=Path, default=Path("runs/real_pipeline"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/real_pipeline.json"))
    ap.add_argument("--pictures", type=Path, default=Path("docs/results/real_pipeline"))
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    # softnerf (and with it torch) is imported only now, so that the thread setting above takes effect.
    from softnerf.data import load_dataset
    from softnerf.data.capture import (
        CaptureSettings,
        HandheldPath,
        PhoneCamera,
        load_capture_truth,
        pose_errors,
        simulate_capture,
    )
    from softnerf.data.real.colmap import SfMOptions
    from softnerf.data.real.importer import ImportOptions, import_capture
    from softnerf.utils import write_json

    times: dict[str, float] = {}
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    capture = work / "capture"
    settings = CaptureSettings(
        actuations=args.actuations,
        path=HandheldPath(frames=args.video_frames),
        phone=PhoneCamera(width=args.width, height=args.height, k1=args.k1),
        seed=args.seed,
    )
    reuse = args.reuse  # turned off from the first stage that is computed again: later ones follow it
    if reuse and (capture / "cables.csv").exists():
        check_reuse(work, args)
        print(f"[capture] reused {capture}", flush=True)
    else:
        reuse = False
        (work / "settings.json").unlink(missing_ok=True)
        with _timed("capture", times):
            simulate_capture(capture, settings, overwrite=True, progress=False)
        (work / "settings.json").write_text(json.dumps({k: getattr(args, k) for k in CAPTURE_SETTINGS}))
    names = load_capture_truth(capture).names
    imported = work / "imported"
    scale = known_distance(args.scale, capture, names[0])
    options = ImportOptions(
        frames=args.frames,
        test_configs=(names[-1],),
        scale=scale,
        scale_config=names[0] if scale is not None else None,
        overwrite=True,
        sfm=SfMOptions(threads=args.threads, first_octave=args.first_octave),
    )
    if reuse and (imported / "transforms.json").exists():
        print(f"[import] reused {imported}", flush=True)
    else:
        reuse = False
        with _timed("import", times):
            import_capture(imported, capture / "cables.csv", capture / "videos", options)
    ds = load_dataset(imported)
    truth = load_capture_truth(capture)
    err = pose_errors(ds, truth)
    ious = []
    for c in ds.configs():
        info = ds.config_info(c)
        for frame, index in zip(ds.frames_of(c), info["frames"]):
            m, g = ds.load_mask(frame), truth.mask(info["name"], int(index))
            ious.append(float((m & g).sum() / max((m | g).sum(), 1)))
    poses_info = ds.meta["import"]["poses"]
    import_report = {
        "frames_kept": args.frames * args.actuations,
        "frames_registered": len(ds.frames),
        "rotation_error_deg": {"max": float(err.rotation_deg.max()), "mean": float(err.rotation_deg.mean())},
        "position_error_share_of_scene": {
            "max": float(err.position.max() / err.scene_size),
            "mean": float(err.position.mean() / err.scene_size),
        },
        "scene_size_m": err.scene_size,
        "known_distance_m": scale,
        "similarity_scale": err.scale,
        "mask_iou": {"mean": float(np.mean(ious)), "min": float(np.min(ious))},
        "sfm_seconds": poses_info.get("seconds"),
        "points3D": poses_info.get("points3D"),
        "reprojection_error_px": poses_info.get("mean_reprojection_error_px"),
    }
    print(json.dumps(import_report, indent=1))

    from softnerf.eval.truth_frame import TruthAlignment, truth_alignment

    alignments = {
        "similarity": truth_alignment(ds, truth),
        "metric": truth_alignment(ds, truth, metric=True),
    }
    import_report["truth_alignment"] = {k: a.summary() for k, a in alignments.items()}
    scored = scored_configs(imported, args.score_train)
    names_of = {g: [ds.config_info(c)["name"] for c in ids] for g, ids in scored.items()}
    results: dict[str, Any] = {}
    results_3d: dict[str, Any] = {}
    pictures: dict[str, list[tuple]] = {}
    true_data = None
    for method in args.methods:
        if method == "softnerf_true":
            if args.k1 != 0.0:
                raise SystemExit(
                    "softnerf_true needs --k1 0 (its images are the imported, undistorted frames)"
                )
            if true_data is None:
                true_data = work / "true"
                if not (reuse and (true_data / "transforms.json").exists()):
                    true_dataset(imported, capture, true_data)
            data, kind = true_data, "softnerf"
        else:
            data, kind = imported, method
        with _timed(f"train {method}", times):
            model = train(
                data, work / f"run_{method}", kind, args.preset, args.iters, args.threads, reuse, args.seed
            )
        cache = work / f"run_{method}" / f"heldout_x{args.eval_scale}.npz"
        if reuse and cache.exists():
            metrics, pics = load_heldout(cache)
            print(f"[eval {method}] reused {cache}", flush=True)
        else:
            with _timed(f"eval {method}", times):
                metrics, pics = held_out_masks(model, data, capture, args.eval_scale)
            save_heldout(cache, metrics, pics)
        metrics["train_seconds"] = model.meta.get("train_seconds")  # step time, also over resumes
        metrics["iterations"] = model.meta.get("iterations")
        results[method] = metrics
        pictures[method] = pics
        # 3D: the true-camera dataset is in the truth's frame already
        aligned = {"truth": TruthAlignment.identity()} if method == "softnerf_true" else alignments
        cache = work / f"run_{method}" / f"truth3d_r{args.mesh_resolution}_n{args.points}.json"
        if reuse and cache.exists():
            results_3d[method] = json.loads(cache.read_text())
            print(f"[3d {method}] reused {cache}", flush=True)
        else:
            with _timed(f"3d {method}", times):
                results_3d[method] = truth_3d(
                    model, data, capture, aligned, scored, args.mesh_resolution, args.points
                )
            write_json(cache, results_3d[method])

    if pictures:
        picture_sheet(pictures, args.pictures / "heldout_masks.png")
        from PIL import Image  # the importer's contact sheet of all frames, as a JPEG (a few MB in PNG)

        Image.open(imported / "masks_preview.png").convert("RGB").save(
            args.pictures / "input_masks.jpg", quality=85
        )
    print()
    head = ("method", "mask MSE (exact)", "IoU % (exact)", "mask MSE (input)", "train s")
    print(f"{head[0]:<16} {head[1]:>17} {head[2]:>14} {head[3]:>17} {head[4]:>8}")
    for method, m in results.items():
        mse_in = m["mask_mse_vs_input"] if method != "softnerf_true" else float("nan")
        print(f"{method:<16} {m['mask_mse_vs_exact']:>17.5f} {m['mask_iou_vs_exact']:>14.1f} {mse_in:>17.5f} "
              f"{m['train_seconds']:>8.0f}")  # fmt: skip
    print()
    print_3d(results_3d)
    doc = {
        "settings": vars(args)
        | {"work": str(args.work), "out": str(args.out), "pictures": str(args.pictures)},
        "times_s": times,
        "import": import_report,
        "held_out": results,
        "truth_3d": {"configs": names_of, "results": results_3d},
    }
    write_json(args.out, doc)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
