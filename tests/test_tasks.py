"""The plug-in tasks: motion planning and damage detection / recovery (softnerf.tasks), the simulator
check of a plan (softnerf.experiments.planning_benchmark) and the `plan` and `damage` commands.

Planning is tested on analytic stand-in models whose answer is known; detection on stand-in models
that ray-cast the simulator's own surface (a tiny trained SoftNeRF is too weak at test budget for a
damage signal to stand out of its own error).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh

from softnerf.cli import main
from softnerf.config import tiny
from softnerf.data import load_dataset, simulate_dataset
from softnerf.data.blocks import block_average, block_centres
from softnerf.experiments import planning_benchmark
from softnerf.experiments.planning_benchmark import Simulator, plan_and_check
from softnerf.model import SelfModel
from softnerf.robot import TrunkSpec, simulate_shape, workspace_box
from softnerf.robot.surface import sweep_mesh
from softnerf.tasks import damage as dmg
from softnerf.tasks.cables import from_unit, to_unit
from softnerf.tasks.planning import (
    PlanConfig,
    centerline_errors,
    centerline_from_mesh,
    check_centerline,
    load_centerline,
    plan,
    plan_score,
    polyline_distances,
    resample_centerline,
)


# ----------------------------------------------------------------------------------------- stand-ins
class AnalyticTrunk:
    """A stand-in self-model with a known answer: an analytic, injective map from 4 cable lengths to a
    centreline (yaw and pitch bending, a pitch-curvature gradient, axial stretch), and the SDF of a
    tapered tube around it with flat end caps (max of a union of balls and the two end half-spaces)."""

    L0, R0, R1, M = 0.195, 0.013, 0.005, 80
    MIX = torch.tensor([[-1.0, 0, 1, 0], [0, 1.0, 0, -1], [1.0, -1, 1, -1], [1.0, 1, 1, 1]])

    def __init__(self) -> None:
        self.cable_length_range = np.array([[0.183, 0.207]] * 4)
        self.num_cables = 4
        self.scene_box = np.array([[-0.01, -0.2, -0.2], [0.21, 0.2, 0.2]])

    def _curve(self, cables: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.as_tensor(self.cable_length_range[:, 0], dtype=torch.float32)
        hi = torch.as_tensor(self.cable_length_range[:, 1], dtype=torch.float32)
        u = 2 * (cables - lo) / (hi - lo) - 1
        yaw, pitch, grad, axial = (u @ self.MIX.T).unbind(-1)
        s = torch.linspace(0, 1, self.M)
        a = 0.6 * yaw[:, None] * s
        b = 0.6 * pitch[:, None] * s + 0.4 * grad[:, None] * (s * s - s)
        t = torch.stack([torch.cos(a) * torch.cos(b), torch.sin(a) * torch.cos(b), torch.sin(b)], -1)
        ds = (self.L0 * (1 + 0.02 * axial) / (self.M - 1))[:, None, None]
        x = torch.cat([torch.zeros_like(t[:, :1]), torch.cumsum(0.5 * (t[:, 1:] + t[:, :-1]) * ds, 1)], 1)
        return x, t

    def centerline(self, cables: np.ndarray) -> np.ndarray:
        x, _ = self._curve(torch.as_tensor(np.asarray(cables), dtype=torch.float32)[None])
        return x[0].numpy().astype(np.float64)

    def sdf(self, points, cable_lengths):
        as_numpy = not isinstance(points, torch.Tensor) and not isinstance(cable_lengths, torch.Tensor)
        p = torch.as_tensor(points, dtype=torch.float32)
        c = torch.as_tensor(cable_lengths, dtype=torch.float32)
        single = c.ndim == 1
        x, t = self._curve(c[None] if single else c)
        r = self.R0 + (self.R1 - self.R0) * torch.linspace(0, 1, self.M)
        tube = (torch.cdist(p[None].expand(x.shape[0], -1, -1), x) - r).min(-1).values
        beyond_tip = torch.einsum("bpk,bk->bp", p[None] - x[:, -1:], t[:, -1])
        behind_base = -torch.einsum("bpk,bk->bp", p[None] - x[:, :1], t[:, 0])
        out = torch.maximum(tube, torch.maximum(beyond_tip, behind_base))
        out = out[0] if single else out
        return out.detach().numpy() if as_numpy else out


class OracleModel:
    """A stand-in self-model of a simulated trunk: masks ray-cast from the simulator's own surface with
    the radius scaled by `radius_scale` (1.1: a model whose error is a 10 % too thick body)."""

    def __init__(self, spec: TrunkSpec, radius_scale: float = 1.1, meta: dict | None = None) -> None:
        self.spec = spec
        self.radius_scale = radius_scale
        self.cable_length_range = spec.cable_length_range
        self.num_cables = spec.n_cables
        self.meta = dict(meta or {})
        self._meshes: dict[tuple, object] = {}

    def _mesh(self, cables: np.ndarray):
        key = tuple(np.round(np.asarray(cables, dtype=np.float64), 9))
        if key not in self._meshes:
            s = simulate_shape(self.spec, np.asarray(key))
            self._meshes[key] = sweep_mesh(s.centerline, s.frames, s.radii * self.radius_scale, 24)
        return self._meshes[key]

    def render_pixels(self, camera, cable_lengths, pixels, with_rgb=False):
        mesh = self._mesh(cable_lengths.detach().cpu().numpy())
        px = pixels.detach().cpu().numpy().astype(np.float64) + 0.5
        d_cam = np.stack(
            [(px[:, 0] - camera.cx) / camera.fx, -(px[:, 1] - camera.cy) / camera.fy, -np.ones(len(px))], -1
        )
        d = d_cam @ camera.c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        hit = mesh.ray.intersects_any(np.broadcast_to(camera.c2w[:3, 3], d.shape), d)
        return {"mask": torch.as_tensor(hit, dtype=torch.float32)}


@pytest.fixture(scope="module")
def tiny_model():
    """An untrained tiny SoftNeRF (its initial sphere) over the trunk's workspace; tests copy it."""
    spec = TrunkSpec()
    torch.manual_seed(0)
    return SelfModel.create(tiny(), workspace_box(spec), spec.cable_length_range, spec.cable_names, "cpu")


def _copy(model):
    return type(model).from_checkpoint(model.checkpoint(), device="cpu")


# ----------------------------------------------------------------------------------------- planning
def test_plan_score_definition():
    # 3 body points, the tip, then 2 points beyond the tip; w = 10
    sdf = np.array([-0.004, -0.002, 0.001, 0.0005, 0.003, -0.001])
    expected = (-0.004 - 0.002 + 10 * 0.001 + 10 * 0.0005 + 10 * 0.001) / 4
    assert plan_score(sdf, 10.0, beyond=2) == pytest.approx(expected)
    assert float(plan_score(torch.tensor(sdf), 10.0, beyond=2)) == pytest.approx(expected, rel=1e-6)
    # the plain sum of SDF is what is left when every point is inside and nothing past the tip is
    inside = np.array([-0.004, -0.002, -0.003, 0.0])
    assert plan_score(inside, 10.0) == pytest.approx(inside.sum() / 4)
    # a floor: body points deeper than it gain nothing more
    floored = (-0.003 - 0.002 - 0.003 + 0.0) / 4
    assert plan_score(inside, 10.0, inside_floor=0.003) == pytest.approx(floored)
    assert float(plan_score(torch.tensor(inside), 10.0, inside_floor=0.003)) == pytest.approx(
        floored, rel=1e-6
    )


def test_plan_recovers_the_cable_lengths_of_an_analytic_trunk():
    model = AnalyticTrunk()
    rng = np.random.default_rng(3)
    lo, hi = model.cable_length_range[:, 0], model.cable_length_range[:, 1]
    for _ in range(2):
        true = lo + (0.15 + 0.7 * rng.random(4)) * (hi - lo)
        target = model.centerline(true)
        result = plan(model, target)
        assert np.abs(result.cable_lengths - true).max() < 0.3e-3  # of a 24 mm range
        errors = centerline_errors(model.centerline(result.cable_lengths), target)
        assert errors["tip_error_mm"] < 0.3
        assert errors["mean_centerline_error_mm"] < 0.2
        assert result.inside and result.score <= result.sampling["score"]
        assert [h["stage"] for h in result.history].count("sampling") == result.sampling["rounds"]
        assert result.seconds > 0 and result.evaluations >= 1000


def test_plan_unreachable_target_returns_the_best_with_its_error():
    model = AnalyticTrunk()
    # straight up from the base: this trunk pitches by at most ~1.2 rad at its tip, never at its base
    target = np.stack([np.zeros(50), np.zeros(50), np.linspace(0.0, 0.19, 50)], axis=1)
    result = plan(model, target, PlanConfig(rounds=4, refine_steps=10))
    assert result.max_sdf > 0.01 and not result.inside
    assert np.all(result.cable_lengths >= model.cable_length_range[:, 0] - 1e-9)
    assert np.all(result.cable_lengths <= model.cable_length_range[:, 1] + 1e-9)
    assert centerline_errors(model.centerline(result.cable_lengths), target)["tip_error_mm"] > 50


def test_plan_bad_inputs_have_clear_messages():
    model = AnalyticTrunk()
    good = model.centerline(model.cable_length_range.mean(axis=1))
    nan = good.copy()
    nan[5, 1] = np.nan
    with pytest.raises(ValueError, match="point 5 .*NaN"):
        plan(model, nan)
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        plan(model, good[:, :2])
    with pytest.raises(ValueError, match="at least 2 points"):
        plan(model, good[:1])
    with pytest.raises(ValueError, match="outside the workspace"):
        plan(model, good * 1000.0)  # millimetres, not metres
    with pytest.raises(ValueError, match="not an array"):
        check_centerline([["a", "b", "c"]])
    with pytest.raises(ValueError, match="elites"):
        PlanConfig(elites=0)
    with pytest.raises(ValueError, match="points"):
        PlanConfig(points=1)


def test_plan_refines_through_a_selfmodel_gradient(tiny_model):
    spec = TrunkSpec()
    model = tiny_model
    target = simulate_shape(spec, spec.cable_length_range.mean(axis=1)).centerline
    result = plan(model, target, PlanConfig(samples=64, rounds=2, refine_steps=5, refine_lr=0.05))
    assert result.refined["steps"] == 5
    assert result.score <= result.sampling["score"]
    assert result.refined["cable_lengths"] != result.sampling["cable_lengths"]  # the gradient moved it


def test_centerline_from_mesh_matches_the_simulator(tmp_path):
    spec = TrunkSpec()
    lo, hi = spec.cable_length_range[:, 0], spec.cable_length_range[:, 1]
    for cables in ([lo[0], hi[1], hi[2], hi[3]], [hi[0], lo[1] + 0.004, hi[2], lo[3] + 0.01]):
        shape = simulate_shape(spec, np.asarray(cables))
        extracted = centerline_from_mesh(shape.mesh)
        errors = centerline_errors(extracted, shape.centerline)
        assert errors["tip_error_mm"] < 0.2
        assert errors["mean_centerline_error_mm"] < 0.3
        assert 1e3 * polyline_distances(extracted, shape.centerline).max() < 0.3
    path = tmp_path / "target.ply"
    shape.mesh.export(path)
    from_file = load_centerline(path)
    assert centerline_errors(from_file, shape.centerline)["tip_error_mm"] < 0.2
    with pytest.raises(ValueError, match="does not start at the robot base"):
        centerline_from_mesh(shape.mesh.copy().apply_translation([0.5, 0.0, 0.0]))


def test_centerline_from_a_model_mesh_walks_base_to_tip_and_ends_on_the_tip_cap():
    """A learned mesh is lumpier than the simulator's: on this one (the shipped model, the plan the
    notebook makes) the march's direction once swung round in the cuts through the tip cap and walked
    back down the body, and the tip was then looked for sideways, 67 mm from where a 0.1 mm change of
    the cables put it. The centreline must advance at every step, end on the cap (the surface point
    farthest along the last direction, near the axis) and hardly move when the cables are rounded."""
    from pathlib import Path

    model = SelfModel.load(Path(__file__).resolve().parents[1] / "models" / "trunk_fast")
    cables = np.array([0.1880665479763673, 0.19458863708537358, 0.20035275865326296, 0.19108828980778203])
    tips = []
    for c in (cables, np.round(cables, 4)):
        mesh = model.mesh(c, resolution=96)
        line = centerline_from_mesh(mesh)
        steps = np.diff(line, axis=0)
        assert bool(((steps[1:] * steps[:-1]).sum(axis=1) > 0).all())  # never turns back
        t = steps[-5:].sum(axis=0) / np.linalg.norm(steps[-5:].sum(axis=0))
        rel = mesh.vertices - line[-1]
        ahead = rel @ t
        lateral = np.linalg.norm(rel - ahead[:, None] * t, axis=1)
        assert ahead[lateral < 0.01].max() < 0.004  # nothing of the body lies far beyond the tip
        surface = trimesh.sample.sample_surface_even(mesh, 20000, seed=0)[0]
        assert np.linalg.norm(surface - line[-1], axis=1).min() < 0.001  # the tip lies on the cap
        tips.append(line[-1])
    assert 1e3 * np.linalg.norm(tips[0] - tips[1]) < 5.0


def test_load_centerline_files(tmp_path):
    points = np.stack([np.linspace(0, 0.19, 20), np.zeros(20), -(np.linspace(0, 0.02, 20) ** 2)], axis=1)
    np.save(tmp_path / "c.npy", points)
    np.savetxt(tmp_path / "c.csv", points, delimiter=",", header="x,y,z", comments="")
    assert np.allclose(load_centerline(tmp_path / "c.npy"), points)
    assert np.allclose(load_centerline(tmp_path / "c.csv"), points)
    (tmp_path / "bad.csv").write_text("x,y,z\n1,2\nfoo,bar,baz\n")
    with pytest.raises(ValueError, match="x,y,z"):
        load_centerline(tmp_path / "bad.csv")
    with pytest.raises(FileNotFoundError):
        load_centerline(tmp_path / "missing.npy")
    points.tofile(tmp_path / "c.bin")
    with pytest.raises(ValueError, match="unknown target file type"):
        load_centerline(tmp_path / "c.bin")


def test_centerline_errors_and_resampling_are_exact_on_lines():
    line = np.stack([np.linspace(0, 0.1, 11), np.zeros(11), np.zeros(11)], axis=1)
    shifted = line + np.array([0.0, 0.003, 0.0])
    e = centerline_errors(shifted, line)
    assert e["mean_centerline_error_mm"] == pytest.approx(3.0)
    assert e["max_centerline_error_mm"] == pytest.approx(3.0)
    assert e["tip_error_mm"] == pytest.approx(3.0)
    r = resample_centerline(line[[0, 3, 10]], 5)
    assert np.allclose(r[:, 0], [0, 0.025, 0.05, 0.075, 0.1])


def test_check_with_simulator_is_zero_for_the_simulators_own_shape():
    spec = TrunkSpec()
    cables = spec.cable_length_range.mean(axis=1) + np.array([-0.006, 0.0, 0.004, 0.0])
    target = simulate_shape(spec, cables).centerline
    check = Simulator(spec).check(cables, target)
    assert check["tip_error_mm"] < 1e-6 and check["max_centerline_error_mm"] < 1e-6 and check["converged"]


def test_plan_and_check_simulates_each_plan_once(monkeypatch):
    spec = TrunkSpec()
    calls = []

    def counting(spec_, cables):
        calls.append(np.asarray(cables).tolist())
        return simulate_shape(spec_, cables)

    monkeypatch.setattr(planning_benchmark, "simulate_shape", counting)
    target = simulate_shape(spec, spec.cable_length_range.mean(axis=1)).centerline
    config = PlanConfig(samples=32, rounds=2, refine_steps=0)
    result, report = plan_and_check(AnalyticTrunk(), target, Simulator(spec), config)
    # without a refinement the final plan is the sampling result: one simulation serves both checks
    assert result.sampling["cable_lengths"] == result.cable_lengths.tolist() and len(calls) == 1
    assert report["tip_error_mm"] == report["sampling_check"]["tip_error_mm"]


def test_cable_scaling_round_trips_in_numpy_and_torch():
    cable_range = np.array([[0.18, 0.21], [0.17, 0.2], [0.2, 0.2]])  # the last one empty
    u = np.array([[0.0, 0.5, 0.25], [1.0, 0.1, 0.0]])
    lengths = from_unit(u, cable_range)
    assert np.allclose(lengths[0], [0.18, 0.185, 0.2]) and np.allclose(
        to_unit(lengths, cable_range)[:, :2], u[:, :2]
    )
    t = torch.tensor(u, dtype=torch.float32, requires_grad=True)
    from_unit(t, cable_range).sum().backward()
    assert torch.allclose(t.grad, torch.tensor([0.03, 0.03, 0.0]).expand(2, 3))


# ----------------------------------------------------------------------------------------- damage
@pytest.fixture(scope="module")
def trunk_data(tmp_path_factory):
    """Intact (seed 0), fresh intact (seed 1) and damaged (seed 1, last 2 discs lost) datasets."""
    root = tmp_path_factory.mktemp("trunk")
    kw = dict(preset="tiny", configs=6, views=4, test_configs=1, resolution=160, progress=False, workers=1)
    out = {}
    for name, extra in (
        ("intact", dict(seed=0)),
        ("fresh", dict(seed=1)),
        ("damaged", dict(seed=1, damage=2)),
    ):
        out[name] = load_dataset(simulate_dataset(root / name, **kw, **extra))
    return out


def _old_block_pixels(height, width, n):
    """damage.py's block centres before softnerf.data.blocks (a reference copy)."""
    h, w = math.ceil(height / n), math.ceil(width / n)
    rows = torch.arange(h, dtype=torch.float32) * n + min(n, height) / 2 - 0.5
    cols = torch.arange(w, dtype=torch.float32) * n + min(n, width) / 2 - 0.5
    rr, cc = torch.meshgrid(rows.clamp(max=height - 1), cols.clamp(max=width - 1), indexing="ij")
    return torch.stack([cc.reshape(-1), rr.reshape(-1)], dim=-1)


def _old_downsample_mask(mask, n):
    """damage.py's float64 block averages before softnerf.data.blocks (a reference copy)."""
    m = np.asarray(mask, dtype=np.float64)
    H, W = m.shape
    h, w = math.ceil(H / n), math.ceil(W / n)
    padded, ones = np.zeros((h * n, w * n)), np.zeros((h * n, w * n))
    padded[:H, :W] = m
    ones[:H, :W] = 1.0
    return (padded.reshape(h, n, w, n).sum(axis=(1, 3)) / ones.reshape(h, n, w, n).sum(axis=(1, 3))).reshape(
        -1
    )


@pytest.mark.parametrize(
    "shape, n", [((10, 12), 5), ((13, 7), 4), ((160, 160), 20), ((201, 150), 8), ((3, 5), 8)]
)
def test_block_helpers_match_the_old_damage_functions(shape, n):
    rng = np.random.default_rng(shape[0] * 100 + n)
    mask = rng.random(shape) < 0.4
    assert torch.equal(block_centres(*shape, n), _old_block_pixels(*shape, n))
    # float32 now (float64 before): the same values to float32 precision (values in [0, 1])
    new = block_average(mask, n).numpy().reshape(-1)
    assert new.dtype == np.float32 and np.abs(new - _old_downsample_mask(mask, n)).max() < 3e-7


def test_mask_measures_are_exact_on_a_known_mask():
    mask = np.zeros((10, 12), dtype=bool)
    mask[:5, :6] = True
    assert np.allclose(block_average(mask, 5).reshape(-1), [1, 0.2, 0, 0, 0, 0])  # blocks of 5: 2 x 3
    pix = dmg.grid_pixels(10, 12, 4).numpy()
    assert pix[:, 0].tolist() == [2, 6, 10] * 2 and pix[:, 1].tolist() == [2] * 3 + [6] * 3
    assert dmg.measure_n("point", type("C", (), {"height": 200, "width": 300})(), None, None) == 8
    lo = np.array([[0.148, 0.172]] * 4)
    model_range = np.array([[0.183, 0.207]] * 4)
    assert np.allclose(dmg.map_cable_lengths(np.full(4, 0.160), lo, model_range), 0.195)
    assert np.allclose(dmg.map_cable_lengths(np.full(4, 0.160), lo, model_range, "none"), 0.160)


def test_detection_flags_the_damaged_robot_not_fresh_intact_data(trunk_data):
    model = OracleModel(TrunkSpec(), radius_scale=1.1)
    fresh = dmg.detect(model, trunk_data["fresh"], reference=trunk_data["intact"], views=4)
    damaged = dmg.detect(model, trunk_data["damaged"], reference=trunk_data["intact"], views=4)
    assert fresh.reference_error == pytest.approx(damaged.reference_error)
    assert fresh.reference_error > 0.002  # the stand-in's own error: a 10 % too thick body
    assert not fresh.damaged and fresh.ratio < 1.25
    assert damaged.damaged and damaged.ratio > 1.8
    assert damaged.frames == 24 and damaged.configs == 6
    assert "DAMAGE DETECTED" in damaged.summary() and "no damage" in fresh.summary()
    json.dumps(damaged.to_dict())  # strict JSON
    # the stand-in's own error is all excess (a too thick body), and the lost discs add excess: the
    # excess part carries the verdict; the missing part's reference is its floor (a quarter of the sum)
    assert damaged.reference_parts[1] < 1e-9
    assert damaged.ratio == damaged.excess_ratio > 1.8 > damaged.missing_ratio
    # the stored-reference path: the parts kept in model.meta by store_reference
    err = dmg.reference_error(model, trunk_data["intact"], views=4, parts=True)
    assert sum(err) == pytest.approx(damaged.reference_error)
    dmg.store_reference(model, err, data=trunk_data["intact"].root)
    again = dmg.detect(model, trunk_data["damaged"], views=4)
    assert again.reference_source == "model.meta" and again.reference_error == pytest.approx(sum(err))
    assert again.ratio == pytest.approx(damaged.ratio)
    # a reference known only as a sum: the ratio of the sums
    summed = dmg.detect(model, trunk_data["damaged"], reference=sum(err), views=4)
    assert summed.excess_ratio is None and summed.ratio == pytest.approx(summed.new_error / sum(err))


def test_detection_reference_errors(trunk_data):
    model = OracleModel(TrunkSpec())
    with pytest.raises(ValueError, match="no reference error stored"):
        dmg.detect(model, trunk_data["fresh"])
    model.meta = {"train_error": {"mask_mse_down": 0.01}}  # what training stores, for the block measure
    report = dmg.detect(model, trunk_data["fresh"], measure="block", views=1, mesh_configs=0)
    assert report.reference_error == 0.01 and report.reference_source == "model.meta"
    with pytest.raises(ValueError, match="threshold"):
        dmg.detect(model, trunk_data["fresh"], reference=0.01, threshold=0)
    with pytest.raises(ValueError, match="measure"):
        dmg.detect(model, trunk_data["fresh"], reference=0.01, measure="area")


def test_recovery_writes_curve_and_model_and_keeps_the_original(trunk_data, tiny_model, tmp_path):
    model = _copy(tiny_model)
    before = {k: v.clone() for k, v in model.net.state_dict().items()}
    out = tmp_path / "recovered"
    config = tiny()
    config.train.error_guide = False  # no error maps to render: this test is about the files
    result = dmg.recover(
        model, trunk_data["damaged"], out, iters=4, eval_every=2, eval_views=1, eval_max_configs=1,
        reference_views=1, downsample=10, mesh_configs=0, reference=0.01, config=config, device="cpu",
        progress=False,
    )  # fmt: skip
    assert [row["iter"] for row in result.curve] == [0, 2, 4]
    assert (out / "curve.png").is_file() and (out / "recovery.json").is_file()
    lines = (out / "curve.csv").read_text().splitlines()
    assert lines[0].startswith("iter,seconds,mask_mse") and len(lines) == 4
    loaded = SelfModel.load(out, device="cpu")
    assert loaded.meta["recovery"]["iterations"] == 4
    assert loaded.meta["detection_reference"]["measure"] == "point"
    changed = any(not torch.equal(v, loaded.net.state_dict()[k].cpu()) for k, v in before.items())
    assert changed and all(torch.equal(v, model.net.state_dict()[k]) for k, v in before.items())
    with pytest.raises(FileExistsError, match="not empty"):
        dmg.recover(model, trunk_data["damaged"], out, iters=1, device="cpu", progress=False)


# ----------------------------------------------------------------------------------------- CLI
def test_cli_plan_help_lists_the_plan_config(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for option in (
        "--target-centerline",
        "--samples",
        "--refine-steps",
        "--elites",
        "--tip-points",
        "--seed",
    ):
        assert option in text


def test_cli_plan_and_damage_detect(trunk_data, tiny_model, tmp_path, capsys):
    intact = trunk_data["intact"]
    run = tmp_path / "run"
    run.mkdir()
    tiny_model.save(run / "model.pt")
    spec = TrunkSpec.load(intact.root / "robot.json")
    target = simulate_shape(spec, spec.cable_length_range.mean(axis=1)).centerline
    np.save(tmp_path / "target.npy", target)
    out = tmp_path / "plan.json"
    main([
        "plan", "--run", str(run), "--target-centerline", str(tmp_path / "target.npy"), "--json", str(out),
        "--robot", str(intact.root / "robot.json"), "--samples", "32", "--rounds", "2", "--refine-steps", "2",
        "--device", "cpu",
    ])  # fmt: skip
    report = json.loads(out.read_text())
    for key in ("cable_lengths", "sdf_sum", "seconds", "tip_error_mm", "mean_centerline_error_mm"):
        assert key in report
    assert len(report["cable_lengths"]) == 4 and out.with_suffix(".png").is_file()

    lo = spec.cable_length_range[:, 0]
    robot = ["--robot", str(intact.root / "robot.json"), "--device", "cpu"]
    main([
        "plan", "--run", str(run), "--target-cables", *[str(v) for v in lo + 0.006], *robot,
        "--samples", "32", "--rounds", "2", "--refine-steps", "0", "--json", str(tmp_path / "plan2.json"),
    ])  # fmt: skip
    assert np.allclose(json.loads((tmp_path / "plan2.json").read_text())["target_cables"], lo + 0.006)
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--run", str(run), "--target-cables", "0.1", "0.2", "0.2", "0.2", *robot])
    assert exc.value.code == 1 and "outside the robot's range" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--run", str(run), "--target-cables", "0.19", "0.19", "0.19", "--device", "cpu"])
    assert exc.value.code == 1 and "expected 4 finite cable lengths" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # PlanConfig's own check, through the generated options
        main(
            ["plan", "--run", str(run), "--target-centerline", str(tmp_path / "target.npy"), "--points", "1"]
        )
    assert exc.value.code == 1 and "PlanConfig.points" in capsys.readouterr().err

    bad = target.copy()
    bad[3] = np.nan
    np.save(tmp_path / "bad.npy", bad)
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--run", str(run), "--target-centerline", str(tmp_path / "bad.npy"), "--device", "cpu"])
    assert exc.value.code == 1 and "NaN" in capsys.readouterr().err

    main([
        "damage", "detect", "--run", str(run), "--data", str(trunk_data["damaged"].root), "--reference",
        str(intact.root), "--views", "1", "--downsample", "10", "--mesh-configs", "0", "--no-progress",
        "--device", "cpu",
        "--out", str(tmp_path / "detect.json"),
    ])  # fmt: skip
    assert "ratio" in capsys.readouterr().out
    assert json.loads((tmp_path / "detect.json").read_text())["frames"] == 6


def test_scenario_refuses_new_data_with_the_intact_datasets_seed(tmp_path):
    from types import SimpleNamespace

    from softnerf.experiments.damage_scenario import simulated_like

    meta = {"simulation": {"seed": 1, "configs": 4}}
    intact = SimpleNamespace(root=tmp_path / "intact", meta=meta, robot=None)
    with pytest.raises(ValueError, match=r"transforms.json: simulation.seed is 1"):
        simulated_like(intact, tmp_path / "fresh", 0, 1, {}, False)
    assert not (tmp_path / "fresh").exists()
