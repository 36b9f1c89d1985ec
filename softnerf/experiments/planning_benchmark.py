"""The planning experiment (Sec. III-D of the paper): plans checked against the simulator, the
planning benchmark, and the `softnerf plan` command.

A plan is checked by simulating its cable lengths on the robot (`softnerf.robot`) and comparing the
achieved centreline with the target; `Simulator` simulates each cable-length set once, however many
checks and pictures ask for it. The benchmark plans for the configurations of a simulated dataset's
split, whose simulated centrelines are the targets (the planner sees only those), and reports the tip
and centreline errors, the seconds per plan and Fig. 6-like pictures of the best and the worst plan.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from softnerf.data import load_dataset
from softnerf.eval.report import machine_info
from softnerf.model import SelfModel
from softnerf.robot import TrunkSpec, simulate_shape
from softnerf.tasks.commands import check_run, robot_spec
from softnerf.tasks.planning import (
    PlanConfig,
    PlanResult,
    SDFModel,
    centerline_errors,
    centerline_from_mesh,
    config_score,
    load_centerline,
    plan,
    query_points,
)
from softnerf.utils import atomic_write, atomic_write_text, check_output_file, setup_cpu, write_json


class Simulator:
    """The simulated robot `spec` (softnerf.robot.TrunkSpec) under cable-length sets, each set
    simulated once."""

    def __init__(self, spec: Any) -> None:
        self.spec = spec
        self._shapes: dict[bytes, tuple[np.ndarray, bool]] = {}

    def _shape(self, cable_lengths: Any) -> tuple[np.ndarray, bool]:
        cables = np.asarray(cable_lengths, dtype=np.float64)
        key = cables.tobytes()
        if key not in self._shapes:
            shape = simulate_shape(self.spec, cables)
            self._shapes[key] = (shape.centerline, bool(shape.converged))
        return self._shapes[key]

    def centerline(self, cable_lengths: Any) -> np.ndarray:
        """(K, 3) the simulated centreline, metres."""
        return self._shape(cable_lengths)[0]

    def check(self, cable_lengths: Any, target: np.ndarray) -> dict[str, Any]:
        """The achieved centreline against the target: {tip_error_mm, mean/max_centerline_error_mm,
        converged, achieved_centerline}."""
        centerline, converged = self._shape(cable_lengths)
        return {
            **centerline_errors(centerline, target),
            "converged": converged,
            "achieved_centerline": centerline,
        }


def simulated_snapshots(result: PlanResult, simulator: Simulator) -> list[tuple[str, np.ndarray]]:
    """(label, simulated centreline) of a plan's snapshots: start, intermediate round, sampling result,
    and the final plan."""
    shapes = [(label, simulator.centerline(cables)) for label, cables in result.snapshots[:-1]]
    return shapes + [("final (simulated)", simulator.centerline(result.cable_lengths))]


def predicted_centerline(model: Any, cable_lengths: np.ndarray, resolution: int = 96) -> np.ndarray | None:
    """The centreline of the model's own predicted mesh (`model.mesh`), or None where there is none."""
    try:
        mesh = model.mesh(np.asarray(cable_lengths), resolution=resolution)
        return centerline_from_mesh(mesh, source="predicted mesh")
    except (ValueError, AttributeError):
        return None


def plan_and_check(
    model: SDFModel,
    target_centerline: Any,
    simulator: Simulator | None = None,
    config: PlanConfig | None = None,
    figure: str | Path | None = None,
    title: str = "",
) -> tuple[PlanResult, dict[str, Any]]:
    """`plan`, then, with a `simulator`, the achieved shape of the plan and of the sampling result
    against the target, and a Fig. 6-like picture if `figure` is a path (without a simulator, of the
    model's own predicted shapes).

    Returns:
        the plan and a JSON-ready report: the plan's fields plus tip_error_mm,
        mean_centerline_error_mm, max_centerline_error_mm (of the final plan; `sampling_check` for the
        sampling result alone) when a simulator is given.
    """
    result = plan(model, target_centerline, config)
    target = np.asarray(target_centerline, dtype=np.float64)
    report = result.to_dict()
    shapes: list[tuple[str, np.ndarray]] = []
    if simulator is not None:
        final = simulator.check(result.cable_lengths, target)
        report.update({k: v for k, v in final.items() if k != "achieved_centerline"})
        report["achieved_centerline"] = final["achieved_centerline"].tolist()
        sampled = simulator.check(result.sampling["cable_lengths"], target)
        report["sampling_check"] = {k: v for k, v in sampled.items() if k != "achieved_centerline"}
        if figure is not None:
            shapes = simulated_snapshots(result, simulator)
    elif figure is not None:
        for label, cables in result.snapshots:
            c = predicted_centerline(model, cables)
            if c is not None:
                shapes.append((f"{label} (model)", c))
    if figure is not None:
        report["figure"] = str(plot_plan(figure, target, shapes, result.history, title))
    return result, report


def plot_plan(
    path: str | Path,
    target: np.ndarray,
    shapes: list[tuple[str, np.ndarray]],
    history: list[dict[str, Any]] | None = None,
    title: str = "",
) -> Path:
    """A Fig. 6-like picture: the target centreline and the shapes (label, (K, 3) centreline) of the
    start, intermediate and final plans, in 3D and in two side views, plus the score history. PNG,
    written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    target = np.asarray(target)
    n_panels = 4 if history else 3
    fig = plt.figure(figsize=(4.2 * n_panels, 4.2))
    colors = plt.cm.viridis(np.linspace(0.15, 0.9, max(1, len(shapes))))
    ax3 = fig.add_subplot(1, n_panels, 1, projection="3d")
    ax3.plot(*(1e3 * target).T, "k--", lw=2.5, label="target")
    for (label, c), col in zip(shapes, colors):
        ax3.plot(*(1e3 * np.asarray(c)).T, color=col, lw=2, label=label)
    ax3.set_xlabel("x mm")
    ax3.set_ylabel("y mm")
    ax3.set_zlabel("z mm")
    ax3.legend(fontsize=7, loc="upper left")
    for j, (a, b, name) in enumerate([(0, 2, "side (x-z)"), (0, 1, "top (x-y)")]):
        ax = fig.add_subplot(1, n_panels, 2 + j)
        ax.plot(1e3 * target[:, a], 1e3 * target[:, b], "k--", lw=2.5, label="target")
        for (label, c), col in zip(shapes, colors):
            c = np.asarray(c)
            ax.plot(1e3 * c[:, a], 1e3 * c[:, b], color=col, lw=2, label=label)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel("xyz"[a] + " mm")
        ax.set_ylabel("xyz"[b] + " mm")
        ax.grid(alpha=0.3)
    if history:
        ax = fig.add_subplot(1, n_panels, n_panels)
        scores = [1e3 * h["score"] for h in history]
        stages = [h["stage"] for h in history]
        xs = np.arange(len(scores))
        for stage, marker in (("sampling", "o-"), ("refine", "-")):
            idx = [i for i, s in enumerate(stages) if s == stage]
            if idx:
                ax.plot(xs[idx], np.asarray(scores)[idx], marker, ms=3, label=stage)
        ax.set_xlabel("round / step")
        ax.set_ylabel("best score (mm)")
        ax.set_title("score history")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def benchmark_targets(
    dataset: Any, split: str, limit: int | None, simulator: Simulator
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(config id, cable lengths, target centreline) of a split's configurations: the centreline stored
    in the dataset (transforms.json `configs[].centerline`), else simulated."""
    out = []
    for config, cables in list(dataset.configs(split).items())[:limit]:
        centerline = dataset.config_info(config).get("centerline")
        if centerline is None:
            centerline = simulator.centerline(cables)
        out.append((config, np.asarray(cables), np.asarray(centerline, dtype=np.float64)))
    return out


def run_benchmark(
    data: Path,
    run: Path,
    *,
    split: str = "test",
    configs: int | None = None,
    threads: int = 0,
    device: str = "auto",
    out: Path = Path("benchmarks/planning.json"),
    config: Annotated[PlanConfig, tyro.conf.arg(name="")],
) -> dict[str, Any]:
    """Plan for each configuration of a split of a simulated dataset and check the plans on its
    simulator; print a table, write the JSON record at `out`, a markdown summary next to it (.md) and
    Fig. 6-like pictures of the best and the worst plan (.best.png, .worst.png).

    Args:
        data: simulated dataset (with robot.json).
        run: trained run folder or model .pt.
        split: the split whose configurations are the targets.
        configs: at most this many configurations.
        threads: torch CPU threads (0: torch's default).
        device: "auto", "cpu" or "cuda".
        out: the JSON record.
        config: the planner's settings.

    Returns:
        the record written to `out`.

    Raises:
        ValueError: a dataset without robot.json or without configurations in the split.
    """
    setup_cpu(threads)
    dataset = load_dataset(data)
    if dataset.robot is None:
        raise ValueError(f"{data}: no robot.json; the benchmark needs the simulator")
    simulator = Simulator(TrunkSpec.from_dict(dataset.robot, source=str(Path(data) / "robot.json")))
    model = SelfModel.load(run, device=device)
    cfg = config
    rows = []
    details = {}
    print(
        f"{'config':>6} {'tip mm':>8} {'mean mm':>8} {'max mm':>8} {'sampling tip':>12} {'s':>6} "
        "inside score<=truth's"
    )
    for config_id, cables, target in benchmark_targets(dataset, split, configs, simulator):
        t0 = time.perf_counter()
        result, report = plan_and_check(model, target, simulator, cfg)
        # the model's score of the true cable lengths: a plan scoring worse means the search failed,
        # one scoring better while far off means the model is wrong there
        true_score = float(config_score(model.sdf(query_points(result.points, cfg), cables), cfg))
        row = {
            "config": config_id,
            "tip_error_mm": report["tip_error_mm"],
            "mean_centerline_error_mm": report["mean_centerline_error_mm"],
            "max_centerline_error_mm": report["max_centerline_error_mm"],
            "sampling_tip_error_mm": report["sampling_check"]["tip_error_mm"],
            "seconds": result.seconds,
            "sampling_seconds": result.sampling["seconds"],
            "refine_seconds": result.refined.get("seconds", 0.0),
            "seconds_with_check": time.perf_counter() - t0,
            "score": result.score,
            "true_cables_score": true_score,
            "search_found_at_least_the_truth": result.score <= true_score + 1e-6,
            "sdf_sum": result.sdf_sum,
            "all_points_inside": result.inside,
            "planned_cables": result.cable_lengths.tolist(),
            "true_cables": cables.tolist(),
        }
        rows.append(row)
        details[config_id] = (result, target)
        print(
            f"{config_id:>6} {row['tip_error_mm']:>8.2f} {row['mean_centerline_error_mm']:>8.2f} "
            f"{row['max_centerline_error_mm']:>8.2f} {row['sampling_tip_error_mm']:>12.2f} "
            f"{row['seconds']:>6.1f} {row['all_points_inside']!s:>6} {row['search_found_at_least_the_truth']}"
        )
    if not rows:
        raise ValueError(f"{data}: no configurations in split {split!r}")
    tips = np.array([r["tip_error_mm"] for r in rows])
    secs = np.array([r["seconds"] for r in rows])
    summary = {
        "plans": len(rows),
        "median_tip_error_mm": float(np.median(tips)),
        "worst_tip_error_mm": float(tips.max()),
        "median_sampling_tip_error_mm": float(np.median([r["sampling_tip_error_mm"] for r in rows])),
        "median_mean_centerline_error_mm": float(np.median([r["mean_centerline_error_mm"] for r in rows])),
        "median_seconds": float(np.median(secs)),
        "median_sampling_seconds": float(np.median([r["sampling_seconds"] for r in rows])),
        "median_refine_seconds": float(np.median([r["refine_seconds"] for r in rows])),
        "search_at_least_truth_share": float(np.mean([r["search_found_at_least_the_truth"] for r in rows])),
        "max_seconds": float(secs.max()),
        "goal_median_tip_below_5mm": bool(np.median(tips) < 5.0),
        "goal_below_10s_per_plan": bool(np.median(secs) < 10.0),
    }
    out = Path(out)
    figures = {}
    for name, row in (("best", rows[int(tips.argmin())]), ("worst", rows[int(tips.argmax())])):
        result, target = details[row["config"]]
        title = f"config {row['config']}: tip error {row['tip_error_mm']:.1f} mm ({name})"
        shapes = simulated_snapshots(result, simulator)
        figures[name] = str(plot_plan(out.with_suffix(f".{name}.png"), target, shapes, result.history, title))
    record = {
        "benchmark": "planning",
        "data": str(data),
        "run": str(run),
        "split": split,
        "plan_config": vars(cfg),
        "model": {"method": model.method, "preset": model.config.preset, "meta": model.meta},
        "machine": machine_info(str(model.device)),  # with the code's commit ("code_version")
        "summary": summary,
        "rows": rows,
        "figures": figures,
    }
    write_json(out, record)
    md = benchmark_markdown(record, cfg)
    atomic_write_text(out.with_suffix(".md"), md)
    print("\n".join(md.splitlines()[4:]))
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return record


def benchmark_markdown(record: dict[str, Any], cfg: PlanConfig) -> str:
    """The markdown summary of a `run_benchmark` record."""
    summary, figures, model = record["summary"], record["figures"], record["model"]
    md = [
        "# Planning benchmark",
        "",
        f"Data `{record['data']}` ({record['split']}, {summary['plans']} configurations), model "
        f"`{record['run']}` ({model['method']}, preset {model['preset']}); {cfg.samples} samples x up to "
        f"{cfg.rounds} rounds, {cfg.refine_steps} Adam steps; {record['machine']['torch_threads']} torch "
        f"threads on {record['machine']['device']}.",
        "",
        "| median tip mm | worst tip mm | median tip, sampling only | median mean-centreline mm | "
        "median s / plan | max s |",
        "|---|---|---|---|---|---|",
        f"| {summary['median_tip_error_mm']:.2f} | {summary['worst_tip_error_mm']:.2f} | "
        f"{summary['median_sampling_tip_error_mm']:.2f} | {summary['median_mean_centerline_error_mm']:.2f} | "
        f"{summary['median_seconds']:.1f} | {summary['max_seconds']:.1f} |",
        "",
        f"Goals: median tip < 5 mm: {summary['goal_median_tip_below_5mm']}; < 10 s per plan: "
        f"{summary['goal_below_10s_per_plan']} (sampling {summary['median_sampling_seconds']:.1f} s + "
        f"refinement {summary['median_refine_seconds']:.1f} s). Plans scoring at least as well as the true "
        f"cable lengths under the model (else the search, not the model, failed): "
        f"{100 * summary['search_at_least_truth_share']:.0f} %. "
        f"Pictures: {figures['best']}, {figures['worst']}.",
    ]
    return "\n".join(md) + "\n"


def plan_command(
    run: Path,
    *,
    target_cables: tuple[float, ...] | None = None,
    target_centerline: Path | None = None,
    json: Path | None = None,
    figure: Path | None = None,
    robot: Path | None = None,
    check: bool = True,
    overwrite: bool = False,
    device: str = "auto",
    config: Annotated[PlanConfig, tyro.conf.arg(name="")],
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
            tip_error_mm, mean_centerline_error_mm, max_centerline_error_mm); refused if it exists,
            unless --overwrite.
        figure: write a Fig. 6-like picture here (default: next to --json, .png); refused if it
            exists, unless --overwrite.
        robot: the robot.json of the simulated robot (default: the one of the run's dataset).
        check: simulate the planned cable lengths and measure the achieved shape (needs the robot).
        overwrite: replace an existing --json / --figure.
        device: "auto", "cpu" or "cuda".
        config: the planner's settings (`PlanConfig`).
    """
    check_run(run)
    if (target_cables is None) == (target_centerline is None):
        raise ValueError("give exactly one target: --target-cables L1 L2 ... or --target-centerline FILE")
    if figure is None and json is not None:
        figure = Path(json).with_suffix(".png")
    for output, flag in ((json, "--json"), (figure, "--figure")):  # before the planning, not after it
        if output is not None:
            check_output_file(Path(output), overwrite, flag)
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
    simulator = Simulator(spec) if check and spec is not None else None
    _, report = plan_and_check(model, target, simulator, config, figure, title=str(run))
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
        write_json(Path(json), report)
        print(f"wrote {json}" + (f" and {figure}" if figure is not None else ""))
