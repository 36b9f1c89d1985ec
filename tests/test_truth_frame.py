"""Scoring an imported capture in the true frame (`softnerf.eval.truth_frame`), analytically: a tube
(the trunk's stand-in) in a dataset made by known similarities must come back onto the truth to float
precision and score as perfect; a wrong recorded alignment or a wrong metric scale must score badly.
Seconds, no SfM: the dataset and the capture's truth are written by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from softnerf.data import Camera, DatasetWriter, load_dataset
from softnerf.data.cameras import look_at
from softnerf.data.capture import load_capture_truth
from softnerf.eval.truth_frame import (
    TruthAlignment,
    applied_transform,
    score_in_truth_frame,
    truth_alignment,
)

NAMES = ("c000", "c001")
VIEWS = 6
N_POINTS = 20000


_SPOT = np.zeros((24, 32), bool)  # a few robot pixels: a dataset of empty masks is refused
_SPOT[10:14, 14:18] = True


def similarity(scale: float, rotvec: tuple[float, float, float], shift: tuple[float, float, float]):
    m = np.eye(4)
    m[:3, :3] = scale * Rotation.from_rotvec(rotvec).as_matrix()
    m[:3, 3] = shift
    return m


def tube(bend_deg: float) -> trimesh.Trimesh:
    """A 20 cm tube of 1 cm radius from the origin along +X, turned by `bend_deg` about Z at its base."""
    mesh = trimesh.creation.cylinder(radius=0.01, height=0.2, sections=24)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    mesh.apply_translation([0.1, 0.0, 0.0])
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.radians(bend_deg), [0, 0, 1]))
    return mesh


def true_cameras(k: int) -> list[np.ndarray]:
    """A ring of cameras around the tube (truth frame, metres), a little different per actuation."""
    out = []
    for v in range(VIEWS):
        a = 2 * np.pi * v / VIEWS + 0.3 * k
        eye = [0.1 + 0.5 * np.cos(a), 0.5 * np.sin(a), 0.15 + 0.05 * np.sin(3 * a)]
        out.append(look_at(eye, [0.1, 0.0, 0.0]))
    return out


def moved_c2w(c2w: np.ndarray, m: np.ndarray) -> np.ndarray:
    """A camera-to-world matrix carried by the similarity m (rotation and centre; stays rigid)."""
    scale = np.linalg.det(m[:3, :3]) ** (1 / 3)
    out = np.eye(4)
    out[:3, :3] = m[:3, :3] / scale @ c2w[:3, :3]
    out[:3, 3] = m[:3, :3] @ c2w[:3, 3] + m[:3, 3]
    return out


# T -> S (COLMAP's arbitrary world) and S -> D (the import's normalisation), metric: scales multiply to 1
TRUTH_TO_SFM = similarity(3.7, (0.4, -1.1, 0.7), (1.0, -2.0, 0.5))
SFM_TO_DATASET = similarity(1 / 3.7, (-0.2, 0.3, 1.9), (0.03, -0.01, 0.2))


def write_case(root: Path, sfm_to_dataset: np.ndarray, recorded: np.ndarray | None = None):
    """A capture truth (two tubes, true cameras) and a dataset whose cameras are the truth's carried by
    sfm_to_dataset @ TRUTH_TO_SFM, recording `recorded` (default sfm_to_dataset) as applied_transform.
    Returns (dataset, truth, SfM-world cameras by image stem, the predicted meshes in D by config)."""
    capture = root / "capture"
    (capture / "truth" / "meshes").mkdir(parents=True)
    videos = {}
    for k, name in enumerate(NAMES):
        tube(25.0 * k).export(capture / "truth" / "meshes" / f"{name}.ply")
        videos[name] = {"c2w": [c.tolist() for c in true_cameras(k)], "cable_lengths": [0.2 + 0.01 * k] * 4}
    intr = {"width": 32, "height": 24, "fx": 30.0, "fy": 30.0, "cx": 16.0, "cy": 12.0}
    (capture / "truth" / "capture.json").write_text(json.dumps({"intrinsics": intr, "videos": videos}))
    truth = load_capture_truth(capture)

    to_dataset = sfm_to_dataset @ TRUTH_TO_SFM
    recorded = sfm_to_dataset if recorded is None else recorded
    writer = DatasetWriter(
        root / "dataset",
        cable_names=[f"cable{i}" for i in range(4)],
        cable_length_range=np.array([[0.15, 0.25]] * 4),
        scene_box=np.array([[-1.0] * 3, [1.0] * 3]),
        meta={"applied_transform": recorded[:3].tolist()},
    )
    sfm, predicted = {}, {}
    with writer:
        for k, name in enumerate(NAMES):
            for v, c2w in enumerate(true_cameras(k)):
                stem = f"{name}_v{v}"
                sfm[stem] = moved_c2w(c2w, TRUTH_TO_SFM)
                writer.add_frame(
                    camera=Camera(c2w=moved_c2w(c2w, to_dataset), **intr),
                    cable_lengths=np.array(videos[name]["cable_lengths"]),
                    config=k, split="test" if k == 1 else "train", image=np.zeros((24, 32, 3), np.uint8),
                    mask=_SPOT, view=v, name=stem,
                )  # fmt: skip
            writer.add_config(k, name=name, frames=list(range(VIEWS)))
            predicted[k] = tube(25.0 * k).apply_transform(to_dataset)
    return load_dataset(root / "dataset"), truth, sfm, predicted


class ExactModel:
    """Predicts, for each configuration's cable lengths, the true tube as the dataset frame sees it."""

    def __init__(self, dataset, predicted):
        self.by_lengths = {tuple(np.round(dataset.configs()[c], 6)): m for c, m in predicted.items()}

    def mesh(self, cable_lengths, resolution=256):
        return self.by_lengths[tuple(np.round(cable_lengths, 6))].copy()


def test_alignment_undoes_a_known_similarity_to_float_precision(tmp_path: Path) -> None:
    ds, truth, sfm, predicted = write_case(tmp_path, SFM_TO_DATASET)
    np.testing.assert_allclose(applied_transform(ds), SFM_TO_DATASET, atol=1e-12)
    for metric in (False, True):
        for cameras in (sfm, None):  # the COLMAP route, then applied_transform inverted
            al = truth_alignment(ds, truth, metric=metric, sfm_c2w=cameras)
            np.testing.assert_allclose(al.matrix @ SFM_TO_DATASET @ TRUTH_TO_SFM, np.eye(4), atol=1e-9)
            assert al.scale == pytest.approx(1.0, abs=1e-9) and al.camera_error_m.max() < 1e-9
            back = al.apply_mesh(predicted[1])
            np.testing.assert_allclose(back.vertices, tube(25.0).vertices, atol=1e-9)
    assert truth_alignment(ds, truth, sfm_c2w=sfm).cameras == "given"
    assert truth_alignment(ds, truth).cameras == "applied_transform"  # no colmap/ folder here


def test_exact_prediction_scores_as_perfect(tmp_path: Path) -> None:
    ds, truth, sfm, predicted = write_case(tmp_path, SFM_TO_DATASET)
    al = truth_alignment(ds, truth, sfm_c2w=sfm)
    out = score_in_truth_frame(ExactModel(ds, predicted), ds, truth, al, configs=[0, 1], n_points=N_POINTS)
    assert sorted(out["per_config"]) == ["c000", "c001"]
    m = out["mean"]
    # only the sampling bias of two point samples of one surface remains (metrics.py's docstring)
    assert m["chamfer_l1_cm"] < 0.06 and m["fscore_1mm"] > 90.0 and m["fscore_5mm"] == 100.0
    assert m["completion_ratio_2cm"] == 100.0 and m["completion_ratio_2cm_pred_to_gt"] == 100.0
    assert m["tip_error_mm"] < 3.0
    default = score_in_truth_frame(ExactModel(ds, predicted), ds, truth, al, n_points=N_POINTS)
    assert list(default["per_config"]) == ["c001"]  # the test split by default


def test_wrong_recorded_alignment_scores_badly(tmp_path: Path) -> None:
    # applied_transform recorded with a 5 degree error: mapping back to COLMAP's world goes wrong
    wrong = SFM_TO_DATASET @ similarity(1.0, (0.0, 0.0, np.radians(5.0)), (0.0, 0.0, 0.0))
    ds, truth, sfm, predicted = write_case(tmp_path, SFM_TO_DATASET, recorded=wrong)
    al = truth_alignment(ds, truth, sfm_c2w=sfm)
    m = score_in_truth_frame(ExactModel(ds, predicted), ds, truth, al, n_points=N_POINTS)["mean"]
    assert m["chamfer_l1_cm"] > 1.0 and m["fscore_5mm"] < 10.0 and m["tip_error_mm"] > 10.0


def test_metric_mode_scores_a_wrong_scale(tmp_path: Path) -> None:
    # the import believes its units are metres but they are 10 % too large
    ds, truth, sfm, predicted = write_case(tmp_path, similarity(1.1, (0, 0, 0), (0, 0, 0)) @ SFM_TO_DATASET)
    fitted = truth_alignment(ds, truth, sfm_c2w=sfm)
    metric = truth_alignment(ds, truth, metric=True, sfm_c2w=sfm)
    assert fitted.scale == pytest.approx(1 / 1.1, rel=1e-9) and metric.scale == 1.0
    assert metric.camera_error_m.mean() > 0.01  # 10 % of a 0.5 m ring
    model = ExactModel(ds, predicted)
    good = score_in_truth_frame(model, ds, truth, fitted, n_points=N_POINTS)["mean"]
    bad = score_in_truth_frame(model, ds, truth, metric, n_points=N_POINTS)["mean"]
    assert good["tip_error_mm"] < 3.0 and good["fscore_1mm"] > 90.0
    assert bad["tip_error_mm"] > 10.0 and bad["fscore_1mm"] < 50.0


def test_identity_alignment_keeps_the_mesh() -> None:
    mesh = tube(10.0)
    np.testing.assert_array_equal(TruthAlignment.identity().apply_mesh(mesh).vertices, mesh.vertices)


def test_missing_applied_transform_names_the_file_and_field(tmp_path: Path) -> None:
    ds, truth, _, _ = write_case(tmp_path, SFM_TO_DATASET)
    ds.meta.pop("applied_transform")
    with pytest.raises(ValueError, match=r"transforms\.json: applied_transform: missing"):
        truth_alignment(ds, truth)
    ds.meta["applied_transform"] = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]
    with pytest.raises(ValueError, match=r"transforms\.json: applied_transform: expected 3x4"):
        applied_transform(ds)
    ds.meta["applied_transform"] = np.diag([1.0, 2.0, 1.0, 1.0])[:3].tolist()
    with pytest.raises(ValueError, match=r"applied_transform: not a similarity"):
        applied_transform(ds)


def test_missing_truth_names_the_file_and_field(tmp_path: Path) -> None:
    ds, truth, sfm, predicted = write_case(tmp_path, SFM_TO_DATASET)
    al = truth_alignment(ds, truth, sfm_c2w=sfm)
    truth.mesh_path("c001").unlink()
    with pytest.raises(ValueError, match=r"c001\.ply: missing: the true mesh of actuation c001"):
        score_in_truth_frame(ExactModel(ds, predicted), ds, truth, al, n_points=N_POINTS)
    del truth.data["videos"]["c000"]
    with pytest.raises(ValueError, match=r"capture\.json: videos\.c000: missing"):
        truth_alignment(ds, truth)
    ds.meta["configs"][0].pop("frames")
    with pytest.raises(ValueError, match=r"transforms\.json: configs: configuration 0 has no name"):
        truth_alignment(ds, truth)
