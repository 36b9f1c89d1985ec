"""The paper's damage experiment (Sec. III-C) on the simulator, end to end: detection on fresh data of
the intact trunk (must not be flagged) and on data of the trunk without its last discs (must be),
recovery on the damaged data, detection again, and the 3D metrics before and after recovery. Also the
`softnerf damage` command (detect, recover, scenario).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Literal

import tyro

from softnerf.data import load_dataset, simulate_dataset
from softnerf.model import SelfModel
from softnerf.robot import TrunkSpec
from softnerf.tasks.commands import check_run, run_dataset
from softnerf.tasks.damage import (
    DEFAULT_THRESHOLD,
    detect,
    heldout_split,
    model_downsample,
    recover,
    reference_error,
    shape_metrics,
    stored_reference,
)
from softnerf.utils import atomic_write_text, check_output_file, json_ready, write_json


def simulated_like(
    intact: Any, out: Path, damage: int, seed: int, sizes: dict[str, Any], progress: bool
) -> Any:
    """A dataset simulated with the intact dataset's settings (sizes overridable), reused if present."""
    if (out / "transforms.json").is_file():
        return load_dataset(out)
    sim = dict(intact.meta.get("simulation", {}))
    if sim.get("seed") is not None and int(sim["seed"]) == int(seed):
        raise ValueError(
            f"{intact.root / 'transforms.json'}: simulation.seed is {seed}, the seed asked for the new data: "
            "they would repeat the intact data's motions; pass another seed"
        )
    kw = {k: sim.get(k) for k in ("configs", "views", "resolution", "test_configs")}
    kw.update({k: v for k, v in sizes.items() if v is not None})
    if any(v is None for v in kw.values()):
        raise ValueError(
            f"{intact.root / 'transforms.json'}: simulation: missing (not a simulated dataset?); "
            "the scenario needs the settings that made it"
        )
    spec = None
    if intact.robot:
        spec = TrunkSpec.from_dict(intact.robot, source=str(intact.root / "robot.json")).intact()
    preset = str(sim.get("preset", "fast"))
    simulate_dataset(out, preset=preset, seed=seed, damage=damage, progress=progress, spec=spec, **kw)
    return load_dataset(out)


def run_scenario(
    run: str | Path,
    intact_data: str | Path,
    out: str | Path,
    damage: int = 2,
    iters: int = 5000,
    eval_every: int = 1000,
    threshold: float = DEFAULT_THRESHOLD,
    views: int | None = 4,
    max_configs: int | None = 32,
    configs: int | None = None,
    new_views: int | None = None,
    resolution: int | None = None,
    test_configs: int | None = None,
    seed: int = 1,
    downsample: int | None = None,
    mesh_configs: int = 3,
    mesh_resolution: int = 128,
    device: str = "auto",
    progress: bool = True,
) -> dict[str, Any]:
    """The paper's damage experiment on the simulator, end to end.

    With the model of the intact trunk (`run`, trained on `intact_data`): simulate fresh data of the
    intact trunk and data of the trunk without its last `damage` discs (out/data_fresh, out/data_damaged;
    the intact dataset's settings, new seed; reused if present), detect on both with the point measure
    (reference: the model's error on the intact training data) and with the block measure against the
    error stored at the end of training, recover on the damaged data (out/recovered), detect again with
    the recovered model on the damaged robot's held-out configurations, and report margins and the 3D
    metrics on those configurations before and after. Writes out/scenario.json and out/scenario.md.
    """
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = SelfModel.load(run, device=device)
    intact = load_dataset(intact_data)
    sizes = {"configs": configs, "views": new_views, "resolution": resolution, "test_configs": test_configs}
    fresh = simulated_like(intact, out / "data_fresh", 0, seed, sizes, progress)
    damaged = simulated_like(intact, out / "data_damaged", damage, seed, sizes, progress)

    ref_split = heldout_split(intact)
    ref_parts = reference_error(
        model, intact, ref_split, views, max_configs, "point", downsample, "range", progress, parts=True
    )
    ref = sum(ref_parts)
    kw: dict[str, Any] = dict(
        threshold=threshold, views=views, max_configs=max_configs, downsample=downsample, progress=progress
    )
    det_fresh = detect(model, fresh, reference=ref_parts, mesh_configs=0, **kw)
    det_damaged = detect(model, damaged, reference=ref_parts, mesh_configs=0, **kw)
    for d in (det_fresh, det_damaged):
        d.reference_source = f"computed: {intact.root} ({ref_split})"
    block: dict[str, Any] = {}
    stored = stored_reference(model, "block")
    if stored is not None:
        bkw = {**kw, "downsample": None}
        b_fresh = detect(model, fresh, reference=None, measure="block", mesh_configs=0, **bkw)
        b_damaged = detect(model, damaged, reference=None, measure="block", mesh_configs=0, **bkw)
        block = {
            "stored_reference_error": stored,
            "downsample": model_downsample(model),
            "fresh": {"error": b_fresh.new_error, "ratio": b_fresh.ratio, "flagged": b_fresh.damaged},
            "damaged": {"error": b_damaged.new_error, "ratio": b_damaged.ratio, "flagged": b_damaged.damaged},
        }

    test_ids = sorted(damaged.configs("test")) or sorted(damaged.configs())
    shape_ids = [c for c in test_ids if damaged.mesh_path(c) is not None][:mesh_configs]
    shape_before = shape_metrics(model, damaged, shape_ids, mesh_resolution) if shape_ids else {}

    rec = recover(
        model, damaged, out / "recovered", iters=iters, eval_every=eval_every, reference=ref,
        mesh_configs=min(2, mesh_configs), downsample=downsample, device=device, seed=seed, overwrite=True,
        progress=progress,
    )  # fmt: skip
    recovered = rec.model
    det_after = detect(
        recovered, damaged, reference=ref_parts, threshold=threshold, views=views, max_configs=max_configs,
        split="test", downsample=downsample, mesh_configs=0, progress=progress,
    )  # fmt: skip
    shape_after = shape_metrics(recovered, damaged, shape_ids, mesh_resolution) if shape_ids else {}

    report = {
        "run": str(run),
        "intact_data": str(intact.root),
        "damage": damage,
        "threshold": threshold,
        "measure": "point",
        "downsample": downsample,
        "reference_error": ref,
        "reference_parts": {"excess": ref_parts[0], "missing": ref_parts[1]},
        "reference_split": ref_split,
        "fresh": det_fresh.to_dict(),
        "damaged": det_damaged.to_dict(),
        "fresh_flagged": det_fresh.damaged,
        "damaged_flagged": det_damaged.damaged,
        "margin_damaged": det_damaged.ratio / threshold,
        "margin_fresh": threshold / det_fresh.ratio if det_fresh.ratio > 0 else math.inf,
        "block_measure": block,
        "recovery": rec.summary,
        "after_recovery": det_after.to_dict(),
        "shape_configs": shape_ids,
        "shape_before": shape_before.get("mean", {}),
        "shape_after": shape_after.get("mean", {}),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    report = json_ready(report)
    write_json(out / "scenario.json", report)
    atomic_write_text(out / "scenario.md", scenario_markdown(report))
    return report


def scenario_markdown(r: dict[str, Any]) -> str:
    """A short markdown summary of a `run_scenario` report."""

    def f(v: Any, fmt: str = "{:.5f}") -> str:
        return "-" if v is None else fmt.format(v)

    def parts(d: dict[str, Any]) -> str:
        return f"{f(d.get('excess_ratio'), '{:.2f}')} | {f(d.get('missing_ratio'), '{:.2f}')}"

    n = "auto (about 25 x 25 points per image)" if r["downsample"] is None else r["downsample"]
    rp = r.get("reference_parts") or {}
    lines = [
        f"# Damage scenario: {r['damage']} terminal discs removed",
        "",
        f"Model: `{r['run']}`; intact data: `{r['intact_data']}`.",
        f"Point measure, N = {n}. Reference: the model's error on the intact data's "
        f"{'held-out configurations' if r.get('reference_split') == 'test' else 'training views'}, "
        f"{f(r['reference_error'])} (excess {f(rp.get('excess'))}, missing {f(rp.get('missing'))}). "
        f"Damage is declared when the larger of the two parts' ratios exceeds {r['threshold']:.2f}.",
        "",
        "| data | mask MSE | excess ratio | missing ratio | ratio | flagged | margin |",
        "|---|---|---|---|---|---|---|",
        f"| fresh intact | {f(r['fresh']['new_error'])} | {parts(r['fresh'])} | "
        f"{f(r['fresh']['ratio'], '{:.2f}')} | {r['fresh_flagged']} | "
        f"{f(r['margin_fresh'], '{:.2f}')} (threshold / ratio) |",
        f"| damaged | {f(r['damaged']['new_error'])} | {parts(r['damaged'])} | "
        f"{f(r['damaged']['ratio'], '{:.2f}')} | {r['damaged_flagged']} | "
        f"{f(r['margin_damaged'], '{:.2f}')} (ratio / threshold) |",
        "| damaged, after recovery (held out) | "
        f"{f(r['after_recovery']['new_error'])} | {parts(r['after_recovery'])} | "
        f"{f(r['after_recovery']['ratio'], '{:.2f}')} | {r['after_recovery']['damaged']} | |",
    ]
    b = r.get("block_measure") or {}
    if b:
        lines += [
            "",
            f"Block measure at 1/{b['downsample']} against the error stored at the end of training "
            f"({f(b['stored_reference_error'])}): fresh ratio {f(b['fresh']['ratio'], '{:.2f}')} "
            f"(flagged {b['fresh']['flagged']}), damaged ratio {f(b['damaged']['ratio'], '{:.2f}')} "
            f"(flagged {b['damaged']['flagged']}).",
        ]
    rec = r["recovery"]
    lines += [
        "",
        f"Recovery: {rec['iterations']} iterations in {rec['train_seconds']} s; held-out mask MSE "
        f"{f(rec['before']['mask_mse'])} -> {f(rec['after']['mask_mse'])} "
        "(curve: recovered/curve.csv, recovered/curve.png).",
    ]
    if r["shape_before"]:
        lines += [
            "",
            f"3D metrics on the damaged robot's held-out configurations {r['shape_configs']}:",
            "",
            "| model | accuracy cm | completeness cm | completion ratio 2 cm % | chamfer cm | F@5mm % |",
            "|---|---|---|---|---|---|",
        ]
        for name, m in (("before recovery", r["shape_before"]), ("after recovery", r["shape_after"])):
            lines.append(
                f"| {name} | {f(m.get('accuracy_cm'), '{:.3f}')} | {f(m.get('completeness_cm'), '{:.3f}')} | "
                f"{f(m.get('completion_ratio_2cm'), '{:.1f}')} | {f(m.get('chamfer_l1_cm'), '{:.3f}')} | "
                f"{f(m.get('fscore_5mm'), '{:.1f}')} |"
            )
    return "\n".join(lines) + "\n"


def damage_command(
    action: tyro.conf.Positional[Literal["detect", "recover", "scenario"]],
    run: Path,
    data: Path,
    out: Path | None = None,
    iters: int = 5000,
    eval_every: int = 1000,
    threshold: float = DEFAULT_THRESHOLD,
    reference: Path | None = None,
    measure: Literal["point", "block"] = "point",
    downsample: int | None = None,
    views: int | None = 4,
    max_configs: int | None = 32,
    mesh_configs: int = 3,
    mesh_resolution: int = 128,
    command_mapping: Literal["range", "none"] = "range",
    damage_discs: int = 2,
    configs: int | None = None,
    resolution: int | None = None,
    seed: int = 1,
    overwrite: bool = False,
    device: str = "auto",
    progress: bool = True,
) -> None:
    """Damage detection and recovery (the self-model compared with new observations of the robot).

    detect: mask error of the model on the new data (--data) against its own error on its original
    data, verdict against --threshold; recover: keep training on the new data, writing OUT/model.pt and
    the held-out error curve OUT/curve.csv, OUT/curve.png; scenario: the paper's experiment on the
    simulator (--data is the intact dataset the run was trained on): simulate fresh intact data and
    data of the trunk without its last --damage-discs discs, detect, recover, report (OUT/scenario.md).

    Args:
        action: detect, recover or scenario.
        run: the trained model's run folder (or model .pt file).
        data: detect/recover: the new observations; scenario: the intact dataset of the run.
        out: detect: the report JSON (optional; refused if it exists, unless --overwrite); recover: the
            recovered run folder (required); scenario: its folder (default RUN/damage_scenario).
        iters: recovery iterations.
        eval_every: iterations between held-out evaluations during recovery.
        threshold: damage is declared when the ratio exceeds this: the larger of the excess and missing
            parts' ratios to the reference's, or the ratio of the sums where the reference has no parts
            (softnerf.tasks.damage.detection).
        reference: the original dataset to compute the model's reference error on, on its held-out
            configurations (its training views where it holds none out); default: the error stored in
            the model for this measure, else the run's own dataset, RUN/dataset.json.
        measure: point: the mask at every N-th pixel (sensitive); block: block averages at the
            training's 1/N, which can use the error stored at the end of training (coarse).
        downsample: N (default: point: about 25 x 25 points per image; block: the training's N).
        views: images per configuration used for detection (evenly spaced).
        max_configs: configurations used for detection, of the new and of the reference data (a seeded
            subset; None: all).
        mesh_configs: configurations with ground-truth meshes for the 3D metrics (0: none).
        mesh_resolution: grid points per axis of the predicted meshes.
        command_mapping: range: the new cable lengths are placed in the model's range by their position
            in the dataset's range (the same actuator command); none: taken as they are.
        damage_discs: scenario: terminal discs removed.
        configs: scenario: configurations of the simulated datasets (default: as the intact one).
        resolution: scenario: image size of the simulated datasets (default: as the intact one).
        seed: scenario: seed of the new datasets; recover: of the held-out choice and the data order.
        overwrite: detect: replace an existing OUT; recover: replace a non-empty OUT.
        device: "auto", "cpu" or "cuda".
        progress: show progress bars.
    """
    check_run(run)
    if not Path(data).exists():
        raise FileNotFoundError(f"{data}: dataset folder not found")
    if action == "scenario":
        target = Path(out) if out is not None else Path(run) / "damage_scenario"
        report = run_scenario(
            run, data, target, damage=damage_discs, iters=iters, eval_every=eval_every, threshold=threshold,
            views=views, max_configs=max_configs, configs=configs, resolution=resolution, seed=seed,
            downsample=downsample, mesh_configs=mesh_configs, mesh_resolution=mesh_resolution, device=device,
            progress=progress,
        )  # fmt: skip
        print(scenario_markdown(report))
        print(f"wrote {target / 'scenario.json'} and {target / 'scenario.md'}")
        return
    if action == "detect" and out is not None:
        check_output_file(Path(out), overwrite)  # before the model is loaded and detection runs
    model = SelfModel.load(run, device=device)
    dataset = load_dataset(data)
    ref: Any = None
    if reference is not None:
        ref = load_dataset(reference)
    elif stored_reference(model, measure, downsample) is None:
        own = run_dataset(run)
        if own is None and action == "detect":
            raise ValueError(
                f"--reference: the model stores no reference error for the {measure!r} measure and "
                f"{Path(run) / 'dataset.json'} names no existing dataset; pass --reference ORIGINAL_DATA"
            )
        if own is not None:
            print(f"reference error: computed on the run's dataset {own}")
            ref = load_dataset(own)
    if action == "detect":
        report = detect(
            model, dataset, reference=ref, threshold=threshold, views=views, max_configs=max_configs,
            measure=measure, downsample=downsample, mesh_configs=mesh_configs,
            mesh_resolution=mesh_resolution, command_mapping=command_mapping, progress=progress,
        )  # fmt: skip
        print(report.summary())
        if out is not None:
            write_json(Path(out), report.to_dict())
            print(f"wrote {out}")
        return
    if out is None:
        raise ValueError("--out: recover needs a folder for the recovered model (OUT/model.pt)")
    ref_error = stored_reference(model, measure, downsample)
    if ref is not None:
        ref_error = reference_error(
            model, ref, None, views, max_configs, measure, downsample, command_mapping, progress
        )
    result = recover(
        model, dataset, out, iters=iters, eval_every=eval_every, reference=ref_error,
        mesh_configs=min(mesh_configs, 2), mesh_resolution=mesh_resolution, measure=measure,
        downsample=downsample, command_mapping=command_mapping, device=device, seed=seed, overwrite=overwrite,
        progress=progress,
    )  # fmt: skip
    before, after = result.curve[0]["mask_mse"], result.curve[-1]["mask_mse"]
    print(
        f"recovered for {result.summary['iterations']} iterations ({result.summary['train_seconds']:.0f} s): "
        f"held-out mask MSE {before:.5f} -> {after:.5f}; wrote {Path(out) / 'model.pt'}, "
        f"{Path(out) / 'curve.csv'}, {Path(out) / 'curve.png'}"
    )
