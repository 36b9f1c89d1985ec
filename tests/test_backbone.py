"""The backbone warp (model.backbone) against analytic arcs, tubes and a visual hull of known pose."""

import csv
import dataclasses
import logging
import math

import numpy as np
import pytest
import torch

from softnerf.config import FieldConfig, tiny
from softnerf.data.cameras import camera_rig
from softnerf.model import SelfModel
from softnerf.model.backbone import (
    MAX_STRETCH,
    BackboneWarp,
    backbone_from_hulls,
    bounded_log_stretch,
    carve_hulls,
)
from softnerf.model.fields import _mlp

BOX = np.array([[-0.05, -0.2, -0.2], [0.25, 0.2, 0.2]])
RANGE = np.array([[0.15, 0.2]] * 3)


def _warp(segments=3, base=(0.1, -0.2, 0.0), axis=(1.0, 0.5, 0.2), length=1.5):
    torch.manual_seed(0)
    warp = BackboneWarp(_mlp([2, 16, 3 * segments]), segments)
    warp.place(np.array(base), np.array(axis), length)
    return warp


def _set_arcs(warp, curvatures, log_stretch=None):
    """Make every setting's arcs bend by `curvatures` (S, 2) radians per rest length (the last bias)."""
    bias = torch.zeros(warp.segments, 3)
    bias[:, :2] = torch.as_tensor(curvatures, dtype=torch.float32)
    if log_stretch is not None:  # within FREE_LOG_STRETCH the raw output is the log-stretch
        bias[:, 2] = torch.as_tensor(log_stretch, dtype=torch.float32)
    with torch.no_grad():
        warp.mlp[-1].bias.copy_(bias.reshape(-1))


def _in_base_frame(warp, x):
    p0, r0 = warp.base_pose()
    return (x - p0) @ r0


def _to_world(warp, local):
    p0, r0 = warp.base_pose()
    return p0 + local @ r0.t()


def test_a_straight_backbone_is_the_identity():
    warp = _warp()
    x = torch.randn(500, 3)
    backbone = warp.kinematics(torch.rand(7, 2) * 2 - 1)
    for rows in (backbone[:1], backbone[torch.randint(0, 7, (500,))]):
        assert torch.allclose(warp(x, rows), x, atol=2e-6)
    axis = warp.base_pose()[1][:, 2]
    assert torch.allclose(axis, torch.tensor([1.0, 0.5, 0.2]) / math.sqrt(1.29), atol=1e-6)


def test_a_tube_around_a_constant_curvature_arc_unbends_to_a_straight_tube():
    """Arc of curvature k = 1.2 / 1.5 bending towards the base frame's x axis; a tube of radius r around
    it maps to the tube of radius r around the straight base axis, at the same arclength, and the tip
    (a point known in closed form) to the straight tip (0, 0, L)."""
    warp = _warp()
    _set_arcs(warp, [[1.2, 0.0]] * 3)
    rows = warp.kinematics(torch.zeros(1, 2))
    k, L = 1.2 / 1.5, 1.5
    s = torch.rand(400) * L
    phi = torch.rand(400) * 2 * math.pi
    r = 0.1
    theta = k * s
    centre = torch.stack([(1 - torch.cos(theta)) / k, torch.zeros_like(s), torch.sin(theta) / k], dim=-1)
    normal = torch.stack([torch.cos(theta), torch.zeros_like(s), -torch.sin(theta)], dim=-1)
    binormal = torch.tensor([0.0, 1.0, 0.0]).expand(400, 3)
    tube = centre + r * (torch.cos(phi)[:, None] * normal + torch.sin(phi)[:, None] * binormal)
    unbent = _in_base_frame(warp, warp(_to_world(warp, tube), rows))
    expected = torch.stack([r * torch.cos(phi), r * torch.sin(phi), s], dim=-1)
    assert torch.allclose(unbent, expected, atol=2e-6)
    tip = torch.tensor([[(1 - math.cos(k * L)) / k, 0.0, math.sin(k * L) / k]])
    assert torch.allclose(_in_base_frame(warp, warp(_to_world(warp, tip), rows)), torch.tensor([[0, 0, L]]),
                          atol=2e-6)  # fmt: skip
    # beyond the tip the body continues straight along the tip's tangent: 0.2 past it maps to L + 0.2
    beyond = tip + 0.2 * torch.tensor([[math.sin(k * L), 0.0, math.cos(k * L)]])
    along = _in_base_frame(warp, warp(_to_world(warp, beyond), rows))[0, 2]
    assert torch.allclose(along, torch.tensor(L + 0.2), atol=2e-6)


def test_the_chain_composes_its_arcs_and_stretch_moves_the_rest_arclength():
    """An S-bend (+k then -k, equal lengths) ends parallel to its base at (2 (1 - cos t) / k, 0,
    2 sin t / k); a stretched arc maps its end to the end of its rest length."""
    warp = _warp(segments=2, length=2.0)
    _set_arcs(warp, [[0.8, 0.0], [-0.8, 0.0]])
    rows = warp.kinematics(torch.zeros(1, 2)).view(2, 15)
    k, t = 0.8 / 2.0, 0.8 / 2.0
    _, r0 = warp.base_pose()
    end_local = (rows[1, :3] - warp.base_pose()[0]) @ r0
    mid = torch.tensor([(1 - math.cos(t)) / k, 0.0, math.sin(t) / k])
    assert torch.allclose(end_local, mid, atol=1e-6)  # the second arc's start is the first's end
    second = torch.tensor([-(1 - math.cos(t)) / k, 0.0, math.sin(t) / k])  # in its own start frame
    end = rows[1, :3] + rows[1, 3:12].view(3, 3) @ second
    unbent = _in_base_frame(warp, warp(end[None], rows.view(1, -1)))
    assert torch.allclose(unbent, torch.tensor([[0.0, 0.0, 2.0]]), atol=2e-6)
    assert torch.allclose(_in_base_frame(warp, end[None]), 2 * mid[None], atol=2e-6)
    # stretch: both arcs 1.25x longer (straight): the stretched tip at 2.5 maps to the rest tip at 2.0
    _set_arcs(warp, [[0.0, 0.0], [0.0, 0.0]], log_stretch=[math.log(1.25)] * 2)
    rows = warp.kinematics(torch.zeros(1, 2))
    tip = _to_world(warp, torch.tensor([[0.05, 0.0, 2.5]]))
    assert torch.allclose(_in_base_frame(warp, warp(tip, rows)), torch.tensor([[0.05, 0.0, 2.0]]), atol=2e-6)


def test_an_arcs_stretch_is_bounded_and_a_huge_output_keeps_the_chain_finite():
    """The log-stretch is the MLP's output up to FREE_LOG_STRETCH and saturates below log(MAX_STRETCH)
    beyond, continuous with its slope at the joint: a huge output (an unbounded exp overflowed the
    chain after a drifting arc) keeps the chain finite and every arc within the bound."""
    raw = torch.tensor([-60.0, -1.0 - 1e-4, -1.0, -0.3, 0.0, 0.3, 1.0, 1.0 + 1e-4, 60.0], requires_grad=True)
    out = bounded_log_stretch(raw)
    (slope,) = torch.autograd.grad(out.sum(), raw)
    assert torch.equal(out[2:7], raw[2:7]) and torch.allclose(slope[1:8], torch.ones(7), atol=1e-3)
    ends = out.detach()[[0, -1]]
    assert float(ends[1]) == pytest.approx(math.log(MAX_STRETCH), rel=1e-4) and float(ends[0]) == -float(
        ends[1]
    )
    warp = _warp(segments=3, length=1.5)
    rest = warp.rest_lengths()
    for stretch in (60.0, -60.0):
        with torch.no_grad():
            bias = torch.zeros(3, 3)
            bias[:, :2], bias[:, 2] = 5.0, stretch
            warp.mlp[-1].bias.copy_(bias.reshape(-1))
        rows = warp.kinematics(torch.zeros(1, 2)).view(3, 15)
        ratio = rows[:, 14] / rest
        assert torch.isfinite(rows).all()
        assert (ratio < MAX_STRETCH * (1 + 1e-5)).all() and (ratio > (1 - 1e-5) / MAX_STRETCH).all()
        assert torch.isfinite(warp(torch.randn(50, 3), rows.view(1, -1))).all()


def test_the_warp_has_finite_first_and_second_derivatives_straight_and_bent():
    for curvature in (0.0, 1.0):
        warp = _warp()
        _set_arcs(warp, [[curvature, 0.3 * curvature]] * 3)
        x = (torch.randn(300, 3) * 0.5).requires_grad_(True)
        xc = warp(x, warp.kinematics(torch.rand(300, 2) * 2 - 1))
        (grad,) = torch.autograd.grad((xc**2).sum(), x, create_graph=True)
        grad.square().sum().backward()
        assert torch.isfinite(grad).all()
        params = [p.grad for p in warp.parameters() if p.grad is not None]
        assert params and all(torch.isfinite(g).all() for g in params)
        assert warp.mlp[-1].weight.grad.abs().sum() > 0  # the cables reach the loss through the curvatures


def test_field_with_the_backbone_starts_as_the_plain_field_and_matches_its_inference_path():
    cfg = tiny()
    cfg.field.backbone = True
    cfg.field.kinematic_concat = False
    torch.manual_seed(0)
    field = SelfModel.create(cfg, BOX, RANGE, device="cpu").net.field
    x = torch.rand(200, 3) * 2 - 1
    f_k = field.kinematic_features(torch.rand(200, 3) * 2 - 1)
    assert f_k.shape == (200, cfg.field.kinematic_features + cfg.field.backbone_segments * 15)
    canonical, _ = field.warp(x, f_k)
    assert torch.allclose(canonical, x, atol=2e-6)
    with torch.no_grad():
        for p in field.backbone.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    f_k = field.kinematic_features(torch.rand(200, 3) * 2 - 1).detach()
    sdf, _ = field.sdf_and_features(x, f_k)
    with torch.no_grad():
        sdf_i, _ = field.sdf_and_features(x, f_k)
    assert torch.allclose(sdf_i, sdf, atol=1e-5) and sdf.std() > 1e-3


def test_a_backbone_models_sdf_has_a_gradient_in_the_cable_lengths():
    """Planning descends on the cable lengths through the SDF: the warp passes that gradient on, and it
    matches a central finite difference."""
    cfg = tiny()
    cfg.field.backbone = True
    torch.manual_seed(0)
    model = SelfModel.create(cfg, BOX, RANGE, device="cpu")
    with torch.no_grad():
        model.net.field.backbone.mlp[-1].weight.normal_(0.0, 0.5)
    points = torch.as_tensor(np.linspace(BOX[0], BOX[1], 50), dtype=torch.float32)
    cables = torch.tensor([[0.16, 0.18, 0.19], [0.16, 0.18, 0.19]], dtype=torch.float64, requires_grad=True)

    def total(c):
        return model.net.sdf(points, model.net.kinematic_features(c.float())).double().sum()

    (grad,) = torch.autograd.grad(total(cables), cables)
    step = torch.zeros_like(cables)
    step[0, 1] = 1e-3
    with torch.no_grad():
        numeric = (total(cables + step) - total(cables - step)) / 2e-3
    assert grad[0, 1] != 0 and torch.isclose(grad[0, 1], numeric, rtol=0.05)
    assert torch.isclose(grad[0, 1], grad[1, 1])  # identical rows, each its own gradient


def test_backbone_config_errors_name_the_field():
    with pytest.raises(ValueError, match="field.backbone_segments"):
        FieldConfig(backbone=True, backbone_segments=0)
    assert FieldConfig(backbone=True, kinematic_concat=False).backbone


def _tube_masks(cameras, base, directions, length, radius):
    """Masks of straight tubes from `base` along each of `directions`, by splatting their volume."""
    rng = np.random.default_rng(0)
    masks, frame_cameras, configs = [], [], []
    for c, d in enumerate(directions):
        s = rng.uniform(0, length, 20000)
        offset = rng.normal(size=(20000, 3))
        offset -= (offset @ d)[:, None] * d
        offset *= (radius * np.sqrt(rng.uniform(0, 1, 20000)) / np.linalg.norm(offset, axis=1))[:, None]
        pts = base + s[:, None] * d + offset
        for cam in cameras:
            uv, _ = cam.project(pts)
            m = np.zeros((cam.height, cam.width), dtype=np.uint8)
            ok = np.isfinite(uv).all(axis=1)
            col = np.clip(uv[ok, 0].astype(int), 0, cam.width - 1)
            row = np.clip(uv[ok, 1].astype(int), 0, cam.height - 1)
            m[row, col] = 1
            masks.append(m)
            frame_cameras.append(cam)
            configs.append(c)
    return frame_cameras, np.stack(masks), np.array(configs)


def test_the_visual_hull_finds_a_swinging_tubes_base_axis_and_length():
    """A 0.2 m tube clamped at `base` swings up to 25 degrees about the +x axis: the estimate finds the
    clamp, the mean direction and the length within the hull's resolution."""
    box = np.array([[-0.03, -0.12, -0.12], [0.23, 0.12, 0.12]])
    cameras = camera_rig(box.mean(axis=0), 0.6, n_views=16, width=96, box=box)
    base = np.array([0.0, 0.01, -0.005])
    angles = np.radians([0, 25, -25, 18, -18, 12])
    tilts = np.radians([0, 0, 0, 90, 90, 45])
    directions = [
        np.array([np.cos(a), np.sin(a) * np.cos(t), np.sin(a) * np.sin(t)]) for a, t in zip(angles, tilts)
    ]
    hulls = carve_hulls(*_tube_masks(cameras, base, directions, 0.2, 0.012), box, resolution=48)
    found_base, axis, length = backbone_from_hulls(*hulls[1:])
    cell = (box[1] - box[0]).max() / 47
    assert np.linalg.norm(found_base - base) < 3 * cell
    assert axis @ np.array([1.0, 0.0, 0.0]) > math.cos(math.radians(8))
    assert abs(length - 0.2) < 0.02 + 2 * cell


def test_masks_with_no_common_body_are_a_clear_error():
    box = np.array([[-0.03, -0.12, -0.12], [0.23, 0.12, 0.12]])
    cameras = camera_rig(box.mean(axis=0), 0.6, n_views=4, width=32, box=box)
    empty = np.zeros((4, 32, 32), dtype=np.uint8)
    with pytest.raises(ValueError, match="no point of the scene box lies inside every mask"):
        backbone_from_hulls(*carve_hulls(cameras, empty, np.zeros(4, dtype=int), box)[1:])


def test_a_fresh_training_places_the_backbone_on_the_simulated_trunk_and_fits_it(
    tmp_path, monkeypatch, caplog
):
    """On a small simulated dataset: the backbone starts at the robot's clamp, along its rest axis (the
    simulator's centre line of the first configuration), as long as the body or a little longer; a
    short training with the warp lowers a training view's mask error and bends the backbone."""
    from softnerf.data import load_dataset, simulate_dataset
    from softnerf.train.trainer import Trainer, train_run

    root = tmp_path / "tiny"
    simulate_dataset(root, preset="tiny", seed=3, progress=False)
    dataset = load_dataset(root)
    cfg = tiny()
    cfg.field.backbone = True
    cfg.train.iters = 400
    trainer = Trainer(cfg, dataset, out=None, device="cpu", progress=False)
    backbone, norm = trainer.net.field.backbone, trainer.net.norm
    p0, r0 = backbone.base_pose()
    base = (p0 * norm.scale + norm.center).detach().numpy()
    length = float(backbone.rest_lengths().sum().detach() * norm.scale)
    centre_line = np.asarray(dataset.config_info(dataset.split("train")[0].config)["centerline"])
    true_length = float(np.linalg.norm(np.diff(centre_line, axis=0), axis=1).sum())
    assert np.linalg.norm(base - centre_line[0]) < 0.15 * true_length
    chord = centre_line[-1] - centre_line[0]
    assert float(r0[:, 2].detach().numpy() @ chord) / np.linalg.norm(chord) > math.cos(math.radians(30))
    assert 0.9 * true_length < length < 1.35 * true_length
    model = train_run(root, tmp_path / "run", cfg, device="cpu", progress=False)
    with open(tmp_path / "run" / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    backbone, norm = model.net.field.backbone, model.net.norm
    cables = torch.as_tensor(np.stack([f.cable_lengths for f in dataset.split("train")]), dtype=torch.float32)
    with torch.no_grad():
        kappa = backbone.kinematics(norm.cables(cables)).view(len(cables), -1, 15)[..., 12:14]
    assert float(kappa.abs().max()) > 0  # the cables now bend the centre line
    assert int(rows[-1]["iter"]) == cfg.train.iters
    frame = dataset.split("train")[0]

    def mask_mse(m):
        predicted = m.render(frame.camera, frame.cable_lengths)["mask"]
        return float(((predicted - dataset.load_mask(frame)) ** 2).mean())

    assert mask_mse(model) < 0.6 * mask_mse(trainer.model)

    cfg.train.lr_backbone = 5e-3  # the warp's own learning rate: every warp parameter, nothing else
    groups = Trainer(cfg, dataset, out=None, device="cpu", progress=False).optimizer.param_groups
    own = [g for g in groups if g["base_lr"] == 5e-3]
    warp = [p.shape for p in trainer.net.field.backbone.parameters()]
    assert len(own) == 1 and [p.shape for p in own[0]["params"]] == warp and (3,) in warp  # the pose too
    assert all(g["base_lr"] != 5e-3 for g in trainer.optimizer.param_groups)
    with pytest.raises(ValueError, match="train.lr_backbone"):
        dataclasses.replace(cfg.train, lr_backbone=0.0)

    import softnerf.train.trainer as trainer_module

    assert "outside the hash grid's cube" not in caplog.text  # the simulated trunk fits its grid
    estimate = trainer_module.backbone_from_hulls

    def long_trunk(*args, **kwargs):  # a trunk three times as long as its scene box allows
        base, axis, length = estimate(*args, **kwargs)
        return base, axis, 3 * length

    norm, cell = trainer.net.norm, 2.0 / cfg.field.hash_grid.max_resolution

    def just_past(*args, **kwargs):  # its straight end half a finest grid cell past the cube: no warning
        base, axis, _ = estimate(*args, **kwargs)
        b = norm.points(torch.as_tensor(base, dtype=torch.float32)).numpy()
        a = np.asarray(axis, dtype=np.float64)
        r = min(((1 + cell / 2) * np.sign(a[j]) - b[j]) / a[j] for j in range(3) if abs(a[j]) > 1e-9)
        return base, axis, r * float(norm.scale) / 1.1  # the trainer's reach is 1.1 lengths

    monkeypatch.setattr(trainer_module, "backbone_from_hulls", just_past)
    with caplog.at_level(logging.WARNING, logger="softnerf"):
        Trainer(cfg, dataset, out=None, device="cpu", progress=False)
    assert "outside the hash grid's cube" not in caplog.text
    monkeypatch.setattr(trainer_module, "backbone_from_hulls", long_trunk)
    with caplog.at_level(logging.WARNING, logger="softnerf"):
        Trainer(cfg, dataset, out=None, device="cpu", progress=False)
    assert "outside the hash grid's cube" in caplog.text and f"{root}: field.backbone" in caplog.text

    def no_hull(*args, **kwargs):
        raise ValueError("no point of the scene box lies inside every mask of any configuration")

    monkeypatch.setattr(trainer_module, "backbone_from_hulls", no_hull)
    with pytest.raises(ValueError, match=f"{root}: field.backbone cannot be placed: no point"):
        Trainer(cfg, dataset, out=None, device="cpu", progress=False)


def test_the_precise_preset_is_fast_with_the_backbone_warp_at_its_own_rate():
    from softnerf.config import config_diff, preset

    diff = {n: (a, b) for n, a, b in config_diff(preset("fast").to_dict(), preset("precise").to_dict())}
    assert diff == {"preset": ("fast", "precise"), "field.backbone": (False, True),
                    "train.lr_backbone": (None, 3e-3)}  # fmt: skip
