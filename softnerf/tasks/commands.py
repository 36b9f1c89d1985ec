"""CLI commands of the tasks stage: `softnerf plan` and `softnerf damage`."""

from __future__ import annotations

import json as _json
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tyro


def _check_run(run: Path) -> None:
    if not Path(run).exists():
        raise FileNotFoundError(f"{run}: run folder not found")


def robot_spec(run: Path, robot: Path | None = None) -> Any:
    """The simulated robot a run was trained on: `robot` (a robot.json), else the robot.json of the
    dataset named in RUN/dataset.json; None if neither exists."""
    from softnerf.robot import TrunkSpec

    if robot is not None:
        return TrunkSpec.load(robot)
    data = run_dataset(run)
    if data is not None and (data / "robot.json").is_file():
        return TrunkSpec.load(data / "robot.json")
    return None


def run_dataset(run: Path) -> Path | None:
    """The dataset a run was trained on (RUN/dataset.json), if it still exists."""
    record = Path(run) / "dataset.json"
    if not record.is_file():
        return None
    try:
        data = Path(_json.loads(record.read_text())["data"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{record}: field 'data': unreadable ({exc})") from None
    return data if (data / "transforms.json").is_file() else None


def _write_json(path: Path, data: Any) -> None:
    from softnerf.tasks.damage import finite_json
    from softnerf.utils import atomic_write_text

    atomic_write_text(Path(path), _json.dumps(finite_json(data), indent=2))


def plan(
    run: Path,
    target_cables: tuple[float, ...] | None = None,
    target_centerline: Path | None = None,
    json: Path | None = None,
    figure: Path | None = None,
    robot: Path | None = None,
    samples: int = 1000,
    rounds: int = 15,
    refine_steps: int = 100,
    points: int = 32,
    threshold: float | None = None,
    seed: int = 0,
    check: bool = True,
    device: str = "auto",
) -> None:
    """3D-aware motion planning: cable lengths whose predicted shape follows a target centreline
    (sampling on the sum of predicted SDF at the centreline's points, then a gradient refinement).

    Args:
        run: the trained model's run folder (or a model .pt file).
        target_cables: cable lengths (metres) for the simulator to make the target shape; the planner
            sees only the resulting centreline.
        target_centerline: the target as a file: a (K, 3) .npy, a .csv of x,y,z rows (metres), or a mesh
            (.ply, .obj, .stl, .off) whose centreline is taken by slicing.
        json: write the plan here (cable_lengths, sdf_sum, score, seconds, history; with the simulator
            tip_error_mm, mean_centerline_error_mm, max_centerline_error_mm).
        figure: write a Fig. 6-like picture here (default: next to --json, .png).
        robot: the robot.json of the simulated robot (default: the one of the run's dataset).
        samples: cable-length sets per sampling round.
        rounds: most sampling rounds.
        refine_steps: Adam steps of the gradient refinement (0: none).
        points: target points along the centreline.
        threshold: stop sampling once the score (metres, mean over points) is below this.
        seed: seed of the random sets.
        check: simulate the planned cable lengths and measure the achieved shape (needs the robot).
        device: "auto", "cpu" or "cuda".
    """
    from softnerf.model import SelfModel
    from softnerf.robot import simulate_shape
    from softnerf.tasks.planning import PlanConfig, load_centerline, plan_and_check

    _check_run(run)
    if (target_cables is None) == (target_centerline is None):
        raise ValueError("give exactly one target: --target-cables L1 L2 ... or --target-centerline FILE")
    model = SelfModel.load(run, device=device)
    spec = robot_spec(run, robot)
    target_info: dict[str, Any] = {}
    if target_cables is not None:
        cables = np.asarray(target_cables, dtype=np.float64)
        if cables.shape != (model.num_cables,) or not np.all(np.isfinite(cables)):
            raise ValueError(
                f"--target-cables: expected {model.num_cables} finite cable lengths (metres), "
                f"got {list(target_cables)}"
            )
        if spec is None:
            raise ValueError(
                f"--target-cables: no robot to simulate ({Path(run) / 'dataset.json'} names no dataset "
                "with a robot.json); pass --robot ROBOT.json"
            )
        lo, hi = spec.cable_length_range[:, 0], spec.cable_length_range[:, 1]
        bad = np.flatnonzero((cables < lo - 1e-9) | (cables > hi + 1e-9))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"--target-cables: cable {i} = {cables[i]:.4f} m is outside the robot's range "
                f"[{lo[i]:.4f}, {hi[i]:.4f}] m"
            )
        target = simulate_shape(spec, cables).centerline
        target_info = {"target_cables": cables.tolist(), "target_source": "simulator"}
    else:
        target = load_centerline(target_centerline)
        target_info = {"target_source": str(target_centerline)}
    config = PlanConfig(
        points=points,
        samples=samples,
        rounds=rounds,
        refine_steps=refine_steps,
        threshold=threshold,
        seed=seed,
    )
    if figure is None and json is not None:
        figure = Path(json).with_suffix(".png")
    _, report = plan_and_check(model, target, spec if check else None, config, figure, title=str(run))
    report = {**target_info, "run": str(run), **report}
    report["target_centerline"] = np.asarray(target).tolist()
    line = (
        f"plan: cable lengths {np.round(report['cable_lengths'], 5).tolist()} m; sdf_sum "
        f"{report['sdf_sum'] * 1e3:.2f} mm, all points inside: {report['all_points_inside']}; "
        f"{report['seconds']:.1f} s"
    )
    if "tip_error_mm" in report:
        line += (
            f"; simulated: tip error {report['tip_error_mm']:.2f} mm, centreline mean "
            f"{report['mean_centerline_error_mm']:.2f} / max {report['max_centerline_error_mm']:.2f} mm"
        )
    print(line)
    if json is not None:
        _write_json(Path(json), report)
        print(f"wrote {json}" + (f" and {figure}" if figure is not None else ""))


def damage(
    action: tyro.conf.Positional[Literal["detect", "recover", "scenario"]],
    run: Path,
    data: Path,
    out: Path | None = None,
    iters: int = 5000,
    eval_every: int = 1000,
    threshold: float = 1.5,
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
        out: detect: the report JSON (optional); recover: the recovered run folder (required);
            scenario: its folder (default RUN/damage_scenario).
        iters: recovery iterations.
        eval_every: iterations between held-out evaluations during recovery.
        threshold: damage is declared when new error / reference error exceeds this.
        reference: the original dataset to compute the model's reference error on (default: the error
            stored in the model for this measure, else the run's own dataset, RUN/dataset.json).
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
        overwrite: recover: replace a non-empty OUT.
        device: "auto", "cpu" or "cuda".
        progress: show progress bars.
    """
    from softnerf.data import load_dataset
    from softnerf.model import SelfModel
    from softnerf.tasks import damage as dmg

    _check_run(run)
    if not Path(data).exists():
        raise FileNotFoundError(f"{data}: dataset folder not found")
    if action == "scenario":
        target = Path(out) if out is not None else Path(run) / "damage_scenario"
        report = dmg.run_scenario(
            run, data, target, damage=damage_discs, iters=iters, eval_every=eval_every, threshold=threshold,
            views=views, max_configs=max_configs, configs=configs, resolution=resolution, seed=seed,
            downsample=downsample, mesh_configs=mesh_configs, mesh_resolution=mesh_resolution, device=device,
            progress=progress,
        )  # fmt: skip
        print(dmg.scenario_markdown(report))
        print(f"wrote {target / 'scenario.json'} and {target / 'scenario.md'}")
        return
    model = SelfModel.load(run, device=device)
    dataset = load_dataset(data)
    ref: Any = None
    if reference is not None:
        ref = load_dataset(reference)
    elif dmg.stored_reference(model, measure, downsample) is None:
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
        report = dmg.detect(
            model, dataset, reference=ref, threshold=threshold, views=views, max_configs=max_configs,
            measure=measure, downsample=downsample, mesh_configs=mesh_configs,
            mesh_resolution=mesh_resolution, command_mapping=command_mapping, progress=progress,
        )  # fmt: skip
        print(report.summary())
        if out is not None:
            _write_json(Path(out), report.to_dict())
            print(f"wrote {out}")
        return
    if out is None:
        raise ValueError("--out: recover needs a folder for the recovered model (OUT/model.pt)")
    ref_error = dmg.stored_reference(model, measure, downsample)
    if ref is not None:
        ref_error = dmg.reference_error(
            model, ref, views=views, measure=measure, downsample=downsample, progress=progress
        )
    result = dmg.recover(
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
