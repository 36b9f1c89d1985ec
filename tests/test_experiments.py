"""The experiments: the Table II / Fig. 4 reproduction at budget "tiny" (pipeline, report, figures,
`softnerf bench`) and the demo command."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from softnerf.cli import main as cli_main
from softnerf.config import PRESETS, preset
from softnerf.data import load_dataset, simulate_dataset
from softnerf.experiments.commands import parse as parse_bench
from softnerf.experiments.reproduce import (
    BUDGETS,
    METHODS,
    ROWS,
    CurveRecorder,
    make_plan,
    reproduce,
    row_config,
    scale_schedule,
)
from softnerf.experiments.table2_report import PAPER_TABLE2, TABLE_COLUMNS, render_report
from softnerf.model import SelfModel
from softnerf.train.trainer import Trainer
from softnerf.utils import pick_evenly

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PAPER_ROWS = {  # PAPER.md, Table II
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


def table2(report: str) -> list[list[str]]:
    """The cells of the Table II rows of report.md."""
    section = report.split("## Table II", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ")]
    header, body = rows[0], rows[1:]
    assert header.startswith("| Method | Source |")
    return [[c.strip() for c in line.strip("|").split("|")] for line in body]


# ---------------------------------------------------------------- the pipeline


def test_report_holds_our_three_rows_and_the_papers_with_the_metrics_json_numbers(reproduction):
    out, results = reproduction
    rows = table2((out / "report.md").read_text())
    ours = [r for r in rows if r[1] == "ours"]
    paper = [r for r in rows if r[1] == "paper"]
    assert [r[0] for r in ours] == ["TRBST (baseline)", "w/o error-guide", "SoftNeRF"]
    assert [r[0] for r in paper] == list(PAPER_ROWS)
    for r in paper:
        assert tuple(float(x) for x in r[2:5]) == PAPER_ROWS[r[0]]
    for method, row in zip(METHODS, ours):
        mean = json.loads((out / "runs" / method / "eval_test" / "metrics.json").read_text())["mean"]
        assert len(row) == 2 + len(TABLE_COLUMNS)
        for (key, _, decimals), cell in zip(TABLE_COLUMNS, row[2:]):
            value = mean[key]
            if value is None:
                assert cell == "–", (method, key)
            else:
                assert float(cell) == pytest.approx(round(value, decimals), abs=10.0**-decimals / 2), (
                    method,
                    key,
                )
                assert cell == f"{value:.{decimals}f}"
    # The mask metrics are always measured, so some numbers are real numbers, not only dashes.
    assert all(r[2 + [k for k, _, _ in TABLE_COLUMNS].index("mask_mse")] != "–" for r in ours)


def test_report_records_command_machine_and_times(reproduction):
    out, results = reproduction
    text = (out / "report.md").read_text()
    assert "`pytest tiny reproduction`" in text
    assert str(results["machine"]["cpu"]) in text and f"torch {torch.__version__}" in text
    assert results["total_seconds"] > 0
    for method in METHODS:
        rec = results["methods"][method]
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
        assert points == results["methods"][method]["curve"]
        for p in points:
            assert 0.0 <= p["completion_ratio_2cm"] <= 100.0
            assert (p["accuracy_cm"] is None) == (p["failed"] == len(results["curve_configs"]))
    with (out / "curves.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == sum(len(p) for p in curves.values())
    for row in rows:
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
        assert again["methods"][method]["metrics"] == results["methods"][method]["metrics"]
        assert again["methods"][method]["curve"] == results["methods"][method]["curve"]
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
    assert sorted(BUDGETS) == sorted(PRESETS)
    assert all(b.name == name == b.preset for name, b in BUDGETS.items())


def test_rows_are_configs_of_the_base():
    base = preset("tiny")
    cfgs = {row: row_config(row, base) for row in ROWS}
    assert [c.method for c in cfgs.values()] == ["trbst", "softnerf", "softnerf"]
    assert [c.train.error_guide for c in cfgs.values()] == [False, False, True]
    for cfg in cfgs.values():  # nothing else changes, and the base is left as it was
        assert cfg.field == base.field and cfg.render == base.render and cfg.train.iters == base.train.iters
    assert base.train.error_guide is True and base.method == "softnerf"
    with pytest.raises(ValueError, match="unknown row"):
        row_config("nerf", base)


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


def _results(metrics: dict[str, dict]) -> dict:
    budget = {"name": "x", "preset": "fast", "iters": 10, "eval_every": 5, "curve_resolution": 64,
              "curve_points": 100, "final_resolution": 128, "final_views": 1,
              "final_points": 1000}  # fmt: skip
    machine = {"cpu": "CPU", "cores": 2, "torch": "t", "torch_threads": 1, "device": "cpu", "python": "3",
               "platform": "p"}  # fmt: skip
    dataset = {"path": "d", "train_configs": 3, "test_configs": 2, "train_images": 9, "views": 3, "width": 8,
               "height": 8}  # fmt: skip
    methods = {
        m: {"metrics": v, "curve": [{"iter": 0, "seconds": 0.0, "completion_ratio_2cm": 96.0}],
            "iterations": 10, "train_seconds": 2.0, "run": f"runs/{m}", "metrics_file": f"runs/{m}/m.json"}
        for m, v in metrics.items()
    }  # fmt: skip
    return {"command": "c", "started": "s", "finished": "f", "total_seconds": 3.0, "machine": machine,
            "dataset": dataset, "budget": budget, "methods": methods}  # fmt: skip


def test_report_text_formats_and_compares_the_given_numbers():
    soft = {
        "accuracy_cm": 0.2004,
        "completeness_cm": 0.5,
        "completion_ratio_2cm": 97.25,
        "mask_mse": 0.001234,
    }
    trbst = {"accuracy_cm": math.inf, "completeness_cm": 0.9, "completion_ratio_2cm": 50.0, "mask_mse": None}
    results = _results({"trbst": trbst, "softnerf": soft})
    results["methods"]["trbst"]["occupancy_level"] = {"level": 0.012, "iou": 0.37, "configs": [0, 2, 4, 6]}
    text = render_report(results)
    level = "TRBST's shape is its occupancy level set at 0.012, the level with the best inside-IoU (0.370)"
    assert level in text
    assert text.count("occupancy level set at") == 1  # SoftNeRF's level is fixed: no such sentence
    rows = {(r[0], r[1]): r for r in table2(text)}
    assert rows[("SoftNeRF", "ours")][2:5] == ["0.200", "0.500", "97.250"]
    assert rows[("SoftNeRF", "ours")][8] == "0.00123"
    assert rows[("TRBST (baseline)", "ours")][2] == "inf" and rows[("TRBST (baseline)", "ours")][8] == "–"
    assert "Comp. 0.500 vs 0.900 (better)" in text
    assert "Comp. ratio 97.250 vs 95.375 (met" in text and "Acc. 0.200 vs 0.241 (met" in text
    assert "Comp. 0.500 vs 0.766 (met" in text
    assert PAPER_TABLE2["softnerf"]["completion_ratio_2cm"] == 95.375
