"""Evaluation: metrics against analytic answers, mesh extraction, evaluate() on a fake model/dataset."""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from scipy.integrate import quad
from scipy.spatial import cKDTree

from softnerf.config import tiny
from softnerf.data.labelled import labelled_points
from softnerf.eval import commands
from softnerf.eval.body import fit_body
from softnerf.eval.evaluate import evaluate, format_table, markdown_table, sorted_configs
from softnerf.eval.metrics import (
    ALL_KEYS,
    MESH_KEYS,
    SHAPE_KEYS,
    WRONG_DIRECTION_DEG,
    bend_angle,
    mask_metrics,
    mean_metrics,
    mesh_metrics,
    point_metrics,
    sample_surface,
    shape_metrics,
    summary_metrics,
    worst_value,
)
from softnerf.eval.plots import SHAPE_VIEWS, shape_figures
from softnerf.experiments.demo import report_lines
from softnerf.model import SelfModel
from softnerf.render.mesh import extract_mesh, extract_mesh_occupancy, sample_grid

N = 20_000  # surface samples in these tests (the default, 200k, is slower)


def sphere(radius: float, center=(0.0, 0.0, 0.0), subdivisions: int = 4) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(center)
    return m


def hemisphere(radius: float, n_lat: int = 48, n_lon: int = 192) -> trimesh.Trimesh:
    """The upper half (z >= 0) of a sphere, its rim exactly on the equator."""
    theta = np.linspace(0, math.pi / 2, n_lat + 1)[1:]
    phi = np.linspace(0, 2 * math.pi, n_lon, endpoint=False)
    t, f = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(f), np.sin(t) * np.sin(f), np.cos(t)], -1).reshape(-1, 3)
    verts = np.vstack([[0.0, 0.0, 1.0], ring]) * radius
    j = np.arange(n_lon)
    faces = [np.stack([np.zeros(n_lon, int), 1 + j, 1 + (j + 1) % n_lon], -1)]
    for i in range(n_lat - 1):
        a, b = 1 + i * n_lon + j, 1 + i * n_lon + (j + 1) % n_lon
        faces += [np.stack([a, a + n_lon, b + n_lon], -1), np.stack([a, b + n_lon, b], -1)]
    return trimesh.Trimesh(verts, np.vstack(faces), process=False)


# ---------------------------------------------------------------- 3D metrics


def test_concentric_spheres_accuracy_and_completeness_equal_the_gap():
    r, d = 0.05, 0.003
    got = mesh_metrics(sphere(r), sphere(r + d), n_points=N)
    # NN to a sample of the other sphere: sqrt(d^2 + tangential offset^2), offset ~ half the spacing.
    assert got["accuracy_cm"] == pytest.approx(100 * d, rel=0.04)
    assert got["completeness_cm"] == pytest.approx(100 * d, rel=0.04)
    assert got["chamfer_l1_cm"] == pytest.approx(100 * d, rel=0.04)
    assert got["completion_ratio_2cm"] == pytest.approx(100.0)
    assert got["fscore_2mm"] == pytest.approx(0.0, abs=0.5)  # every point is ~3 mm off
    assert got["fscore_5mm"] == pytest.approx(100.0, abs=0.5)


def test_hemisphere_cap_completion_ratio_and_completeness_match_geometry():
    r, t = 0.2, 0.02
    gt = sphere(r, subdivisions=5)
    cap = hemisphere(r)
    assert cap.area == pytest.approx(2 * math.pi * r**2, rel=0.002)
    got = mesh_metrics(cap, gt, n_points=50_000, shape=False)  # a sphere has no tip
    # A gt point at angle phi below the rim is 2 r sin(phi / 2) from it (chord); the band within t
    # of the rim holds sin(phi0) / 2 of the sphere's area, phi0 = 2 asin(t / 2r).
    phi0 = 2 * math.asin(t / (2 * r))
    assert got["completion_ratio_2cm"] == pytest.approx(100 * (0.5 + 0.5 * math.sin(phi0)), abs=1.0)
    assert 50.0 < got["completion_ratio_2cm"] < 60.0
    mean_missing, _ = quad(lambda phi: 2 * r * math.sin(phi / 2) * math.cos(phi), 0, math.pi / 2)
    assert got["completeness_cm"] == pytest.approx(100 * 0.5 * mean_missing, rel=0.05)
    # Every predicted point lies on the ground truth: Accuracy is only the sampling bias.
    assert got["accuracy_cm"] < 0.1 * got["completeness_cm"]


def test_identical_meshes_give_near_zero_and_full_fscore():
    m = sphere(0.05)
    got = mesh_metrics(m, m.copy(), n_points=N)
    # Only the sampling bias is left: the mean nearest-neighbour distance of a uniform (Poisson)
    # sample of density n / area is 0.5 sqrt(area / n).
    bias_cm = 100 * 0.5 * math.sqrt(m.area / N)
    assert got["accuracy_cm"] == pytest.approx(bias_cm, rel=0.1)
    assert got["completeness_cm"] == pytest.approx(bias_cm, rel=0.1)
    assert got["fscore_2mm"] > 99.5 and got["fscore_5mm"] == pytest.approx(100.0)
    assert got["completion_ratio_2cm"] == pytest.approx(100.0)


def test_metrics_are_seeded():
    a = mesh_metrics(sphere(0.05), sphere(0.052), n_points=5000, seed=3)
    b = mesh_metrics(sphere(0.05), sphere(0.052), n_points=5000, seed=3)
    assert a == b


@pytest.mark.parametrize(
    "pred",
    [
        None,
        trimesh.Trimesh(),
        trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [2, 0, 0]], faces=[[0, 1, 2]], process=False),
    ],
    ids=["none", "no-faces", "zero-area"],
)
def test_empty_or_degenerate_prediction_gives_inf_and_zero_with_a_warning(pred, caplog):
    with caplog.at_level(logging.WARNING):
        got = mesh_metrics(pred, sphere(0.05), n_points=N)
    assert got["accuracy_cm"] == math.inf and got["completeness_cm"] == math.inf
    assert got["chamfer_l1_cm"] == math.inf
    assert got["completion_ratio_2cm"] == 0.0 and got["fscore_2mm"] == 0.0 and got["fscore_5mm"] == 0.0
    assert "empty or degenerate" in caplog.text


def test_empty_ground_truth_is_an_error():
    with pytest.raises(ValueError, match="gt"):
        mesh_metrics(sphere(0.05), trimesh.Trimesh())


# ---------------------------------------------------------------- finer 3D metrics (issue 12)


def test_fscore_1mm_sees_a_gap_of_one_and_a_half_millimetres():
    r = 0.02  # 20k points on 0.005 m^2: sample spacing 0.5 mm, far below the gaps
    near = mesh_metrics(sphere(r), sphere(r + 0.0003), n_points=N, shape=False)
    far = mesh_metrics(sphere(r), sphere(r + 0.0015), n_points=N, shape=False)
    assert near["fscore_1mm"] > 99.0 and near["fscore_2mm"] == pytest.approx(100.0)
    assert far["fscore_1mm"] < 1.0 and far["fscore_2mm"] > 99.0
    # every point is about the gap away in both directions: the 95th percentile is just above it
    assert 1.5 < far["p95_pred_to_gt_mm"] < 2.0 and 1.5 < far["p95_gt_to_pred_mm"] < 2.0


def test_hemisphere_p95_and_the_completion_ratio_in_both_directions():
    r, t = 0.1, 0.02
    gt_points = sample_surface(sphere(r, subdivisions=5), N, seed=1)
    cap_points = sample_surface(hemisphere(r), N // 2, seed=0)
    got = point_metrics(cap_points, gt_points)
    # gt -> pred: half the sphere is covered; a missing gt point at angle phi below the rim is
    # 2 r sin(phi / 2) away, and the missing half's area below phi is sin(phi) of it: its 90th
    # percentile (the whole sphere's 95th) is at sin(phi) = 0.9.
    assert got["p95_gt_to_pred_mm"] == pytest.approx(1000 * 2 * r * math.sin(math.asin(0.9) / 2), rel=0.03)
    # every predicted point is on the ground truth: only the sampling bias (spacing 2.5 mm here) is left
    assert got["p95_pred_to_gt_mm"] < 0.05 * got["p95_gt_to_pred_mm"]
    assert got["completion_ratio_2cm_pred_to_gt"] == pytest.approx(100.0)
    phi0 = 2 * math.asin(t / (2 * r))
    assert got["completion_ratio_2cm"] == pytest.approx(100 * (0.5 + 0.5 * math.sin(phi0)), abs=1.5)
    # the other way round: a whole sphere predicted for a half one; extra surface lowers pred -> gt only
    swapped = point_metrics(gt_points, cap_points)
    assert swapped["completion_ratio_2cm_pred_to_gt"] == pytest.approx(got["completion_ratio_2cm"], abs=0.5)
    assert swapped["completion_ratio_2cm"] == pytest.approx(100.0)
    assert swapped["p95_pred_to_gt_mm"] == pytest.approx(got["p95_gt_to_pred_mm"], rel=0.02)


def arc(length: float, bend_deg: float = 0.0, toward=(0.0, 1.0, 0.0), n: int = 241):
    """Centreline points (n, 3) and unit tangents of a planar arc from the origin along +X, bending by
    `bend_deg` in total toward `toward` (a unit vector normal to X)."""
    s = np.linspace(0.0, length, n)
    x, side = np.array([1.0, 0.0, 0.0]), np.asarray(toward, dtype=np.float64)
    if bend_deg == 0:
        return np.outer(s, x), np.tile(x, (n, 1))
    k = math.radians(bend_deg) / length
    c = np.outer(np.sin(k * s) / k, x) + np.outer((1 - np.cos(k * s)) / k, side)
    return c, np.outer(np.cos(k * s), x) + np.outer(np.sin(k * s), side)


def tube(length: float, radius: float, bend_deg: float = 0.0, toward=(0.0, 1.0, 0.0), n_around: int = 48):
    """A watertight tube of constant radius with flat ends around `arc(...)`; its tip (the end face's
    centre) is the arc's end point."""
    c, t = arc(length, bend_deg, toward)
    normal = np.cross([1.0, 0.0, 0.0], toward)  # of the bend's plane, the same all along
    d1 = np.cross(normal, t)
    th = np.linspace(0, 2 * math.pi, n_around, endpoint=False)
    rings = c[:, None] + radius * (
        np.cos(th)[None, :, None] * d1[:, None] + np.sin(th)[None, :, None] * normal
    )
    K, j = len(c), np.arange(n_around)
    a = np.arange(K - 1)[:, None] * n_around + j
    b = np.arange(K - 1)[:, None] * n_around + (j + 1) % n_around
    faces = [
        np.stack([a, b, b + n_around], -1).reshape(-1, 3),
        np.stack([a, b + n_around, a + n_around], -1).reshape(-1, 3),
    ]
    faces += [np.stack([np.full(n_around, K * n_around), (j + 1) % n_around, j], -1)]
    last = (K - 1) * n_around
    faces += [np.stack([np.full(n_around, K * n_around + 1), last + j, last + (j + 1) % n_around], -1)]
    mesh = trimesh.Trimesh(np.vstack([rings.reshape(-1, 3), c[:1], c[-1:]]), np.vstack(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def tube_tip(length: float, bend_deg: float = 0.0, toward=(0.0, 1.0, 0.0)) -> np.ndarray:
    return arc(length, bend_deg, toward)[0][-1]


L_TUBE, R_TUBE, BEND = 0.15, 0.006, 45.0


@pytest.mark.parametrize(
    "length, bend, toward",
    [(L_TUBE, BEND, (0.0, 1.0, 0.0)), (L_TUBE, 0.0, (0.0, 1.0, 0.0)), (0.2, 240.0, (0.0, 0.0, -1.0))],
    ids=["bent", "straight", "curled-past-the-base-plane"],
)
def test_body_tip_and_coordinate_on_analytic_tubes(length, bend, toward):
    m = tube(length, R_TUBE, bend, toward)
    assert m.is_watertight
    points = sample_surface(m, N, seed=3)
    body = fit_body(points)
    assert body.connected.all()
    assert np.linalg.norm(body.tip - tube_tip(length, bend, toward)) < 1.5e-3
    assert body.length == pytest.approx(length, abs=2e-3)
    # the body coordinate is the normalised arclength of the nearest centreline point
    c, _ = arc(length, bend, toward, n=2001)
    _, i = cKDTree(c).query(points)
    assert np.abs(body.coordinate - i / 2000).mean() < 0.01
    if bend == 240.0:  # the body's point farthest from the base is not the tip, by 1 cm and more
        assert np.linalg.norm(body.tip) < np.linalg.norm(points, axis=1).max() - 0.01


def test_capsule_tip_is_its_pole():
    r, h = 0.008, 0.12
    m = trimesh.creation.capsule(height=h, radius=r)  # along z, centred: turn it to +X, base at x = 0
    m.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))
    m.apply_translation([h / 2 + r, 0, 0])
    body = fit_body(sample_surface(m, N, seed=0))
    assert body.tip == pytest.approx([h + 2 * r, 0.0, 0.0], abs=1e-3)


@pytest.mark.parametrize(
    "pred, error, along",
    [
        (tube(L_TUBE, R_TUBE, BEND), 0.0, 0.0),
        # same curvature, 1 cm shorter or longer: the tip moves 1 cm along the body
        (tube(L_TUBE - 0.01, R_TUBE, BEND * (L_TUBE - 0.01) / L_TUBE), 10.0, -10.0),
        (tube(L_TUBE + 0.01, R_TUBE, BEND * (L_TUBE + 0.01) / L_TUBE), 10.0, 10.0),
        # bent the other way: the tips are mirror images across the X axis
        (tube(L_TUBE, R_TUBE, BEND, (0.0, -1.0, 0.0)), 2000 * tube_tip(L_TUBE, BEND)[1], None),
        (tube(L_TUBE, R_TUBE, 0.0), 1000 * np.linalg.norm(tube_tip(L_TUBE) - tube_tip(L_TUBE, BEND)), None),
    ],
    ids=["same", "short", "long", "bent-the-other-way", "straight"],
)
def test_tip_error_grows_when_the_tip_is_short_long_or_bent_the_other_way(pred, error, along):
    gt_points = sample_surface(tube(L_TUBE, R_TUBE, BEND), N, seed=1)
    got = shape_metrics(sample_surface(pred, N, seed=0), gt_points)
    if error == 0.0:
        assert got["tip_error_mm"] < 1.0  # two samplings of one mesh: the estimate's own noise
    else:
        assert got["tip_error_mm"] == pytest.approx(error, abs=1.0)
    if along is not None:
        assert got["tip_along_mm"] == pytest.approx(along, abs=1.0)


def test_errors_along_the_arclength_locate_a_missing_last_fifth():
    gt = tube(L_TUBE, R_TUBE)
    short = tube(0.8 * L_TUBE, R_TUBE)
    got = mesh_metrics(short, gt, n_points=N)
    # the gt points past 0.8 L (side wall, and the end face 0.2 L from the short tube's end face) are
    # as far from the prediction as their distance along the axis to its end.
    side, disk = 2 * math.pi * R_TUBE * 0.2 * L_TUBE, math.pi * R_TUBE**2
    expected = (side * 0.1 * L_TUBE + disk * 0.2 * L_TUBE) / (side + disk)
    assert got["completeness_last20_mm"] == pytest.approx(1000 * expected, rel=0.05)
    assert got["completeness_base_mm"] < 0.5 and got["completeness_middle_mm"] < 0.5
    assert got["tip_error_mm"] == pytest.approx(1000 * 0.2 * L_TUBE, abs=1.0)
    assert got["tip_along_mm"] == pytest.approx(-1000 * 0.2 * L_TUBE, abs=1.0)
    assert got["p95_gt_to_pred_mm"] > 20.0 and got["p95_pred_to_gt_mm"] < 1.0


def test_failed_prediction_gives_inf_shape_errors():
    got = mesh_metrics(None, tube(L_TUBE, R_TUBE), n_points=1000)
    assert set(got) == set(MESH_KEYS + SHAPE_KEYS)
    assert got["tip_error_mm"] == math.inf and got["completeness_last20_mm"] == math.inf
    assert got["fscore_1mm"] == 0.0 and got["completion_ratio_2cm_pred_to_gt"] == 0.0
    assert math.isnan(got["tip_along_mm"])


def test_summary_median_and_worst_follow_each_keys_direction():
    per = {
        "0": {"tip_error_mm": 1.0, "tip_along_mm": -4.0, "fscore_2mm": 90.0},
        "1": {"tip_error_mm": 7.0, "tip_along_mm": 2.0, "fscore_2mm": 60.0},
        "2": {"tip_error_mm": 3.0, "tip_along_mm": math.nan, "fscore_2mm": 80.0},
    }
    got = summary_metrics(per)
    assert got["mean"]["tip_error_mm"] == pytest.approx(11 / 3)
    assert got["median"]["tip_error_mm"] == 3.0 and got["worst"]["tip_error_mm"] == 7.0
    assert got["worst_config"]["tip_error_mm"] == "1"
    assert got["worst"]["fscore_2mm"] == 60.0 and got["worst_config"]["fscore_2mm"] == "1"
    assert got["worst"]["tip_along_mm"] == -4.0 and got["median"]["tip_along_mm"] == -1.0
    per["3"] = {"tip_error_mm": math.inf, "tip_along_mm": math.nan, "fscore_2mm": 0.0}
    got = summary_metrics(per)
    assert got["worst"]["tip_error_mm"] == math.inf and got["worst_config"]["tip_error_mm"] == "3"
    assert got["median"]["tip_error_mm"] == 5.0 and got["mean"]["tip_error_mm"] == pytest.approx(11 / 3)
    assert worst_value("tip_error_mm", [math.nan]) != worst_value("tip_error_mm", [math.nan])  # NaN


def test_table_is_sorted_by_tip_error_worst_first():
    per = {
        "3": {"tip_error_mm": 2.0, "fscore_2mm": 90.0},
        "5": {"tip_error_mm": math.nan, "fscore_2mm": math.nan},  # no ground truth: last
        "7": {"tip_error_mm": 9.5, "fscore_2mm": 40.0},
        "8": {"tip_error_mm": math.inf, "fscore_2mm": 0.0},  # failed mesh: first
    }
    assert sorted_configs(per) == ["8", "7", "3", "5"]
    lines = format_table(per).splitlines()
    assert [ln.split()[0] for ln in lines[2:6]] == ["8", "7", "3", "5"]
    assert [ln.split()[0] for ln in lines[-3:]] == ["mean", "median", "worst"]
    assert lines[0].split()[:3] == ["config", "tip", "mm"]
    md = markdown_table(per).splitlines()
    assert md[2].startswith("| 8 | inf |") and md[-1].startswith("| **worst** | inf |")


# ---------------------------------------------------------------- 2D metrics


def test_mask_metrics_known_masks():
    gt = np.zeros((20, 20), bool)
    gt[0:10, 0:10] = True  # 100 px
    shifted = np.zeros((20, 20), bool)
    shifted[0:10, 5:15] = True  # overlap 50, union 150
    got = mask_metrics(shifted, gt)
    assert got["mask_iou"] == pytest.approx(100 / 3)
    assert got["mask_mse"] == pytest.approx(100 / 400)  # 50 + 50 wrong pixels
    soft = gt * 0.8  # right side of 0.5 everywhere, off by 0.2 on the robot
    got = mask_metrics(soft, gt)
    assert got["mask_iou"] == pytest.approx(100.0)
    assert got["mask_mse"] == pytest.approx(0.04 * 100 / 400)
    half = np.full((20, 20), 0.5)  # 0.5 is not > 0.5: predicted empty
    assert mask_metrics(half, gt)["mask_iou"] == 0.0
    assert mask_metrics(np.zeros((4, 4)), np.zeros((4, 4), bool)) == {"mask_mse": 0.0, "mask_iou": 100.0}


def test_mask_metrics_bad_input():
    gt = np.zeros((4, 4), bool)
    with pytest.raises(ValueError, match="shape"):
        mask_metrics(np.zeros((4, 5)), gt)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        mask_metrics(np.full((4, 4), 1.5), gt)
    with pytest.raises(ValueError, match="finite"):
        mask_metrics(np.full((4, 4), np.nan), gt)


def test_mean_metrics_leaves_out_inf_and_nan():
    per = {
        "0": {"accuracy_cm": 1.0, "completion_ratio_2cm": 90.0, "mask_mse": 0.1},
        "1": {"accuracy_cm": math.inf, "completion_ratio_2cm": 0.0, "mask_mse": 0.3},
        "2": {"accuracy_cm": 3.0, "completion_ratio_2cm": 60.0, "mask_mse": math.nan},
    }
    got = mean_metrics(per)
    assert got["accuracy_cm"] == pytest.approx(2.0)
    assert got["completion_ratio_2cm"] == pytest.approx(50.0)
    assert got["mask_mse"] == pytest.approx(0.2)
    assert mean_metrics({"0": {"a": math.inf}})["a"] == math.inf
    assert math.isnan(mean_metrics({"0": {"a": math.nan}})["a"])


# ---------------------------------------------------------------- mesh extraction

CENTER = torch.tensor([0.011, -0.007, 0.004])
BOUNDS = np.array([[-0.08, -0.08, -0.08], [0.08, 0.08, 0.08]])


def sphere_sdf(radius: float):
    return lambda p: (p - CENTER.to(p.device)).norm(dim=-1) - radius


def capsule_sdf(p: torch.Tensor) -> torch.Tensor:
    """A bent-free capsule along x from -0.05 to 0.05, radius 0.012."""
    a = torch.tensor([-0.05, 0.0, 0.0])
    b = torch.tensor([0.05, 0.0, 0.0])
    t = ((p - a) @ (b - a) / (b - a).dot(b - a)).clamp(0, 1)
    return (p - (a + t[:, None] * (b - a))).norm(dim=-1) - 0.012


def test_extract_sphere_radius_volume_and_outward_normals():
    r = 0.05
    m = extract_mesh(sphere_sdf(r), BOUNDS, resolution=80, coarse_resolution=20)
    dist = np.linalg.norm(m.vertices - CENTER.numpy(), axis=1)
    h = 0.16 / 79
    assert np.abs(dist - r).max() < 0.1 * h
    assert m.is_watertight
    assert m.volume == pytest.approx(4 / 3 * math.pi * r**3, rel=0.01)  # positive: normals point out
    assert m.volume > 0


def small_sphere_sdf(p: torch.Tensor) -> torch.Tensor:
    """Radius 4 mm around the centre of a coarse block (13 coarse points: blocks of 8 cells of
    0.16 / 96 m): no coarse point is inside, only the distance test can find it."""
    c = torch.tensor([-0.08 + 8 * 0.16 / 96 * 4.5] * 3)
    return (p - c).norm(dim=-1) - 0.004


@pytest.mark.parametrize(
    "fn, coarse",
    [(sphere_sdf(0.05), 25), (capsule_sdf, 25), (small_sphere_sdf, 13)],
    ids=["sphere", "capsule", "small-sphere"],
)
def test_coarse_to_fine_matches_dense(fn, coarse):
    dense = sample_grid(fn, BOUNDS, resolution=97, coarse_to_fine=False)
    fine = sample_grid(fn, BOUNDS, resolution=97, coarse_resolution=coarse)
    assert fine.n_queries < 0.5 * dense.n_queries
    assert np.array_equal(fine.values[fine.refined], dense.values[fine.refined])
    assert np.array_equal(np.sign(fine.values), np.sign(dense.values))
    md = extract_mesh(fn, BOUNDS, resolution=97, coarse_to_fine=False)
    mf = extract_mesh(fn, BOUNDS, resolution=97, coarse_resolution=coarse)
    assert len(md.faces) == len(mf.faces) > 0
    assert np.allclose(np.sort(md.vertices, axis=0), np.sort(mf.vertices, axis=0))


def test_occupancy_mode_extracts_the_threshold_surface():
    r, eps = 0.04, 0.004

    def occ(p):  # inside high, 0.5 at radius r
        return torch.sigmoid((r - (p - CENTER).norm(dim=-1)) / eps)

    for m in (
        extract_mesh(occ, BOUNDS, resolution=64, level=0.5, inside="positive", coarse_resolution=16),
        extract_mesh_occupancy(occ, BOUNDS, resolution=64, threshold=0.5, coarse_resolution=16),
        extract_mesh(occ, BOUNDS, resolution=64, level=0.5, inside="positive", coarse_to_fine=False),
    ):
        assert m.volume == pytest.approx(4 / 3 * math.pi * r**3, rel=0.02)
        assert np.linalg.norm(m.vertices - CENTER.numpy(), axis=1).mean() == pytest.approx(r, rel=0.01)


def test_no_zero_crossing_gives_empty_mesh_and_warning(caplog):
    with caplog.at_level(logging.WARNING):
        m = extract_mesh(lambda p: p.norm(dim=-1) + 1.0, BOUNDS, resolution=32)
    assert isinstance(m, trimesh.Trimesh) and len(m.faces) == 0
    assert "no level-set crossing" in caplog.text and "outside everywhere" in caplog.text
    with caplog.at_level(logging.WARNING):
        m = extract_mesh(lambda p: torch.full((len(p),), float("nan")), BOUNDS, resolution=32)
    assert len(m.faces) == 0 and "NaN" in caplog.text


def test_nan_away_from_the_surface_is_treated_as_outside(caplog):
    base = sphere_sdf(0.04)

    def sdf(p):
        v = base(p)
        return torch.where(p[:, 0] > 0.07, torch.full_like(v, float("nan")), v)

    with caplog.at_level(logging.WARNING):
        m = extract_mesh(sdf, BOUNDS, resolution=64, coarse_resolution=16)
    assert m.volume == pytest.approx(4 / 3 * math.pi * 0.04**3, rel=0.01)
    assert "NaN" in caplog.text


def test_largest_component_and_query_contract():
    calls = []

    def two_spheres(p):
        calls.append((p.shape, p.dtype, p.device.type))
        a = (p - torch.tensor([-0.04, 0.0, 0.0])).norm(dim=-1) - 0.03
        b = (p - torch.tensor([0.05, 0.0, 0.0])).norm(dim=-1) - 0.015
        return torch.minimum(a, b)

    both = extract_mesh(two_spheres, BOUNDS, resolution=64, chunk=5000, coarse_resolution=16)
    assert calls and all(
        s[0] <= 5000 and s[1] == 3 and d == torch.float32 and dev == "cpu" for s, d, dev in calls
    )
    big = extract_mesh(two_spheres, BOUNDS, resolution=64, largest_component=True, coarse_resolution=16)
    assert both.volume == pytest.approx(4 / 3 * math.pi * (0.03**3 + 0.015**3), rel=0.02)
    assert big.volume == pytest.approx(4 / 3 * math.pi * 0.03**3, rel=0.02)


def test_bad_bounds_and_field_output():
    with pytest.raises(ValueError, match="bounds"):
        extract_mesh(sphere_sdf(0.05), np.zeros((2, 3)), resolution=16)
    with pytest.raises(ValueError, match="inside"):
        extract_mesh(sphere_sdf(0.05), BOUNDS, resolution=16, inside="out")
    with pytest.raises(ValueError, match="sdf_fn"):
        extract_mesh(lambda p: p, BOUNDS, resolution=16)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_extract_on_cuda_matches_cpu():
    m_cpu = extract_mesh(sphere_sdf(0.05), BOUNDS, resolution=64)
    m_gpu = extract_mesh(sphere_sdf(0.05), BOUNDS, resolution=64, device="cuda")
    assert len(m_cpu.faces) == len(m_gpu.faces)
    assert np.allclose(np.sort(m_cpu.vertices, axis=0), np.sort(m_gpu.vertices, axis=0), atol=1e-6)


# ---------------------------------------------------------------- evaluate() on fakes


@dataclass
class FakeCamera:
    """A pinhole at distance `dist` on +z, looking at the origin."""

    dist: float = 0.4
    f: float = 200.0
    width: int = 64
    height: int = 64

    def disk(self, radius: float) -> np.ndarray:
        """The silhouette of a sphere of `radius` at the origin: a disk of radius f R / sqrt(D^2 - R^2)."""
        rho = self.f * radius / math.sqrt(self.dist**2 - radius**2)
        v, u = np.mgrid[0 : self.height, 0 : self.width] + 0.5
        return (u - self.width / 2) ** 2 + (v - self.height / 2) ** 2 < rho**2


@dataclass
class FakeFrame:
    camera: FakeCamera
    cable_lengths: np.ndarray
    config: int
    split: str
    mask_path: str | None = ""


@dataclass
class FakeDataset:
    """Sphere robots: config c has ground-truth radius cable_lengths[0]."""

    root: Path
    frames: list[FakeFrame] = field(default_factory=list)
    real: set[int] = field(default_factory=set)
    scene_box: np.ndarray = field(default_factory=lambda: np.array([[-0.1] * 3, [0.1] * 3]))

    def configs(self, split: str) -> dict[int, np.ndarray]:
        return {f.config: f.cable_lengths for f in self.frames if f.split == split}

    def load_mask(self, frame: FakeFrame) -> np.ndarray:
        if frame.mask_path is None:
            raise ValueError("frame has no mask")
        return frame.camera.disk(float(frame.cable_lengths[0]))

    def mesh_path(self, config: int) -> Path | None:
        if config in self.real:
            return None
        path = self.root / "meshes" / f"c{config:03d}.ply"
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            r = float(self.configs("test").get(config, self.configs("train").get(config))[0])
            sphere(r).export(path)
        return path


class FakeModel:
    """Predicts a sphere `offset` larger than the truth; no surface for cable lengths[1] < 0."""

    def __init__(self, offset: float):
        self.offset = offset

    def mesh(self, cable_lengths: np.ndarray, resolution: int = 256) -> trimesh.Trimesh:
        r = float(cable_lengths[0]) + self.offset
        if cable_lengths[1] < 0:
            r = -1.0
        return extract_mesh(lambda p: p.norm(dim=-1) - r, BOUNDS, resolution=resolution)

    def render(self, camera: FakeCamera, cable_lengths: np.ndarray, with_rgb: bool = True) -> dict:
        mask = camera.disk(float(cable_lengths[0]) + self.offset).astype(np.float32)
        return {"rgb": np.repeat(mask[..., None], 3, axis=-1), "mask": mask}


def make_dataset(root: Path) -> FakeDataset:
    ds = FakeDataset(root=root, real={2})
    lengths = {0: [0.04, 0.0], 1: [0.05, -1.0], 2: [0.045, 0.0], 3: [0.03, 0.0]}
    for c, ls in lengths.items():
        for v in range(3):
            split = "train" if c == 3 else "test"
            ds.frames.append(FakeFrame(FakeCamera(dist=0.4 + 0.05 * v), np.array(ls), c, split))
    ds.frames.append(FakeFrame(FakeCamera(), np.array(lengths[0]), 0, "test", mask_path=None))  # left out
    return ds


def test_evaluate_known_answers_and_metrics_json_shape(tmp_path, caplog):
    offset = 0.003
    ds = make_dataset(tmp_path / "data")
    out = tmp_path / "eval"
    with caplog.at_level(logging.WARNING):
        res = evaluate(
            FakeModel(offset), ds, split="test", resolution=64, out=out, views=2, progress=False, n_points=N
        )
    doc = json.loads((out / "metrics.json").read_text())
    assert set(doc) == {"per_config", "mean", "median", "worst", "worst_config"}
    assert set(doc["per_config"]) == {"0", "1", "2"}
    for m in [*doc["per_config"].values(), doc["mean"], doc["median"], doc["worst"], doc["worst_config"]]:
        assert set(m) == set(ALL_KEYS)
    assert doc["worst"]["tip_error_mm"] is None and doc["worst_config"]["tip_error_mm"] == "1"  # failed

    c0 = res["per_config"]["0"]
    assert c0["accuracy_cm"] == pytest.approx(100 * offset, rel=0.05)
    assert c0["completeness_cm"] == pytest.approx(100 * offset, rel=0.05)
    assert c0["completion_ratio_2cm"] == pytest.approx(100.0)
    assert c0["fscore_5mm"] == pytest.approx(100.0, abs=0.5)
    # Disk radii rho ~ f R / D: IoU = (R / (R + offset))^2 up to pixels on the rim.
    assert c0["mask_iou"] == pytest.approx(100 * (0.04 / 0.043) ** 2, abs=4.0)
    assert 0 < c0["mask_mse"] < 0.05
    assert (out / "meshes" / "c000.ply").is_file()

    c1 = res["per_config"]["1"]  # the model predicts nothing: failed 3D metrics, file holds null
    assert c1["accuracy_cm"] == math.inf and c1["completion_ratio_2cm"] == 0.0
    assert doc["per_config"]["1"]["accuracy_cm"] is None
    assert not (out / "meshes" / "c001.ply").exists()

    c2 = res["per_config"]["2"]  # no ground-truth mesh (real robot): 2D only
    assert math.isnan(c2["accuracy_cm"]) and doc["per_config"]["2"]["completeness_cm"] is None
    assert c2["mask_iou"] == pytest.approx(100 * (0.045 / 0.048) ** 2, abs=4.0)

    # Mean: inf of config 1 left out of distances, its 0 % kept in the ratio.
    assert res["mean"]["accuracy_cm"] == pytest.approx(c0["accuracy_cm"])
    assert res["mean"]["completion_ratio_2cm"] == pytest.approx(50.0)
    assert doc["mean"]["mask_iou"] == pytest.approx(
        np.mean([res["per_config"][c]["mask_iou"] for c in "012"])
    )


def test_evaluate_rejects_an_empty_split(tmp_path):
    with pytest.raises(ValueError, match="split"):
        evaluate(FakeModel(0.0), make_dataset(tmp_path), split="val", progress=False)


# ---------------------------------------------------------------- commands


class FakeSelfModel(FakeModel):
    loaded: list = []

    @classmethod
    def load(cls, run: Path, device: str = "auto") -> FakeSelfModel:
        cls.loaded.append((Path(run), device))
        return cls(0.002)


def test_commands_evaluate_and_mesh(tmp_path, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    (tmp_path / "data").mkdir()
    ds = make_dataset(tmp_path / "data")
    # Stand-ins for the model and the dataset reader, so this test needs only the eval stage.
    monkeypatch.setattr(commands, "SelfModel", FakeSelfModel)
    monkeypatch.setattr(commands, "load_dataset", lambda root: ds)

    commands.evaluate(run, tmp_path / "data", resolution=48, views=1, device="cpu")
    doc = json.loads((run / "eval_test" / "metrics.json").read_text())
    assert set(doc["per_config"]) == {"0", "1", "2"}
    assert FakeSelfModel.loaded[-1] == (run, "cpu")
    for name, *_ in SHAPE_VIEWS:  # the shape pictures, as the demo has them
        assert Image.open(run / "eval_test" / name).size[0] > 0

    out = tmp_path / "m.ply"
    commands.mesh(run, (0.04, 0.0), out, resolution=48)
    m = trimesh.load(out)
    assert np.linalg.norm(m.vertices, axis=1).mean() == pytest.approx(0.042, rel=0.01)
    with pytest.raises(ValueError, match="no surface"):
        commands.mesh(run, (0.04, -1.0), tmp_path / "n.ply", resolution=32)
    assert not (tmp_path / "n.ply").exists()
    with pytest.raises(ValueError, match=r"--out: cannot write a \.txt file.*\.ply"):
        commands.mesh(run, (0.04, 0.0), tmp_path / "m.txt")
    with pytest.raises(FileNotFoundError, match="run"):
        commands.mesh(tmp_path / "missing", (0.04, 0.0), out)


def test_occupancy_level_calibration_recovers_the_level_at_the_true_surface(tmp_path):
    box = np.array([[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]])
    cfg = tiny()
    cfg.method = "trbst"
    model = SelfModel.create(cfg, box, np.array([[0.15, 0.2]] * 4), device="cpu")
    # occupancy falling linearly with the radius (normalised units): 0.4 at the sphere r = 0.5
    model.net.field.occupancy = lambda x, f_k: (0.8 * (1.0 - x.norm(dim=-1))).clamp(0.0, 1.0)
    radius = 0.5 * 0.1
    path = tmp_path / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=4, radius=radius).export(path)

    class Data:
        root = tmp_path

        def configs(self, split):
            return {0: np.full(4, 0.17), 1: np.full(4, 0.18)} if split == "train" else {}

        def mesh_path(self, c):
            return path

    found = model.calibrate_surface(labelled_points(Data(), model.scene_box, configs=2, points=8000))
    assert found["level"] == pytest.approx(0.4, abs=0.05) and found["iou"] > 0.95
    assert model.config.trbst.occupancy_threshold == found["level"] and cfg.trbst.occupancy_threshold == 0.5
    assert found["configs"] == [0, 1]
    mesh = model.mesh(np.full(4, 0.17), resolution=48)
    assert np.linalg.norm(mesh.vertices, axis=1).mean() == pytest.approx(radius, rel=0.08)
    softnerf_model = SelfModel.create(tiny(), box, np.array([[0.15, 0.2]] * 4), device="cpu")
    assert softnerf_model.calibrate_surface(labelled_points(Data(), box, configs=1, points=100)) is None
    with pytest.raises(ValueError, match="no ground-truth meshes"):
        Data.mesh_path = lambda self, c: None
        labelled_points(Data(), model.scene_box)


# ---------------------------------------------------------------- the demo's report


def test_demo_report_shows_predicted_against_true_shapes_and_the_sorted_table(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "eval" / "meshes").mkdir(parents=True)
    for c, bend in ((0, BEND), (1, 0.0)):
        tube(L_TUBE, R_TUBE, bend).export(tmp_path / "gt" / f"c{c:03d}.ply")
    tube(L_TUBE, R_TUBE, 0.0).export(tmp_path / "eval" / "meshes" / "c000.ply")  # c001: no surface

    class Data:
        scene_box = np.array([[-0.01, -0.1, -0.1], [0.2, 0.1, 0.1]])

        def mesh_path(self, c):
            return tmp_path / "gt" / f"c{c:03d}.ply"

    per = {
        "0": {"tip_error_mm": 57.9, "fscore_2mm": 28.6},
        "1": {"tip_error_mm": math.inf, "fscore_2mm": 0.0},
    }
    names = shape_figures(Data(), tmp_path / "eval", per, tmp_path, width=48)
    assert names == [v[0] for v in SHAPE_VIEWS] and all((tmp_path / n).stat().st_size > 0 for n in names)
    text = "\n".join(report_lines({"per_config": per, **summary_metrics(per)}, names))
    assert all(f"]({n})" in text for n in names)
    assert text.index("| 1 | inf |") < text.index("| 0 | 57.9 |") < text.index("| **mean** | 57.9 |")
    assert "tip error: mean 57.9 mm, median inf mm, worst inf mm (config 1)" in text


def test_cable_coverage_on_a_square_and_a_triangle():
    """Nearest training setting and convex-hull membership in the normalised cable space, against
    closed forms: the corners of a square hold its centre at sqrt(2) from each corner; a point past an
    edge, or off a triangle's plane, is outside."""
    from softnerf.tasks import cable_coverage

    rng = np.array([[0.1, 0.2], [0.1, 0.2]])  # metres; normalised: 0.1 -> -1, 0.2 -> 1
    corners = np.array([[0.1, 0.1], [0.1, 0.2], [0.2, 0.1], [0.2, 0.2]])
    cov = cable_coverage(corners, np.array([[0.15, 0.15], [0.2, 0.25], [0.2, 0.2]]), rng)
    assert cov.inside.tolist() == [True, False, True]
    assert cov.nearest == pytest.approx([math.sqrt(2.0), 1.0, 0.0])
    rng3 = np.array([[0.0, 2.0]] * 3)  # normalised = metres - 1
    triangle = np.array([[1.0, 1.0, 1.0], [2.0, 1.0, 1.0], [1.0, 2.0, 1.0]])  # (0,0,0), (1,0,0), (0,1,0)
    queries = np.array([[1.25, 1.25, 1.0], [1.25, 1.25, 1.1], [1.6, 1.6, 1.0]])
    cov = cable_coverage(triangle, queries, rng3)
    assert cov.inside.tolist() == [True, False, False]
    assert cov.nearest[1] == pytest.approx(math.sqrt(0.25**2 * 2 + 0.1**2))
    with pytest.raises(ValueError, match="3 cables in training, 2 in the queries"):
        cable_coverage(triangle, corners, rng3)
    with pytest.raises(ValueError, match="no training settings"):
        cable_coverage(np.zeros((0, 3)), queries, rng3)


def _analytic_bend_angle(bend: float, toward_pred, toward_gt=(0.0, 1.0, 0.0)) -> float:
    rest = np.array([L_TUBE, 0.0, 0.0])
    a, b = tube_tip(L_TUBE, bend, toward_pred) - rest, tube_tip(L_TUBE, bend, toward_gt) - rest
    return math.degrees(math.acos(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))


@pytest.mark.parametrize(
    "toward, wrong",
    [
        ((0.0, 1.0, 0.0), False),
        ((0.0, 0.0, 1.0), True),
        ((0.0, -1.0, 0.0), True),
        ((0.0, math.cos(0.5), math.sin(0.5)), False),
    ],  # fmt: skip
    ids=["same", "perpendicular", "mirrored", "29-degrees-around-the-axis"],
)
def test_bend_angle_measures_the_direction_of_the_tip_deflection(toward, wrong):
    """The angle between the predicted and true tip deflections from the straight rest pose, against
    the arcs' closed form; wrong-direction bends (> 45 degrees) are told from right ones."""
    gt_points = sample_surface(tube(L_TUBE, R_TUBE, 60.0), N, seed=1)
    got = shape_metrics(sample_surface(tube(L_TUBE, R_TUBE, 60.0, toward), N, seed=0), gt_points)
    assert got["bend_angle_deg"] == pytest.approx(_analytic_bend_angle(60.0, toward), abs=3.0)
    assert (got["bend_angle_deg"] > WRONG_DIRECTION_DEG) is wrong


def test_bend_angle_is_not_measured_on_a_straight_truth():
    assert math.isnan(bend_angle(np.array([0.1, 0.02, 0.0]), np.array([0.15, 0.001, 0.0]), 0.15))
    assert bend_angle(np.array([0.15, 0.0, 0.0]), np.array([0.1, 0.05, 0.0]), 0.15) == 90.0
