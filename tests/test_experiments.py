"""The experiments: the Table II / Fig. 4 reproduction at budget "tiny" (pipeline, report, figures,
`softnerf bench`), with one seed and with `--seeds 2`; the statistics over seeds (mean ± std, Welch's
t-test, the sentences made from them) on hand-computed cases; the report's code version; the demo
command."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from softnerf.cli import main as cli_main
from softnerf.config import PRESETS, TRBSTConfig, preset
from softnerf.data import load_dataset, simulate_dataset
from softnerf.eval import report as eval_report
from softnerf.eval.metrics import MASK_KEYS
from softnerf.eval.report import git_state, git_version
from softnerf.experiments import reproduce as reproduce_module
from softnerf.experiments.commands import parse as parse_bench
from softnerf.experiments.reproduce import (
    BUDGETS,
    FORMAT,
    METHODS,
    ROWS,
    CurveRecorder,
    make_plan,
    mean_curve,
    report_from_folder,
    reproduce,
    row_config,
    scale_schedule,
    seed_list,
)
from softnerf.experiments.table2_report import (
    PAPER_TABLE2,
    TABLE_COLUMNS,
    TABLE_SOURCES,
    _row_note,
    comparisons,
    format_stats,
    render_report,
    seed_stats,
    welch,
)
from softnerf.model import SelfModel
from softnerf.train.trainer import Trainer
from softnerf.utils import pick_evenly

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PAPER_ROWS = {  # docs/paper.md, Table II
    "TRBST (baseline)": (0.314, 0.915, 90.112),
    "w/o error-guide": (0.232, 0.803, 93.732),
    "SoftNeRF": (0.241, 0.766, 95.375),
}


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    return simulate_dataset(tmp_path_factory.mktemp("data") / "tiny", preset="tiny", progress=False)


@pytest.fixture(scope="module")
def reproduction(tiny_data, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("repro") / "table2"
    results = reproduce(tiny_data, out, budget="tiny", progress=False, command="pytest tiny reproduction")
    return out, results


SEEDS_BUDGET = dataclasses.replace(  # the smallest tiny budget that still has a curve and every metric
    BUDGETS["tiny"], iters=20, eval_every=10, eval_configs=1, curve_resolution=24, curve_points=1000,
    final_resolution=32, final_points=2000,
)  # fmt: skip
SEEDS_ROWS = ("softnerf_no_error_guide", "softnerf")


@pytest.fixture(scope="module")
def two_seeds(tiny_data, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("repro2") / "table2"
    results = reproduce(tiny_data, out, budget=SEEDS_BUDGET, methods=SEEDS_ROWS, seeds=2, progress=False,
                        command="pytest two seeds")  # fmt: skip
    return out, results


def table2(report: str) -> list[list[str]]:
    """The cells of the Table II rows of report.md (the first table of the section)."""
    section = report.split("## Table II", 1)[1].split("\n## ", 1)[0]
    table = section.split("\n\n| Method | Source |", 1)[1].split("\n\n", 1)[0]
    rows = [line for line in ("| Method | Source |" + table).splitlines() if line.startswith("| ")]
    header, body = rows[0], rows[1:]
    assert header.startswith("| Method | Source | n |")
    return [[c.strip() for c in line.strip("|").split("|")] for line in body]


def expected_cell(key: str, raw: float | None, decimals: int) -> str:
    """How the report prints one seed's value of metrics.json (null: inf for a 3D metric)."""
    if raw is None:
        return "–" if key in MASK_KEYS else "inf"
    return f"{raw:.{decimals}f}"


def metrics_doc(out: Path, run: str) -> dict:
    return json.loads((out / run / "eval_test" / "metrics.json").read_text())


# ---------------------------------------------------------------- the pipeline


def test_report_holds_our_rows_and_the_papers_with_the_metrics_json_numbers(reproduction):
    out, results = reproduction
    text = (out / "report.md").read_text()
    rows = table2(text)
    ours = [r for r in rows if r[1] == "ours"]
    paper = [r for r in rows if r[1] == "paper"]
    assert [r[0] for r in ours] == [
        "TRBST (released code)",
        "TRBST (baseline)",
        "w/o error-guide",
        "SoftNeRF",
    ]
    assert [r[0] for r in paper] == list(PAPER_ROWS)
    for r in paper:
        assert tuple(float(x) for x in r[3:6]) == PAPER_ROWS[r[0]]
    keys = [k for k, _, _ in TABLE_COLUMNS]
    for key in ("completion_ratio_2cm", "completion_ratio_2cm_pred_to_gt", "chamfer_l1_cm", "fscore_1mm",
                "fscore_2mm", "fscore_5mm", "tip_error_median_mm", "tip_error_worst_mm"):  # fmt: skip
        assert key in keys
    for method, row in zip(METHODS, ours):
        doc = metrics_doc(out, f"runs/{method}")
        assert len(row) == 3 + len(TABLE_COLUMNS) and row[2] == "1"
        for (key, _, decimals), cell in zip(TABLE_COLUMNS, row[3:]):
            summary, name = TABLE_SOURCES[key]
            assert cell == expected_cell(key, doc[summary][name], decimals), (method, key)
            assert "±" not in cell  # one seed: no spread
    # The mask metrics are always measured, so some numbers are real numbers, not only dashes.
    assert all(r[3 + keys.index("mask_mse")] != "–" for r in ours)
    # one seed: nothing can be claimed
    assert "not distinguishable at n=1 on every metric" in text and " is better on " not in text


def test_report_records_command_machine_and_times(reproduction):
    out, results = reproduction
    text = (out / "report.md").read_text()
    assert "`pytest tiny reproduction`" in text
    assert str(results["machine"]["cpu"]) in text and f"torch {torch.__version__}" in text
    assert results["total_seconds"] > 0
    assert results["format"] == FORMAT and results["budget"]["seeds"] == [0]
    for method in METHODS:
        assert results["methods"][method]["seeds"] == [0]
        rec = results["methods"][method]["runs"]["0"]
        assert rec["seed"] == 0 and rec["run"] == f"runs/{method}"
        assert rec["iterations"] == BUDGETS["tiny"].iters
        assert rec["train_seconds"] > 0 and rec["final_eval_seconds"] > 0
        # step time is part of the wall-clock (which also holds the error-map refreshes)
        assert rec["step_seconds"] <= rec["train_seconds"] + 0.05


def test_figures_are_valid_pngs(reproduction):
    out, results = reproduction
    names = [results["figures"]["convergence"], *results["figures"]["shapes"].values()]
    assert sorted(results["figures"]["shapes"]) == sorted(METHODS)
    for name in names:
        path = out / name
        assert path.read_bytes()[:8] == PNG_SIGNATURE
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.width > 200 and im.height > 100
        assert f"]({name})" in (out / "report.md").read_text()


def test_curves_are_monotone_in_iterations_and_csv_matches_json(reproduction):
    out, results = reproduction
    budget = BUDGETS["tiny"]
    curves = json.loads((out / "curves.json").read_text())
    assert sorted(curves) == sorted(METHODS)
    expected_iters = list(range(0, budget.iters + 1, budget.eval_every))
    for method, points in curves.items():
        iters = [p["iter"] for p in points]
        assert iters == expected_iters
        seconds = [p["seconds"] for p in points]
        assert seconds[0] == 0.0 and all(b >= a for a, b in zip(seconds, seconds[1:]))
        assert (
            points == results["methods"][method]["curve"] == results["methods"][method]["runs"]["0"]["curve"]
        )
        for p in points:
            assert 0.0 <= p["completion_ratio_2cm"] <= 100.0
            assert (p["accuracy_cm"] is None) == (p["failed"] == len(results["curve_configs"]))
    with (out / "curves.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == sum(len(p) for p in curves.values())
    for row in rows:
        assert row["seed"] == "0"
        point = next(p for p in curves[row["method"]] if p["iter"] == int(row["iter"]))
        v = point["completion_ratio_2cm"]
        assert float(row["completion_ratio_2cm"]) == pytest.approx(v)


def test_runs_are_loadable_models_of_the_right_method(reproduction):
    out, _ = reproduction
    expected = {"trbst": ("trbst", False), "softnerf_no_error_guide": ("softnerf", False)}
    expected["softnerf"] = ("softnerf", True)
    for method, (kind, guided) in expected.items():
        model = SelfModel.load(out / "runs" / method, device="cpu")
        assert model.method == kind
        assert model.config.train.error_guide is guided
        assert model.meta["iterations"] == BUDGETS["tiny"].iters


def test_resume_reuses_finished_runs_and_a_full_folder_is_refused(reproduction, tiny_data, tmp_path):
    out, results = reproduction
    out = Path(shutil.copytree(out, tmp_path / "copy"))
    with pytest.raises(FileExistsError, match="--resume"):
        reproduce(tiny_data, out, budget="tiny", progress=False)
    # The thread count cannot change a result: a resume with another one reuses the runs.
    two_threads = dataclasses.replace(BUDGETS["tiny"], threads=2)
    again = reproduce(tiny_data, out, budget=two_threads, progress=False, resume=True, command="again")
    assert again["resumed"]
    for method in METHODS:
        for key in ("metrics", "table", "curve"):
            assert again["methods"][method]["runs"]["0"][key] == results["methods"][method]["runs"]["0"][key]
    with pytest.raises(ValueError, match="seeds"):  # the one-seed layout is not resumed as two seeds
        reproduce(tiny_data, out, budget="tiny", progress=False, resume=True, seeds=2)
    with pytest.raises(ValueError, match="other settings"):
        longer = dataclasses.replace(BUDGETS["tiny"], iters=20)
        reproduce(tiny_data, out, budget=longer, progress=False, resume=True)


def test_render_command_draws_the_model_next_to_the_frame(reproduction, tiny_data, tmp_path):
    out, _ = reproduction
    png = tmp_path / "view.png"
    cli_main(["render", "--run", str(out / "runs" / "softnerf"), "--data", str(tiny_data), "--frame", "3",
              "--out", str(png), "--compare", "--what", "mask"])  # fmt: skip
    with Image.open(png) as im:
        assert im.size == (2 * 64 + 4, 64)
    with pytest.raises(SystemExit) as exc:
        cli_main(["render", "--run", str(out / "runs" / "softnerf"), "--data", str(tiny_data),
                  "--frame", "999", "--out", str(png)])  # fmt: skip
    assert exc.value.code == 1


def test_render_command_draws_a_model_alone_from_its_scene_box(reproduction, tmp_path, capsys):
    """Without --data the camera circles the model's scene box; the cables must then be given, and an
    absurd width is one line, not an allocation."""
    out, _ = reproduction
    run = str(out / "runs" / "softnerf")
    model = SelfModel.load(run)
    cables = [f"{v:.4f}" for v in model.cable_length_range.mean(axis=1)]
    png = tmp_path / "alone.png"
    cli_main(["render", "--run", run, "--out", str(png), "--cables", *cables, "--width", "48",
              "--what", "mask"])  # fmt: skip
    with Image.open(png) as im:
        assert im.size[0] == 48
        assert np.asarray(im).max() > 0  # the body is in the picture
    for argv, field in ((["--width", "100000", "--cables", *cables], "--width"), ([], "--cables")):
        with pytest.raises(SystemExit) as exc:
            cli_main(["render", "--run", run, "--out", str(tmp_path / "x.png"), *argv])
        assert exc.value.code == 1
        assert field in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_bench_command_rejects_a_missing_dataset(tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli_main(["bench", "reproduce", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o"),
                  "--budget", "tiny"])  # fmt: skip
    assert exc.value.code == 1


def test_demo_command_refuses_a_full_folder(tmp_path):
    (tmp_path / "old.txt").write_text("x")
    with pytest.raises(SystemExit) as exc:
        cli_main(["demo", "--out", str(tmp_path)])
    assert exc.value.code == 1
    assert (tmp_path / "old.txt").is_file()


def test_demo_scores_the_shipped_model_beside_the_short_one_on_settings_it_never_saw(tmp_path):
    """The demo's held-out settings are drawn with their own seed: none is a setting the shipped model
    (the `fast` dataset, seed 0) was trained on; the shipped model is scored on them with its figures,
    and a dataset of another robot is not compared, saying so."""
    from softnerf.data.simulate import dataset_settings
    from softnerf.experiments.demo import DEMO_SEED, SHIPPED, _shipped_lines
    from softnerf.robot import TrunkSpec

    data = simulate_dataset(tmp_path / "d", preset="tiny", seed=DEMO_SEED, progress=False)
    ds = load_dataset(data)
    box = np.asarray(TrunkSpec().cable_length_range)
    fast_lengths, fast_splits = dataset_settings(box, 123, 21, 0, "pool", seed=0)  # the shipped model's data
    trained = fast_lengths[[s == "train" for s in fast_splits]]
    held = np.array(list(ds.configs("test").values()))
    assert np.min(np.linalg.norm(held[:, None] - trained[None], axis=-1)) > 1e-4
    lines = _shipped_lines(SHIPPED, ds, tmp_path, "cpu")
    text = "\n".join(lines)
    assert "## The shipped model on the same held-out settings" in text and "`fast` preset" in text
    assert (tmp_path / "shipped_shapes_side.png").stat().st_size > 0
    assert "](shipped_shapes_side.png)" in text and "tip error: mean" in text
    other = simulate_dataset(
        tmp_path / "t3", preset="tiny", configs=3, test_configs=1, views=2, progress=False,
        robot=Path(__file__).resolve().parents[1] / "examples" / "robots" / "finger2.json",
    )  # fmt: skip
    assert "another robot" in _shipped_lines(SHIPPED, load_dataset(other), tmp_path / "x", "cpu")[0]


# ---------------------------------------------------------------- the curve callback


class FixedMesh:
    """A stand-in model whose prediction is a given mesh (or nothing)."""

    def __init__(self, meshes: dict[int, trimesh.Trimesh], lengths: dict[int, np.ndarray]):
        self.by_lengths = {tuple(np.round(lengths[c], 9)): m for c, m in meshes.items()}

    def mesh(self, cable_lengths, resolution=256):
        return self.by_lengths.get(tuple(np.round(cable_lengths, 9)), trimesh.Trimesh())


def test_curve_recorder_scores_the_ground_truth_itself_and_an_empty_prediction(tiny_data):
    ds = load_dataset(tiny_data)
    configs = sorted(ds.configs("test"))
    rec = CurveRecorder(ds, configs, resolution=32, n_points=20_000, every=1, total=1)
    gts = {c: trimesh.load(ds.mesh_path(c), force="mesh") for c in configs}
    mean, failed = rec.measure(FixedMesh(gts, ds.configs("test")))
    assert failed == 0
    assert mean["completion_ratio_2cm"] == pytest.approx(100.0)
    assert mean["accuracy_cm"] < 0.05 and mean["completeness_cm"] < 0.05  # sampling bias only
    # One configuration predicted, the other empty: half the ratio, distances of the predicted one.
    mean, failed = rec.measure(FixedMesh({configs[0]: gts[configs[0]]}, ds.configs("test")))
    assert failed == 1
    assert mean["completion_ratio_2cm"] == pytest.approx(50.0)
    assert math.isfinite(mean["accuracy_cm"])


def test_curve_evaluations_do_not_change_the_training(tiny_data):
    ds = load_dataset(tiny_data)
    cfg = scale_schedule(preset("tiny"), 12)
    cfg.train.threads, cfg.train.log_every = 1, 4
    params = []
    for with_curves in (False, True):
        trainer = Trainer(cfg, ds, out=None, progress=False)
        if with_curves:
            rec = CurveRecorder(ds, sorted(ds.configs("test"))[:1], 24, 500, every=4, total=12)
            trainer.callbacks.append(rec)
        trainer.train()
        params.append([p.detach().clone() for p in trainer.net.parameters()])
    assert len(rec.points) == 3
    for a, b in zip(*params):
        assert torch.equal(a, b)


# ---------------------------------------------------------------- budgets, report text, pictures


def test_schedule_scales_with_the_iterations():
    fast = preset("fast")
    cfg = scale_schedule(fast, fast.train.iters // 3)
    assert cfg.train.iters == fast.train.iters // 3
    assert cfg.train.coarse_iters == round(fast.train.coarse_iters / 3)
    assert cfg.train.level_every == round(fast.train.level_every / 3)
    assert cfg.train.warmup_iters == round(fast.train.warmup_iters / 3)
    assert cfg.train.lr == fast.train.lr and cfg.field == fast.field
    assert scale_schedule(fast, fast.train.iters).train == fast.train


def test_plan_puts_the_evaluations_on_the_trainers_callbacks():
    plan = make_plan(dataclasses.replace(BUDGETS["fast"], iters=90, eval_every=30))
    assert plan.eval_every == 30 and 30 % plan.base.train.log_every == 0
    plan = make_plan("fast")
    assert plan.iters == round(preset("fast").train.iters / 3)
    assert plan.eval_every % plan.base.train.log_every == 0
    with pytest.raises(ValueError, match="budget"):
        make_plan("huge")
    with pytest.raises(ValueError, match="budget.eval_configs"):
        dataclasses.replace(BUDGETS["tiny"], eval_configs=0)


def test_budgets_and_presets_share_one_vocabulary():
    # Table II has a budget for each of the paper's presets; `precise` goes beyond the paper
    assert sorted(BUDGETS) == sorted(set(PRESETS) - {"precise", "tendon"})
    assert all(b.name == name == b.preset for name, b in BUDGETS.items())


def test_rows_are_configs_of_the_base():
    base = preset("tiny")
    cfgs = {row: row_config(row, base) for row in ROWS}
    assert [c.method for c in cfgs.values()] == ["trbst", "trbst", "softnerf", "softnerf"]
    assert [c.train.error_guide for c in cfgs.values()] == [False, False, False, True]
    faithful = cfgs.pop("trbst_faithful")  # the released TRBST at the budget's size, its own training
    assert faithful.trbst == TRBSTConfig.faithful(pos_frequencies=4, cmd_frequencies=2, branch_width=32)
    assert faithful.trbst.level_from == "masks" and faithful.train.lr_mlp == 5e-4
    assert faithful.train.center_crop_iters == 200 and faithful.train.adam_beta2 == 0.999
    assert faithful.train.lr_schedule == "plateau" and faithful.train.plateau_patience == 20
    assert faithful.train.validate_every == 1000
    for cfg in cfgs.values():  # nothing else changes, and the base is left as it was
        assert cfg.field == base.field and cfg.render == base.render and cfg.train.iters == base.train.iters
    assert base.train.error_guide is True and base.method == "softnerf"
    with pytest.raises(ValueError, match="unknown row"):
        row_config("nerf", base)


def test_the_faithful_rows_report_note_names_its_rays_per_step():
    assert _row_note("trbst_faithful", {"trbst_rays": 2048}).endswith(
        "whole-image batches (here 2048 rays per step, `--trbst-rays`)."
    )
    assert _row_note("trbst_faithful", {"trbst_rays": None}).endswith("whole-image batches.")
    assert "rays" not in _row_note("trbst", {"trbst_rays": 2048})
    note = _row_note("trbst_faithful", {"trbst_rays": None, "trbst_patience": 5, "trbst_validate_every": 100})
    assert "batches, the plateau patience of 20 validations 1000 steps apart (here 5 x 100, `--trbst" in note
    assert "(here 20 x 250" in _row_note("trbst_faithful", {"trbst_validate_every": 250})


def test_trbst_rays_set_only_the_faithful_rows_rays_per_step():
    base = preset("tiny")  # 64 rays per image, 32 of them error-guided once the maps exist
    tiny_budget = BUDGETS["tiny"]

    def budget(**kw):
        return dataclasses.replace(tiny_budget, **kw)

    faithful = row_config("trbst_faithful", base, budget(trbst_rays=16))
    assert faithful.train.rays_per_image == 16 and faithful.train.n_error_rays == 16
    assert row_config("trbst_faithful", base, budget(trbst_rays=4096)).train.rays_per_image == 4096
    for row in ("trbst", "softnerf"):  # the other rows keep the preset's
        assert row_config(row, base, budget(trbst_rays=16)).train.rays_per_image == base.train.rays_per_image
    assert row_config("trbst_faithful", base).train.rays_per_image == base.train.rays_per_image
    with pytest.raises(ValueError, match="budget.trbst_rays"):
        budget(trbst_rays=0)
    # the plateau schedule likewise: the faithful row only; the released 20 x 1000 steps by default
    short = row_config("trbst_faithful", base, budget(trbst_patience=3, trbst_validate_every=100)).train
    assert (short.plateau_patience, short.validate_every, short.rays_per_image) == (3, 100, 64)
    assert row_config("trbst_faithful", base, tiny_budget).train.plateau_patience == 20
    assert row_config("trbst", base, budget(trbst_patience=3)).train.lr_schedule == "cosine"
    for name in ("trbst_patience", "trbst_validate_every"):
        with pytest.raises(ValueError, match=f"budget.{name}"):
            budget(**{name: -1})


def test_bench_options_come_from_the_budget_named_by_budget(capsys):
    cmd = parse_bench(["reproduce", "--data", "d", "--out", "o", "--budget", "tiny", "--iters", "20",
                       "--final-views", "None", "--methods", "trbst", "softnerf"])  # fmt: skip
    assert cmd.budget == dataclasses.replace(BUDGETS["tiny"], iters=20, final_views=None)
    assert cmd.methods == ("trbst", "softnerf")
    assert parse_bench(["reproduce", "--data", "d", "--out", "o"]).budget == BUDGETS["fast"]
    with pytest.raises(SystemExit):
        parse_bench(["reproduce", "--budget", "tiny", "--help"])
    text = capsys.readouterr().out
    for field in dataclasses.fields(BUDGETS["tiny"]):
        flag = "--budget" if field.name == "name" else "--" + field.name.replace("_", "-")
        assert flag in text, flag
    assert "(default: 96)" in text  # the tiny budget's figure_width: the defaults are the named budget's


def test_pick_evenly_spreads_over_the_split():
    assert pick_evenly([7, 3, 11, 5, 9], 3) == [3, 7, 11]
    assert pick_evenly([4, 2], 5) == [2, 4]


def _results(rows: dict[str, dict[str, list]], seeds: int | None = None) -> dict:
    """Synthetic results: rows = {row: {table key: [value per seed]}}."""
    n = seeds if seeds is not None else len(next(iter(next(iter(rows.values())).values())))
    budget = {"name": "x", "preset": "fast", "iters": 10, "eval_every": 5, "curve_resolution": 64,
              "curve_points": 100, "final_resolution": 128, "final_views": 1, "final_points": 1000,
              "seed": 0, "seeds": list(range(n))}  # fmt: skip
    machine = {"cpu": "CPU", "cores": 2, "torch": "t", "torch_threads": 1, "device": "cpu", "python": "3",
               "platform": "p", "code": {"commit": "abc1234", "dirty": False, "changes": [],
                                         "version": "abc1234"}}  # fmt: skip
    dataset = {"path": "d", "train_configs": 3, "test_configs": 2, "train_images": 9, "views": 3, "width": 8,
               "height": 8}  # fmt: skip
    curve = [{"iter": 0, "seconds": 0.0, "completion_ratio_2cm": 96.0}]
    methods = {
        m: {"method": m, "seeds": list(range(n)), "table": table, "curve": curve,
            "runs": {str(s): {"iterations": 10, "train_seconds": 2.0, "run": f"runs/{m}/seed{s}",
                              "metrics_file": f"runs/{m}/seed{s}/m.json", "curve": curve} for s in range(n)}}
        for m, table in rows.items()
    }  # fmt: skip
    return {"command": "c", "started": "s", "finished": "f", "total_seconds": 3.0, "machine": machine,
            "dataset": dataset, "budget": budget, "methods": methods}  # fmt: skip


def test_report_text_formats_and_compares_the_given_numbers():
    soft = {"accuracy_cm": [0.2004], "completeness_cm": [0.5], "completion_ratio_2cm": [97.25],
            "mask_mse": [0.001234]}  # fmt: skip
    trbst = {
        "accuracy_cm": [None],
        "completeness_cm": [0.9],
        "completion_ratio_2cm": [50.0],
        "mask_mse": [None],
    }
    results = _results({"trbst": trbst, "softnerf": soft})
    results["methods"]["trbst"]["runs"]["0"]["occupancy_level"] = {"level": 0.012, "iou": 0.37,
                                                                   "configs": [0, 2, 4, 6]}  # fmt: skip
    text = render_report(results)
    level = "TRBST's shape is its occupancy level set at 0.012, the level with the best inside-IoU (0.370)"
    assert level in text
    assert text.count("occupancy level set at") == 1  # SoftNeRF's level is fixed: no such sentence
    rows = {(r[0], r[1]): r for r in table2(text)}
    assert rows[("SoftNeRF", "ours")][2:6] == ["1", "0.200", "0.500", "97.250"]
    mse = 3 + [k for k, _, _ in TABLE_COLUMNS].index("mask_mse")
    assert rows[("SoftNeRF", "ours")][mse] == "0.00123"
    # null accuracy: every mesh empty (inf); null mask MSE: not measured
    assert rows[("TRBST (baseline)", "ours")][3] == "inf" and rows[("TRBST (baseline)", "ours")][mse] == "–"
    assert "SoftNeRF vs TRBST (baseline) (n=1 seeds): not distinguishable at n=1 on every metric" in text
    assert "Comp. 0.500 vs 0.900" in text  # the single-run values, for reference only
    assert "ratio gt→pred 97.250 vs 95.375 (met by the mean" in text and "Acc. 0.200 vs 0.241 (met" in text
    assert "Comp. 0.500 vs 0.766 (met" in text
    assert PAPER_TABLE2["softnerf"]["completion_ratio_2cm"] == 95.375


# ---------------------------------------------------------------- statistics over seeds (hand-computed)


def test_seed_stats_are_the_mean_and_the_sample_std():
    s = seed_stats([1.0, 3.0])
    assert s.n == 2 and s.mean == 2.0 and s.std == pytest.approx(math.sqrt(2.0))  # ((1-2)^2 + (3-2)^2) / 1
    assert (s.low, s.high) == (1.0, 3.0)
    assert format_stats(s) == "2.000 ± 1.414" and format_stats(s, 1) == "2.0 ± 1.4"
    s = seed_stats([2.0, 4.0, 9.0])  # mean 5, deviations -3, -1, 4: variance 26 / 2 = 13
    assert s.mean == 5.0 and s.std == pytest.approx(math.sqrt(13.0))
    assert format_stats(seed_stats([0.25])) == "0.250"  # one seed: the value, no spread
    assert format_stats(seed_stats([None, None])) == "–"
    assert format_stats(seed_stats([1.0, math.inf])) == "inf (1 of 2 seeds)"
    assert format_stats(seed_stats([math.inf, math.inf])) == "inf"
    assert seed_stats([1.0, math.inf]).std is None


def test_welch_matches_the_closed_forms():
    # n = 2 and 2, equal variances (2): se = sqrt(2/2 + 2/2), t = -3 / sqrt(2), df = 2, and for 2 degrees
    # of freedom the two-sided p is 1 - |t| / sqrt(2 + t^2).
    w = welch([1.0, 3.0], [4.0, 6.0])
    t = -3 / math.sqrt(2)
    assert w["t"] == pytest.approx(t) and w["df"] == pytest.approx(2.0)
    assert w["p"] == pytest.approx(1 - abs(t) / math.sqrt(2 + t * t))  # 0.16795
    # n = 3 and 3, variances 1: t = -3 / sqrt(2/3), df = 4; Student's CDF for 4 degrees of freedom is
    # 1/2 + 3/8 u (1 - u^2 / 3) with u = t / sqrt(4 + t^2) * 2 ... written out:
    w = welch([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    t = -3 / math.sqrt(2 / 3)
    cdf = 0.5 + 3 / 8 * (abs(t) / math.sqrt(1 + t * t / 4)) * (1 - t * t / (12 * (1 + t * t / 4)))
    assert w["t"] == pytest.approx(t) and w["df"] == pytest.approx(4.0)
    assert w["p"] == pytest.approx(2 * (1 - cdf))  # 0.02131
    # unequal variances and sizes: Welch-Satterthwaite's degrees of freedom
    w = welch([0.0, 2.0], [10.0, 14.0, 18.0])  # variances 2 and 16: se^2 = 1 + 16/3
    se2 = 1 + 16 / 3
    assert w["t"] == pytest.approx(-13 / math.sqrt(se2))
    assert w["df"] == pytest.approx(se2**2 / (1**2 / 1 + (16 / 3) ** 2 / 2))
    assert welch([1.0], [2.0, 3.0]) is None and welch([1.0, math.inf], [2.0, 3.0]) is None
    assert welch([1.0, 1.0], [1.0, 1.0])["p"] == 1.0 and welch([1.0, 1.0], [2.0, 2.0]) is None


def test_the_significance_sentence_follows_the_spread():
    """The same means (0.21 vs 0.31 cm Accuracy): a claim with a small spread, none with a large one."""
    tight = _results({"softnerf_no_error_guide": {"accuracy_cm": [0.30, 0.31, 0.32]},
                      "softnerf": {"accuracy_cm": [0.20, 0.21, 0.22]}})  # fmt: skip
    wide = _results({"softnerf_no_error_guide": {"accuracy_cm": [0.11, 0.31, 0.51]},
                     "softnerf": {"accuracy_cm": [0.01, 0.21, 0.41]}})  # fmt: skip
    p_tight = welch([0.20, 0.21, 0.22], [0.30, 0.31, 0.32])["p"]  # t = -0.1 / sqrt(2e-4 / 3) = -12.2
    p_wide = welch([0.01, 0.21, 0.41], [0.11, 0.31, 0.51])["p"]  # t = -0.1 / sqrt(0.08 / 3) = -0.61
    assert p_tight < 0.001 and p_wide > 0.5
    line = comparisons(tight)[0]
    assert line.startswith("- SoftNeRF vs w/o error-guide (n=3 seeds): SoftNeRF is better on Acc. (p = ")
    assert f"(p = {p_tight:.3g})" in line and "not distinguishable" not in line
    line = comparisons(wide)[0]
    assert "not distinguishable at n=3 on Acc." in line and "better" not in line
    assert "no difference is supported" in line
    text = render_report(wide)
    assert f"not distinguishable at n=3 (p = {p_wide:.3g})" in text  # the significance table's verdict
    assert "0.210 ± 0.200" in text and "0.310 ± 0.200" in text
    # worse: the reference row's error is the larger one
    worse = _results({"trbst": {"completion_ratio_2cm": [90.0, 90.5, 91.0]},
                      "softnerf": {"completion_ratio_2cm": [80.0, 80.5, 81.0]}})  # fmt: skip
    assert "SoftNeRF is worse on ratio gt→pred" in comparisons(worse)[0]


def test_mean_curve_has_the_mean_and_a_min_max_band():
    a = [{"iter": 0, "seconds": 0.0, "step_seconds": 0.0, "completion_ratio_2cm": 10.0, "accuracy_cm": None,
          "failed": 1},
         {"iter": 5, "seconds": 2.0, "step_seconds": 1.0, "completion_ratio_2cm": 50.0, "accuracy_cm": 1.0,
          "failed": 0}]  # fmt: skip
    b = [{"iter": 0, "seconds": 0.0, "step_seconds": 0.0, "completion_ratio_2cm": 30.0, "accuracy_cm": 2.0,
          "failed": 0},
         {"iter": 5, "seconds": 4.0, "step_seconds": 3.0, "completion_ratio_2cm": 70.0, "accuracy_cm": 3.0,
          "failed": 0}]  # fmt: skip
    m = mean_curve([a, b])
    assert [p["iter"] for p in m] == [0, 5] and m[1]["n"] == 2
    assert m[1]["seconds"] == 3.0 and m[1]["step_seconds"] == 2.0
    ratio = "completion_ratio_2cm"
    assert (m[1][ratio], m[1][f"{ratio}_min"], m[1][f"{ratio}_max"]) == (60.0, 50.0, 70.0)
    assert m[1]["completion_ratio_2cm_std"] == pytest.approx(math.sqrt(200.0))
    # a seed without a surface: no mean (a gap), the band over the seeds that have one
    assert m[0]["accuracy_cm"] is None and m[0]["accuracy_cm_min"] == m[0]["accuracy_cm_max"] == 2.0
    assert m[0]["failed"] == 1
    assert mean_curve([a]) == a
    with pytest.raises(ValueError, match="curve"):
        mean_curve([a, b[:1]])
    assert seed_list(3, 2) == [3, 4]
    with pytest.raises(ValueError, match="seeds"):
        seed_list(0, 0)


# ---------------------------------------------------------------- --seeds 2, end to end


def test_two_seeds_table_is_the_mean_and_std_of_the_runs_metrics(two_seeds):
    out, results = two_seeds
    text = (out / "report.md").read_text()
    assert results["budget"]["seeds"] == [0, 1]
    for method in SEEDS_ROWS:
        for seed in (0, 1):
            cfg = json.loads((out / "runs" / method / f"seed{seed}" / "config.json").read_text())
            assert cfg["train"]["seed"] == seed
        assert not (out / "runs" / method / "config.json").exists()
    # The seeds are different runs: their models differ.
    models = [SelfModel.load(out / "runs" / "softnerf" / f"seed{s}", device="cpu") for s in (0, 1)]
    assert not all(torch.equal(p, q) for p, q in zip(models[0].net.parameters(), models[1].net.parameters()))
    rows = {r[0]: r for r in table2(text) if r[1] == "ours"}
    assert list(rows) == ["w/o error-guide", "SoftNeRF"]
    n_measured = 0
    for method, name in zip(SEEDS_ROWS, rows):
        docs = [metrics_doc(out, f"runs/{method}/seed{s}") for s in (0, 1)]
        assert rows[name][2] == "2"
        for (key, _, d), cell in zip(TABLE_COLUMNS, rows[name][3:]):
            summary, metric = TABLE_SOURCES[key]
            a, b = (doc[summary][metric] for doc in docs)
            if a is None or b is None:  # inf (an empty mesh) or not measured
                assert "±" not in cell, (method, key)
                continue
            # two values: mean (a + b) / 2, sample std |a - b| / sqrt(2)
            assert cell == f"{(a + b) / 2:.{d}f} ± {abs(a - b) / math.sqrt(2):.{d}f}", (method, key)
            n_measured += 1
    assert n_measured >= 8  # the ratios, F-scores and mask metrics are always finite
    assert "Per seed:" in text and "mean ± sample standard deviation (ddof 1)" in text
    # the tests behind the sentences, one table per pair
    assert "### SoftNeRF vs w/o error-guide" in text
    sig = results["significance"]["softnerf vs softnerf_no_error_guide"]
    assert set(sig) >= {"completion_ratio_2cm", "completion_ratio_2cm_pred_to_gt", "fscore_5mm", "mask_iou"}
    for c in sig.values():
        assert c["verdict"] in ("better", "worse", "not distinguishable")
        assert (c["verdict"] == "not distinguishable") == (c["p"] is None or c["p"] > 0.05)
    assert "SoftNeRF vs w/o error-guide (n=2 seeds): " in text


def test_two_seeds_curves_have_a_band_over_the_seeds_and_resume_keeps_the_layout(
    two_seeds, tiny_data, tmp_path
):
    out, results = two_seeds
    curves = json.loads((out / "curves.json").read_text())
    for method in SEEDS_ROWS:
        per_seed = [results["methods"][method]["runs"][s]["curve"] for s in ("0", "1")]
        for i, point in enumerate(curves[method]):
            assert point["n"] == 2
            values = [c[i]["completion_ratio_2cm"] for c in per_seed]
            assert point["completion_ratio_2cm"] == pytest.approx(sum(values) / 2)
            assert point["completion_ratio_2cm_min"] == min(values)
            assert point["completion_ratio_2cm_max"] == max(values)
    with (out / "curves.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {(r["method"], r["seed"]) for r in rows} == {(m, s) for m in SEEDS_ROWS for s in ("0", "1")}
    png = out / results["figures"]["convergence"]
    assert png.read_bytes()[:8] == PNG_SIGNATURE
    assert "bands: min-max over the seeds" in (out / "report.md").read_text()
    copy = Path(shutil.copytree(out, tmp_path / "copy"))
    with pytest.raises(ValueError, match="seeds"):
        reproduce(tiny_data, copy, budget=SEEDS_BUDGET, methods=SEEDS_ROWS, progress=False, resume=True)
    again = reproduce(tiny_data, copy, budget=SEEDS_BUDGET, methods=SEEDS_ROWS, seeds=2, progress=False,
                      resume=True)  # fmt: skip
    assert again["resumed"] and again["significance"] == results["significance"]
    for method in SEEDS_ROWS:
        assert again["methods"][method]["table"] == results["methods"][method]["table"]


def test_seeds_run_in_separate_folders_are_gathered_by_resume(two_seeds, tiny_data, tmp_path):
    # The documented way to train seeds in parallel: seed k alone (`--seed k`, its own OUT_k), its
    # run moved to OUT/runs/<row>/seed<k>, then `--seeds N --resume` trains nothing and reports all.
    out, results = two_seeds
    alone = tmp_path / "seed1"
    first = reproduce(tiny_data, alone, budget=SEEDS_BUDGET, methods=SEEDS_ROWS, seed=1, progress=False)
    gathered = tmp_path / "gathered"
    for method in SEEDS_ROWS:
        shutil.copytree(out / "runs" / method / "seed0", gathered / "runs" / method / "seed0")
        shutil.copytree(alone / "runs" / method, gathered / "runs" / method / "seed1")
    again = reproduce(tiny_data, gathered, budget=SEEDS_BUDGET, methods=SEEDS_ROWS, seeds=2, progress=False,
                      resume=True)  # fmt: skip
    assert again["resumed"]
    for method in SEEDS_ROWS:  # nothing trained again; seed 1 alone is the two-seed run's seed 1
        runs = again["methods"][method]["runs"]
        assert runs["0"]["started"] == results["methods"][method]["runs"]["0"]["started"]
        assert runs["1"]["started"] == first["methods"][method]["runs"]["1"]["started"]
        for key in ("metrics", "table"):
            assert runs["1"][key] == results["methods"][method]["runs"]["1"][key]
        untimed = lambda curve: [{k: v for k, v in p.items() if "seconds" not in k} for p in curve]  # noqa: E731
        assert untimed(runs["1"]["curve"]) == untimed(results["methods"][method]["runs"]["1"]["curve"])
        assert again["methods"][method]["table"] == results["methods"][method]["table"]
    assert again["significance"] == results["significance"]


def test_a_one_seed_folder_of_the_first_format_is_reported_as_one_seed(reproduction, tmp_path):
    out, results = reproduction
    copy = Path(shutil.copytree(out, tmp_path / "v1"))
    v1 = json.loads((copy / "results.json").read_text())
    v1["format"] = "softnerf-reproduce/1"
    v1["methods"] = {m: row["runs"]["0"] for m, row in v1["methods"].items()}
    for record in v1["methods"].values():
        del record["table"], record["seed"]
    (copy / "results.json").write_text(json.dumps(v1))
    text = report_from_folder(copy).read_text()
    assert table2(text) == table2((out / "report.md").read_text())
    (copy / "results.json").write_text(json.dumps({**v1, "format": "other/9"}))
    with pytest.raises(ValueError, match="format"):
        report_from_folder(copy)


# ---------------------------------------------------------------- the code version


def _fake_git(monkeypatch, status: str, returncode: int = 0) -> None:
    def run(args, **kwargs):
        if "rev-parse" in args:
            return subprocess.CompletedProcess(args, 0, stdout="abc1234\n", stderr="")
        return subprocess.CompletedProcess(args, returncode, stdout=status, stderr="")

    monkeypatch.setattr(eval_report.subprocess, "run", run)


def test_report_names_the_commit_and_never_calls_a_dirty_tree_clean(monkeypatch):
    results = _results({"softnerf": {"accuracy_cm": [0.2]}})
    _fake_git(monkeypatch, " M softnerf/model/field.py\n?? notes.py\n")
    results["machine"]["code"] = git_state(eval_report.SOURCE_ROOT)
    assert results["machine"]["code"]["version"] == "abc1234+dirty" == git_version(eval_report.SOURCE_ROOT)
    text = render_report(results)
    assert "made from a tree with uncommitted changes: abc1234+dirty" in text
    assert "`M softnerf/model/field.py`" in text and "`?? notes.py`" in text
    assert "clean" not in text.lower()
    _fake_git(monkeypatch, "", returncode=128)  # git status failed: nothing says the tree is clean
    assert git_state(eval_report.SOURCE_ROOT)["dirty"]
    _fake_git(monkeypatch, "")
    results["machine"]["code"] = git_state(eval_report.SOURCE_ROOT)
    assert results["machine"]["code"] == {"commit": "abc1234", "dirty": False, "changes": [],
                                          "version": "abc1234"}  # fmt: skip
    text = render_report(results)
    assert "- Code: commit abc1234, clean tree" in text and "uncommitted changes:" not in text
    # results of before git_state: the version string alone
    results["machine"] = {**results["machine"], "code": None, "code_version": "abc1234 with local changes"}
    del results["machine"]["code"]
    assert "clean" not in render_report(results).lower()
    results["machine"]["code_version"] = "abc1234"  # the earlier check saw no change to tracked files
    text = render_report(results)
    assert "- Code: commit abc1234; no uncommitted changes to tracked files (untracked" in text
    assert "clean" not in text.lower()


def test_git_state_of_a_real_checkout(tmp_path):
    def git(*args: str) -> None:
        subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", *args],
                       check=True, capture_output=True)  # fmt: skip

    assert git_state(tmp_path) is None  # not a checkout
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-q", "-m", "one")
    state = git_state(tmp_path)
    assert not state["dirty"] and state["version"] == state["commit"] and len(state["commit"]) >= 7
    (tmp_path / "b.py").write_text("y = 2\n")  # untracked: it could be imported
    assert git_state(tmp_path)["dirty"] and git_version(tmp_path).endswith("+dirty")
    (tmp_path / "b.py").unlink()
    (tmp_path / "a.py").write_text("x = 2\n")
    assert git_state(tmp_path)["changes"] == [" M a.py"]


def test_require_clean_refuses_a_dirty_tree(monkeypatch, tiny_data, tmp_path):
    dirty = {"commit": "abc1234", "dirty": True, "changes": [], "version": "abc1234+dirty"}
    monkeypatch.setattr(reproduce_module, "git_state", lambda root: dirty)
    with pytest.raises(ValueError, match=r"require_clean: .*abc1234\+dirty"):
        reproduce(tiny_data, tmp_path / "o", budget="tiny", progress=False, require_clean=True)
    assert not (tmp_path / "o").exists()
    cmd = parse_bench(["reproduce", "--data", "d", "--out", "o", "--seeds", "3", "--require-clean"])
    assert cmd.seeds == 3 and cmd.require_clean
    with pytest.raises(ValueError, match="seeds: expected an integer >= 1"):
        reproduce(tiny_data, tmp_path / "o", budget="tiny", progress=False, seeds=0)
