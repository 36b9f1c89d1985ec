"""The reusable parts of reports and figures (softnerf.eval.report, softnerf.eval.plots)."""

from __future__ import annotations

import math
import sys

import numpy as np
import torch
from PIL import Image

from softnerf.eval.plots import (
    OVERLAY_BOTH,
    OVERLAY_EXTRA,
    OVERLAY_MISSED,
    figure_camera,
    mask_overlay,
)
from softnerf.eval.report import command_line, format_value, machine_info, markdown_table
from softnerf.experiments.table2_report import plot_fig4

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_format_value():
    assert format_value(None) == "–" and format_value(math.nan) == "–" and format_value(1.23456, 2) == "1.23"
    assert format_value(math.inf) == "inf" and format_value(-math.inf) == "-inf"


def test_markdown_table():
    assert markdown_table(["a", "b"], [["1", "2"]]) == "| a | b |\n|---|---|\n| 1 | 2 |"


def test_machine_info_and_command_line(monkeypatch):
    info = machine_info("cpu")
    assert info["torch"] == torch.__version__ and info["device"] == "cpu" and info["gpu"] is None
    assert info["cores"] >= 1 and info["cpu"]
    monkeypatch.setattr(sys, "argv", ["/usr/bin/softnerf", "bench", "reproduce", "--out", "a b"])
    assert command_line() == "softnerf bench reproduce --out 'a b'"


def test_mask_overlay_colours():
    gt = np.array([[1, 1, 0, 0]], dtype=bool)
    pred = np.array([[1, 0, 1, 0]], dtype=bool)
    img = mask_overlay(gt, pred).astype(float) / 255
    assert np.allclose(img[0, 0], OVERLAY_BOTH, atol=0.01)
    assert np.allclose(img[0, 1], OVERLAY_MISSED, atol=0.01)
    assert np.allclose(img[0, 2], OVERLAY_EXTRA, atol=0.01)


def test_figure_camera_sees_the_whole_box():
    box = np.array([[0.0, -0.05, -0.04], [0.2, 0.05, 0.03]])
    cam = figure_camera(box, width=120)
    corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    uv, depth = cam.project(corners)
    assert np.all(depth > 0)
    assert np.all((uv >= 0) & (uv <= [cam.width, cam.height]))


def test_convergence_plot_is_a_png_and_draws_gaps(tmp_path):
    curve = [
        {"iter": 0, "seconds": 0.0, "completion_ratio_2cm": 0.0, "chamfer_l1_cm": None},
        {"iter": 10, "seconds": 1.5, "completion_ratio_2cm": 80.0, "chamfer_l1_cm": 0.5},
    ]
    path = tmp_path / "fig.png"
    plot_fig4({"a": curve, "b": []}, path, labels={"a": "A"}, colors={"a": "tab:red"})
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    with Image.open(path) as im:
        assert im.width > 200
