"""TRBST as released: each switch of `TRBSTConfig.faithful()` does what it says, the defaults are the old
behaviour, the surface level comes from the training masks alone, and a tiny faithful training runs."""

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from softnerf.cli import main
from softnerf.config import Config, TRBSTConfig, tiny
from softnerf.data import load_dataset, simulate_dataset
from softnerf.data.cameras import camera_rig
from softnerf.model import SelfModel
from softnerf.model.methods.trbst import FAITHFUL_TRAIN, TRBSTField, calibrate_level_on_masks
from softnerf.render.occupancy import released_samples, render_occupancy, uniform_samples
from softnerf.render.rays import pixel_rays
from softnerf.train.trainer import Trainer

BOX = np.array([[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]])
RANGE = np.array([[0.15, 0.2]] * 4)
SMALL = {"branch_width": 32, "pos_frequencies": 4, "cmd_frequencies": 2}


def _model(trbst: TRBSTConfig, seed: int = 0) -> SelfModel:
    cfg = tiny()
    cfg.method = "trbst"
    cfg.trbst = trbst
    torch.manual_seed(seed)
    return SelfModel.create(cfg, BOX, RANGE, device="cpu")


def _constant_render(model: SelfModel, o0: float, o1: float, n: int = 8):
    """Render 3 rays through the box centre with the field replaced by the constant (o0, o1)."""
    net = model.net
    net.field.raw = lambda x, f_k: torch.tensor([o0, o1]).expand(x.shape[0], 2)
    o = torch.tensor([[0.0, 0.0, 1.0]]).expand(3, 3)
    d = torch.tensor([[0.0, 0.0, -1.0]]).expand(3, 3)
    net.cfg.render.n_uniform = n
    return net.render_rays(o, d, torch.zeros(3, 1), training=False)


def test_the_default_config_is_the_old_one():
    old = {"pos_frequencies": 10, "cmd_frequencies": 10, "branch_width": 128, "occupancy_threshold": 0.5,
           "density_activation": "softplus", "init_density_bias": -5.0, "mask_loss": "bce"}  # fmt: skip
    new = {"architecture": "ours", "encoding_pi": True, "pos_input": "normalized", "cmd_scale": 1.0,
           "value_activation": "sigmoid", "sampling": "midpoints", "shape_value": "alpha",
           "level_from": "meshes", "redraw_dead_init": False}  # fmt: skip
    assert dataclasses.asdict(TRBSTConfig()) == {**old, **new}
    # the old layers, in the old order (the same initial weights for a seed)
    field = TRBSTField(TRBSTConfig(), 4)
    assert [tuple(p.shape) for p in field.parameters()] == [
        (128, 63), (128,), (128, 128), (128,), (128, 84), (128,), (128, 128), (128,),
        (256, 256), (256,), (128, 256), (128,), (32, 128), (32,), (2, 32), (2,),
    ]  # fmt: skip
    assert float(field.decoder[-1].bias.detach()[1]) == -5.0 and len(field.decoder) == 7
    model = _model(TRBSTConfig())
    assert model.calibrates_surface and not model.net.calibrates_on_masks


def test_faithful_config_and_its_checks():
    f = TRBSTConfig.faithful()
    assert (f.density_activation, f.init_density_bias, f.mask_loss, f.architecture, f.value_activation) == (
        "relu", None, "mse", "released", "none")  # fmt: skip
    assert (f.encoding_pi, f.pos_input, f.sampling, f.shape_value, f.level_from, f.redraw_dead_init) == (
        False, "metres", "released", "contribution", "masks", True)  # fmt: skip
    assert f.cmd_scale == pytest.approx(math.pi / 2) and f.occupancy_threshold == 0.1
    assert TRBSTConfig.faithful(branch_width=32).branch_width == 32
    assert FAITHFUL_TRAIN["train.lr_mlp"] == 5e-4 and FAITHFUL_TRAIN["train.lr_final_ratio"] == 1.0
    assert FAITHFUL_TRAIN["train.early_stop_patience"] == 100  # train.py: Patience_threshold
    bad = [("architecture", "x"), ("level_from", "mesh"), ("cmd_scale", 0.0), ("encoding_pi", 1),
           ("init_density_bias", "a"), ("redraw_dead_init", None)]  # fmt: skip
    for field, value in bad:
        with pytest.raises(ValueError, match=f"trbst.{field}"):
            TRBSTConfig(**{field: value})
    cfg = TRBSTConfig()
    cfg.value_activation = "relu"  # set after the config's own check: the field checks it
    with pytest.raises(ValueError, match="trbst.value_activation: expected 'sigmoid' or 'none'"):
        TRBSTField(cfg, 4)


def test_softnerf_field_options_on_trbst_are_refused_by_name(tmp_path, capsys):
    base = tiny()
    field = dataclasses.replace(base.field, backbone=True, sdf_width=48)
    with pytest.raises(ValueError, match=r"^field.sdf_width, field.backbone: .*method trbst"):
        Config(method="trbst", preset="tiny", field=field, train=base.train).check_trains_as_set()
    grid = dataclasses.replace(base.field, hash_grid=dataclasses.replace(base.field.hash_grid, n_levels=2))
    with pytest.raises(ValueError, match=r"^field.hash_grid.n_levels: "):
        Config(method="trbst", preset="tiny", field=grid).check_trains_as_set()
    Config(method="trbst", preset="tiny", field=base.field).check_trains_as_set()  # the preset's: fine
    Config(method="softnerf", preset="tiny", field=field).check_trains_as_set()  # SoftNeRF's own options
    with pytest.raises(ValueError, match="field.backbone: SoftNeRF's field options"):  # a training refuses
        Trainer(Config(method="trbst", preset="tiny", field=field), None, device="cpu", progress=False)
    args = ["train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "run"), "--preset", "tiny",
            "--method", "trbst", "--field.backbone"]  # fmt: skip
    with pytest.raises(SystemExit):
        main(args)
    err = capsys.readouterr().err.strip().splitlines()
    wanted = "field.backbone: SoftNeRF's field options; method trbst has its own field (trbst.*) and would"
    wanted += " ignore them"
    assert err == [f"softnerf train: error: {wanted}"]
    assert not (tmp_path / "run").exists()


def test_the_released_renderer_sums_raw_o0_and_relu_cuts_negative_o1():
    n, o1 = 8, math.log(2.0)  # alpha = 1 - exp(-o1) = 0.5 for relu and for the identity
    alpha = 1.0 - math.exp(-o1)
    faithful = _model(TRBSTConfig.faithful(**SMALL, sampling="midpoints"))
    assert _constant_render(faithful, 3.0, o1, n).mask == pytest.approx(torch.full((3,), n * alpha * 3.0))
    # a negative o0 gives a negative pixel, as released; sigmoid(o0) would keep it in (0, n)
    assert _constant_render(faithful, -2.0, o1, n).mask == pytest.approx(torch.full((3,), -n * alpha * 2.0))
    ours = _model(TRBSTConfig(**SMALL))
    softplus_alpha = 1.0 - math.exp(-math.log1p(math.exp(o1)))
    expected = n * softplus_alpha * (1.0 / (1.0 + math.exp(2.0)))
    assert _constant_render(ours, -2.0, o1, n).mask == pytest.approx(torch.full((3,), expected))
    assert _constant_render(faithful, 3.0, -1.0, n).mask.abs().max() == 0  # relu: o1 < 0 renders nothing
    assert _constant_render(ours, 3.0, -1.0, n).mask.min() > 0  # softplus keeps a little


def test_the_released_shape_value_is_the_samples_term_of_the_pixel():
    x, o0, o1 = torch.zeros(5, 3), -2.0, math.log(2.0)
    expected = {
        "faithful": (1.0 - math.exp(-o1)) * o0,  # alpha * o0 (eval/eval.py's alpha * raw[..., 0])
        "ours": 1.0 - math.exp(-math.log1p(math.exp(o1))),  # alpha of softplus(o1)
    }
    for name, cfg in (("faithful", TRBSTConfig.faithful(**SMALL)), ("ours", TRBSTConfig(**SMALL))):
        field = TRBSTField(cfg, 4)
        field.raw = lambda x, f_k: torch.tensor([o0, o1]).expand(x.shape[0], 2)
        assert field.occupancy(x, torch.zeros(5, 32)) == pytest.approx(torch.full((5,), expected[name]))


def test_the_released_architecture_encodings_and_inputs():
    f = TRBSTField(TRBSTConfig.faithful(), 4, unit_metres=0.25)
    # model.py FBV_SM: Linear -> ReLU -> Linear per branch; Linear(2w, w) -> ReLU -> Linear(w, w/4) -> Linear
    assert [type(m).__name__ for m in f.pos_branch] == ["Linear", "ReLU", "Linear"]
    assert [type(m).__name__ for m in f.cmd_branch] == ["Linear", "ReLU", "Linear"]
    assert [type(m).__name__ for m in f.decoder] == ["Linear", "ReLU", "Linear", "Linear"]
    assert [(m.in_features, m.out_features) for m in f.decoder if isinstance(m, torch.nn.Linear)] == [
        (256, 128), (128, 32), (32, 2)]  # fmt: skip
    assert f.pos_branch[0].in_features == 63 and f.cmd_branch[0].in_features == 4 * 21
    assert torch.equal(f.pos_encoding.freqs, 2.0 ** torch.arange(10, dtype=torch.float32))  # no pi
    assert torch.equal(TRBSTField(TRBSTConfig(), 4).pos_encoding.freqs, math.pi * 2.0 ** torch.arange(10.0))
    # the point in metres (unit_metres per normalised unit), the commands times pi / 2
    g = TRBSTField(TRBSTConfig.faithful(pos_input="normalized", cmd_scale=1.0), 4)
    g.load_state_dict(f.state_dict())
    x, c = torch.rand(6, 3) * 2 - 1, torch.rand(6, 4) * 2 - 1
    assert torch.allclose(f.kinematic_features(c), g.kinematic_features(c * math.pi / 2))
    fk = f.kinematic_features(c)
    assert torch.allclose(f.raw(x, fk), g.raw(x * 0.25, fk))


def test_the_released_sampling():
    near, far = torch.tensor([1.0, 2.0, 0.5]), torch.tensor([3.0, 2.5, 1.5])
    z = released_samples(near, far, 5, jitter=False)
    assert torch.allclose(z[0], torch.tensor([1.0, 1.5, 2.0, 2.5, 3.0]))  # both ends, as linspace
    torch.manual_seed(0)
    zj = released_samples(near, far, 5, jitter=True)
    t = (zj - near[:, None]) / (far - near)[:, None]
    assert torch.allclose(t, t[:1].expand_as(t))  # one offset per sample index, shared by all rays
    bins = torch.tensor([0.0, 0.125, 0.375, 0.625, 0.875, 1.0])
    assert bool(((t[0] >= bins[:-1]) & (t[0] <= bins[1:])).all())
    zm, _ = uniform_samples(near, far, 5, jitter=True)
    tm = (zm - near[:, None]) / (far - near)[:, None]
    assert not torch.allclose(tm, tm[:1].expand_as(tm))  # ours: per ray
    # the released placement jitters in inference too; ours does not
    raw_fn = lambda x, i: torch.stack([x[:, 0], x[:, 2]], -1)  # noqa: E731
    o, d = torch.zeros(4, 3), torch.nn.functional.normalize(torch.rand(4, 3), dim=-1)
    args = (
        raw_fn,
        o,
        d,
        torch.zeros(4),
        torch.ones(4),
        16,
        False,
        lambda p: torch.ones(p.shape[0], dtype=bool),
    )
    a, b = (render_occupancy(*args, sampling="released").mask for _ in range(2))
    assert not torch.equal(a, b)
    a, b = (render_occupancy(*args).mask for _ in range(2))
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="trbst.sampling"):
        render_occupancy(*args, sampling="grid")


def test_a_dead_initial_field_is_drawn_again():
    no_redraw = TRBSTConfig.faithful(**SMALL, redraw_dead_init=False)
    seed = next((s for s in range(40) if _model(no_redraw, s).net.is_dead()), None)
    assert seed is not None, "no dead initial field among 40 seeds"
    assert not _model(TRBSTConfig.faithful(**SMALL), seed).net.is_dead()
    assert not _model(TRBSTConfig(**SMALL), seed).net.is_dead()  # softplus never dies


class _SphereData:
    """Training frames of a sphere of `radius` metres at the origin: its analytic silhouettes. No meshes."""

    root = "sphere"

    def __init__(self, radius: float, views: int = 6, width: int = 40):
        self.radius = radius
        cams = camera_rig(np.zeros(3), 0.4, n_views=views, width=width, box=BOX)
        self.frames = [
            SimpleNamespace(camera=c, cable_lengths=np.full(4, 0.17), index=i) for i, c in enumerate(cams)
        ]

    def split(self, name):
        return self.frames if name == "train" else []

    def load_mask(self, frame):
        cam = frame.camera
        rows, cols = torch.meshgrid(torch.arange(cam.height), torch.arange(cam.width), indexing="ij")
        px = torch.stack([cols.reshape(-1), rows.reshape(-1)], -1)
        n = px.shape[0]
        c2w = torch.tensor(np.asarray(cam.c2w), dtype=torch.float32).expand(n, 4, 4)
        K = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float32).expand(n, 4)
        o, d = pixel_rays(c2w, K, px)
        closest = o - (o * d).sum(-1, keepdim=True) * d  # the ray's point nearest the centre
        return (closest.norm(dim=-1) < self.radius).reshape(cam.height, cam.width).numpy()

    def mesh_path(self, c):
        raise AssertionError("the mask calibration must not read a 3D mesh")


def test_the_mask_level_recovers_the_level_of_a_known_silhouette():
    model = _model(TRBSTConfig.faithful(**SMALL))
    # shape value falling linearly with the radius (normalised units): 0.4 on the sphere r = 0.5
    model.net.field.occupancy = lambda x, f_k: (0.8 * (1.0 - x.norm(dim=-1))).clamp(0.0, 1.0)
    data = _SphereData(radius=0.5 * float(model.net.norm.scale))
    assert model.net.calibrates_on_masks and not model.calibrates_surface  # meshes are never read
    found = calibrate_level_on_masks(model, data, views=4, stride=1)
    assert model.calibrate_on_training_masks(data)["level"] == found["level"]  # the trainer's hook
    assert found["level"] == pytest.approx(0.4, abs=0.051) and found["iou"] > 0.9
    assert model.config.trbst.occupancy_threshold == found["level"] and found["frames"] == [0, 2, 3, 5]
    # the level set seen through the masks is the sphere
    mesh = model.mesh(np.full(4, 0.17), resolution=48)
    assert np.linalg.norm(mesh.vertices, axis=1).mean() == pytest.approx(data.radius, rel=0.1)
    # a model whose level comes from meshes (or is fixed) is left alone
    for level_from in ("meshes", "fixed"):
        other = _model(TRBSTConfig(**SMALL, level_from=level_from))
        assert calibrate_level_on_masks(other, data) is None
        assert other.calibrate_on_training_masks(data) is None  # the method hook the trainer calls
        assert other.config.trbst.occupancy_threshold == 0.5
    with pytest.raises(ValueError, match="stride"):
        calibrate_level_on_masks(model, data, stride=0)


def test_a_tiny_faithful_training_runs_and_takes_its_level_from_the_masks(tmp_path):
    root = simulate_dataset(
        tmp_path / "data", preset="tiny", configs=3, views=4, resolution=32, test_configs=1,
        progress=False, workers=1,
    )  # fmt: skip
    dataset = load_dataset(root)
    cfg = tiny()
    cfg.method = "trbst"
    cfg.trbst = TRBSTConfig.faithful(**SMALL)
    for key, value in FAITHFUL_TRAIN.items():
        section, name = key.split(".")
        setattr(getattr(cfg, section), name, value)
    cfg.train.iters, cfg.train.threads, cfg.train.rays_per_image = 4, 1, 128
    trainer = Trainer(cfg, dataset, device="cpu", progress=False)
    assert not trainer.net.is_dead()
    before = [p.detach().clone() for p in trainer.net.field.parameters()]
    model = trainer.train()
    assert model.net.cfg.trbst.architecture == "released"
    assert any(not torch.equal(a, b) for a, b in zip(before, model.net.field.parameters()))
    assert all(bool(torch.isfinite(p).all()) for p in model.net.field.parameters())
    found = calibrate_level_on_masks(model, dataset, views=2)
    assert 0 < found["level"] < 1 and len(found["frames"]) == 2
    model.save(tmp_path / "m.pt")
    loaded = SelfModel.load(tmp_path / "m.pt", device="cpu")
    assert loaded.config.trbst == model.config.trbst
    pts = np.random.default_rng(0).uniform(dataset.scene_box[0], dataset.scene_box[1], (64, 3))
    c = dataset.cable_length_range.mean(axis=1)
    assert np.array_equal(loaded.sdf(pts, c), model.sdf(pts, c))


def test_a_dead_field_is_restarted_with_fresh_weights(tmp_path):
    """train.restart_dead: a relu field pushed dead (o1 < 0 everywhere) is found at the next log row and
    drawn again; without the switch it stays dead."""
    data = simulate_dataset(tmp_path / "d", preset="tiny", configs=3, views=4, resolution=32, test_configs=1,
                            progress=False, workers=1)  # fmt: skip
    for restart in (False, True):
        cfg = tiny()
        cfg.method = "trbst"
        cfg.trbst = TRBSTConfig.faithful(pos_frequencies=4, cmd_frequencies=2, branch_width=32)
        cfg.train.iters, cfg.train.log_every, cfg.train.restart_dead = 2, 1, restart
        trainer = Trainer(cfg, load_dataset(data), device="cpu", progress=False)
        net = trainer.net
        assert not net.is_dead()  # redraw_dead_init gave a live field
        with torch.no_grad():
            net.field.decoder[-1].bias[1] = -1e4  # every o1 far below zero: relu passes nothing
        assert net.is_dead()
        trainer.train()
        assert net.is_dead() is not restart
        restarts = trainer.model.meta.get("dead_restarts", 0)
        assert restarts >= 1 if restart else restarts == 0
