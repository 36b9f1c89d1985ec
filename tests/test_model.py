"""Hash grid, fields and the SelfModel plug-in API (untrained models: structure, not quality)."""

import os

import numpy as np
import pytest
import torch

from softnerf.config import HashGridConfig, tiny
from softnerf.model import HashGrid, SelfModel
from softnerf.render.rays import pixel_rays

BOX = np.array([[-0.05, -0.2, -0.2], [0.25, 0.2, 0.2]])
RANGE = np.array([[0.15, 0.2]] * 4)


def _grid(**kw):
    torch.manual_seed(0)
    cfg = HashGridConfig(
        n_levels=4, features_per_level=2, log2_table_size=10, base_resolution=4, max_resolution=64
    )
    for k, v in kw.items():
        setattr(cfg, k, v)
    g = HashGrid(cfg)
    with torch.no_grad():
        g.table.uniform_(-1, 1)
    return g


def test_hash_grid_dense_and_hashed_levels():
    g = _grid()
    assert g.resolution_list[0] == 4 and g.resolution_list[-1] == 64
    assert bool(g.dense[0]) and not bool(g.dense[-1])  # 5^3 fits a 1024 table, 65^3 does not
    assert g(torch.rand(10, 3)).shape == (10, 8)


def test_hash_grid_is_continuous_and_trilinear():
    g = _grid()
    x = torch.rand(200, 3) * 0.9 + 0.05
    eps = 1e-5
    jump = (g(x + eps) - g(x)).abs().max()
    assert jump < 1e-2  # no jumps across cell borders
    # exactly linear along an axis inside one cell of the coarsest level only
    g1 = _grid(n_levels=1, max_resolution=4)
    a = torch.tensor([[0.30, 0.3, 0.3]])
    b = torch.tensor([[0.45, 0.3, 0.3]])  # same cell: [0.25, 0.5)
    mid = (a + b) / 2
    assert torch.allclose(g1(mid), (g1(a) + g1(b)) / 2, atol=1e-6)
    # at a grid corner the feature is the corner's table entry
    corner = torch.tensor([[0.25, 0.5, 0.75]])  # (1, 2, 3) on the 4-grid
    idx = 1 + 2 * 5 + 3 * 25
    assert torch.allclose(g1(corner)[0], g1.table[idx], atol=1e-6)


def test_hash_grid_progressive_mask():
    g = _grid()
    x = torch.rand(50, 3)
    full = g(x)
    g.set_active_levels(2)
    part = g(x)
    assert torch.equal(part[:, :4], full[:, :4])
    assert torch.count_nonzero(part[:, 4:]) == 0
    part.sum().backward()
    # inactive levels get no gradient
    fine_rows = slice(int(g.offsets[2]), None)
    assert torch.count_nonzero(g.table.grad[fine_rows]) == 0


def test_geometric_init_is_a_closed_sphere():
    model = SelfModel.create(tiny(), BOX, RANGE, device="cpu")
    cables = RANGE.mean(axis=1)
    center = BOX.mean(axis=0)
    scale = (BOX[1] - BOX[0]).max() / 2
    inside = model.sdf(center[None], cables)
    outside = model.sdf((center + [0, 0, 0.19])[None], cables)
    assert inside[0] < 0 < outside[0]
    r = tiny().field.init_radius * scale
    dirs = np.random.default_rng(0).normal(size=(100, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    assert (model.sdf(center + 0.6 * r * dirs, cables) < 0).all()  # a closed surface near radius r
    assert (model.sdf(center + 1.4 * r * dirs, cables) > 0).all()


def test_sdf_api_shapes_types_and_batching():
    model = SelfModel.create(tiny(), BOX, RANGE, device="cpu")
    pts = np.random.default_rng(0).uniform(BOX[0], BOX[1], size=(50, 3))
    one = model.sdf(pts, RANGE[:, 0])
    assert isinstance(one, np.ndarray) and one.shape == (50,)
    cables = np.random.default_rng(1).uniform(RANGE[:, 0], RANGE[:, 1], size=(1000, 4))
    many = model.sdf(pts, cables, chunk=4096)  # chunked over cable sets
    assert many.shape == (1000, 50)
    np.testing.assert_allclose(many[3], model.sdf(pts, cables[3]), atol=1e-5)
    t = model.sdf(torch.as_tensor(pts), torch.as_tensor(cables[:2]))
    assert isinstance(t, torch.Tensor) and t.shape == (2, 50)
    # differentiable in the cable lengths (gradient-based planning)
    c = torch.tensor(cables[0], requires_grad=True)
    model.sdf(torch.as_tensor(pts, dtype=torch.float32), c).sum().backward()
    assert c.grad is not None and torch.isfinite(c.grad).all()


def test_sdf_bad_input():
    model = SelfModel.create(tiny(), BOX, RANGE, device="cpu")
    with pytest.raises(ValueError, match="cable_lengths"):
        model.sdf(np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="points"):
        model.sdf(np.zeros((3, 2)), np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        model.sdf(np.zeros((3, 3)), np.array([np.nan, 0, 0, 0]))


def test_save_load_roundtrip(tmp_path):
    model = SelfModel.create(tiny(), BOX, RANGE, device="cpu")
    pts = np.random.default_rng(0).uniform(BOX[0], BOX[1], size=(20, 3))
    model.save(tmp_path / "m.pt")
    again = SelfModel.load(tmp_path / "m.pt", device="cpu")
    np.testing.assert_allclose(model.sdf(pts, RANGE[:, 1]), again.sdf(pts, RANGE[:, 1]), atol=1e-6)
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="bad.pt"):
        SelfModel.load(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError):
        SelfModel.load(tmp_path / "empty_run_dir_missing")


def _sphere_camera(n: int = 32, d: float = 0.6, f: float = 40.0):
    from softnerf.data.cameras import Camera

    c2w = np.eye(4)
    c2w[:3, 3] = BOX.mean(axis=0) + [0.0, 0.0, d]  # looks along -z at the centre
    return Camera(c2w=c2w, fx=f, fy=f, cx=n / 2, cy=n / 2, width=n, height=n)


def test_inference_render_matches_the_training_renderer_and_the_sphere_silhouette():
    model = SelfModel.create(tiny(), BOX, RANGE, device="cpu")
    with torch.no_grad():
        model.net.field.variance.fill_(0.6)  # a sharp surface: s = exp(6)
    cables = RANGE.mean(axis=1)
    scale = (BOX[1] - BOX[0]).max() / 2
    n, d, f = 32, 0.6, 40.0
    cam = _sphere_camera(n, d, f)
    full = model.render(cam, cables)
    cheap = model.render(cam, cables, with_rgb=False)
    assert "rgb" not in cheap and cheap["mask"].shape == (n, n)
    np.testing.assert_allclose(full["mask"], cheap["mask"], atol=1e-6)
    # the NeuS training renderer (gradients, cosine estimate at the section midpoints) on the same rays
    rows, cols = np.mgrid[0:n, 0:n]
    pix = torch.tensor(np.stack([cols.ravel(), rows.ravel()], -1))
    o, dirs = pixel_rays(torch.tensor(cam.c2w, dtype=torch.float32).expand(n * n, 4, 4),
                         torch.tensor([f, f, n / 2, n / 2]).expand(n * n, 4), pix)  # fmt: skip
    f_k = model.net.kinematic_features(torch.tensor(cables, dtype=torch.float32)[None])
    ref = model.net.render_rays(o, dirs, f_k.expand(n * n, -1).detach(), training=False)
    assert np.abs(full["mask"].ravel() - ref.mask.detach().clamp(0, 1).numpy()).mean() < 0.03
    assert np.abs(full["rgb"].reshape(-1, 3) - ref.rgb.detach().numpy()).mean() < 0.03
    # an exact sphere of radius 0.5 (normalised) in place of the field: the analytic silhouette, a disc
    # of angular radius asin(r / d) around the principal point, and the depth of its near side; with
    # and without the per-cable bound (which must only skip empty space)
    model.net.field.sdf = lambda x, f_k: x.norm(dim=-1) - 0.5
    r = 0.5 * scale
    radius_px = f * np.tan(np.arcsin(r / d))
    dist = np.hypot(cols + 0.5 - n / 2, rows + 0.5 - n / 2)
    pixels = torch.tensor(np.stack([cols.ravel(), rows.ravel()], -1))
    for bound in (False, True):
        out = model.render_pixels(cam, torch.tensor(cables), pixels, with_rgb=False, bound=bound)
        mask, depth = out["mask"].reshape(n, n).numpy(), out["depth"].reshape(n, n).numpy()
        assert (mask[dist < radius_px - 1.0] > 0.95).all()
        assert (mask[dist > radius_px + 1.0] < 0.05).all()
        assert abs(depth[n // 2, n // 2] - (d - r)) < 0.05 * r
    bound = model.net.surface_bound(f_k)
    assert torch.all(bound[0] < -0.5) and torch.all(bound[1] > 0.5)  # holds the sphere
    assert torch.all(bound[0] > -0.5 - 0.3) and torch.all(bound[1] < 0.5 + 0.3)  # and not much more
    # a field with no surface: an empty bound, every ray misses, nothing is evaluated along it
    model.net.field.sdf = lambda x, f_k: torch.ones_like(x[:, 0])
    assert bool((model.net.surface_bound(f_k)[0] > model.net.surface_bound(f_k)[1]).all())
    empty = model.render_pixels(cam, torch.tensor(cables), pixels, with_rgb=True, bound=True)
    assert float(empty["mask"].abs().max()) == 0.0
    background = torch.sigmoid(model.net.background).detach()
    assert torch.allclose(empty["rgb"], background.expand(n * n, 3))


# ---------------------------------------------------------------- the optional tinycudann grid
class _StandInEncoding(torch.nn.Module):
    """tcnn.Encoding's interface (params, half-precision output by default), computed by our grid, so
    that the glue of `TcnnHashGrid` is tested on machines without tinycudann. Not a tcnn check."""

    configs: list = []

    def __init__(self, n_input_dims, encoding_config, seed=1337, dtype=None):
        super().__init__()
        assert n_input_dims == 3
        _StandInEncoding.configs.append(dict(encoding_config))
        L, F = encoding_config["n_levels"], encoding_config["n_features_per_level"]
        top = encoding_config["base_resolution"] * encoding_config["per_level_scale"] ** (L - 1)
        cfg = HashGridConfig(L, F, encoding_config["log2_hashmap_size"], encoding_config["base_resolution"],
                             int(round(top)))  # fmt: skip
        self.inner = HashGrid(cfg)
        self.params = self.inner.table
        self.dtype = dtype or torch.half

    def forward(self, x):
        assert x.is_contiguous() and float(x.detach().min()) >= 0.0 and float(x.detach().max()) <= 1.0
        return self.inner(x).to(self.dtype)


def test_tcnn_backend_glue_with_a_stand_in(monkeypatch):
    import types

    from softnerf.model import encoders

    fake = types.SimpleNamespace(Encoding=_StandInEncoding)
    monkeypatch.setattr(encoders, "_import_tcnn", lambda: fake)
    monkeypatch.setattr(encoders.TcnnHashGrid, "device_type", "cpu")  # where the stand-in runs
    cfg = HashGridConfig(n_levels=4, features_per_level=2, log2_table_size=10, base_resolution=4,
                         max_resolution=64, backend="tcnn")  # fmt: skip
    g = encoders.make_hash_grid(cfg)
    assert isinstance(g, encoders.TcnnHashGrid)
    sent = _StandInEncoding.configs[-1]
    assert sent["otype"] == "HashGrid" and sent["n_levels"] == 4 and sent["log2_hashmap_size"] == 10
    assert sent["per_level_scale"] == pytest.approx(16 ** (1 / 3))  # 4 -> 64 in 3 steps
    x = torch.rand(30, 3) * 1.2 - 0.1  # a little outside [0, 1]: clamped
    out = g(x)
    assert out.dtype == torch.float32 and out.shape == (30, 8)
    g.set_active_levels(2)
    assert g.active_levels == 2 and torch.count_nonzero(g(x)[:, 4:]) == 0
    assert float(g.encoding.params.detach().abs().max()) <= cfg.init_scale  # our init, not tcnn's
    # in a model: the grid's parameters are trained with the grid's learning rate, the Eikonal term
    # reaches them through the double backward
    config = tiny()
    config.field.hash_grid.backend = "tcnn"
    config.field.hash_grid.features_per_level = 2
    model = SelfModel.create(config, BOX, RANGE, device="cpu")
    names = [n for n, _ in model.net.named_parameters() if "hash_grid" in n]
    assert names == ["field.hash_grid.encoding.params"]
    pts = torch.rand(64, 3, requires_grad=True)
    field = model.net.field
    feat = field.kinematic_encoder(torch.zeros(1, 4)).expand(64, -1)
    sdf = field.sdf_decoder(torch.cat([pts, field.hash_grid(pts), feat], -1))[:, 0]
    (grad,) = torch.autograd.grad(sdf.sum(), pts, create_graph=True)
    ((grad.norm(dim=-1) - 1.0) ** 2).mean().backward()
    assert field.hash_grid.encoding.params.grad is not None
    monkeypatch.setattr(encoders.TcnnHashGrid, "device_type", "cuda")
    with pytest.raises(ValueError, match="'tcnn' runs on CUDA only; device cpu"):
        SelfModel.create(config, BOX, RANGE, device="cpu")
    with pytest.raises(ValueError, match="'tcnn' runs on CUDA only; the points are on cpu"):
        field.hash_grid(pts)


def test_tcnn_backend_errors(monkeypatch, tmp_path):
    from softnerf.model import encoders

    cfg = HashGridConfig(features_per_level=3, backend="tcnn")
    with pytest.raises(ValueError, match="features_per_level: tinycudann supports 1, 2, 4 or 8"):
        encoders.make_hash_grid(cfg)
    with pytest.raises(
        ValueError, match="field.hash_grid.backend: expected one of 'torch', 'tcnn', got 'cuda'"
    ):
        HashGridConfig(backend="cuda")
    if _tcnn_on_cuda():
        pytest.skip("tinycudann and CUDA are here: the missing-backend message cannot be shown")
    with pytest.raises(ValueError, match="backend is 'tcnn'"):
        encoders.make_hash_grid(HashGridConfig(backend="tcnn"))
    # a model trained with tcnn, loaded where tcnn is missing: the file is named
    fake = __import__("types").SimpleNamespace(Encoding=_StandInEncoding)
    monkeypatch.setattr(encoders, "_import_tcnn", lambda: fake)
    monkeypatch.setattr(encoders.TcnnHashGrid, "device_type", "cpu")
    config = tiny()
    config.field.hash_grid.backend = "tcnn"
    SelfModel.create(config, BOX, RANGE, device="cpu").save(tmp_path / "tcnn.pt")
    monkeypatch.undo()
    with pytest.raises(ValueError, match="tcnn.pt: field.hash_grid.backend is 'tcnn'"):
        SelfModel.load(tmp_path / "tcnn.pt", device="cpu")


def _tcnn_on_cuda() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import tinycudann  # noqa: F401
    except (ImportError, OSError):  # OSError: installed, but no build for this GPU
        return False
    return True


@pytest.mark.skipif(not _tcnn_on_cuda(), reason="needs tinycudann and CUDA")
def test_tcnn_backend_on_cuda_is_continuous_and_trains():
    from softnerf.model.encoders import make_hash_grid

    torch.manual_seed(0)
    cfg = HashGridConfig(n_levels=4, features_per_level=2, log2_table_size=12, base_resolution=4,
                         max_resolution=64, backend="tcnn")  # fmt: skip
    g = make_hash_grid(cfg).cuda()
    with torch.no_grad():
        g.encoding.params.uniform_(-1, 1)
    x = torch.rand(256, 3, device="cuda") * 0.9 + 0.05
    assert (g(x + 1e-4) - g(x)).abs().max() < 0.05  # trilinear: no jumps
    config = tiny()
    config.field.hash_grid.backend = "tcnn"
    model = SelfModel.create(config, BOX, RANGE, device="cuda")
    pts = np.random.default_rng(0).uniform(BOX[0], BOX[1], size=(50, 3))
    assert np.isfinite(model.sdf(pts, RANGE[:, 1])).all()
    assert g(x).dtype == torch.float32
    # the Eikonal term's double backward reaches the grid's parameters
    field = model.net.field
    p = torch.rand(256, 3, device="cuda", requires_grad=True)
    feat = field.kinematic_encoder(torch.zeros(1, 4, device="cuda")).expand(256, -1)
    sdf = field.sdf_decoder(torch.cat([p, field.hash_grid(p), feat], -1))[:, 0]
    (grad,) = torch.autograd.grad(sdf.sum(), p, create_graph=True)
    ((grad.norm(dim=-1) - 1.0) ** 2).mean().backward()
    params_grad = field.hash_grid.encoding.params.grad
    assert params_grad is not None and torch.isfinite(params_grad).all() and params_grad.abs().sum() > 0


def test_trbst_density_activation_is_checked():
    config = tiny()
    config.method = "trbst"
    config.trbst.density_activation = "Relu"
    with pytest.raises(ValueError, match="trbst.density_activation: expected 'relu' or 'softplus'"):
        SelfModel.create(config, BOX, RANGE, device="cpu")


class _Payload:
    """A pickle that would run a command when unpickled without weights_only."""

    def __reduce__(self):
        return (os.system, ("touch softnerf-pwned",))


def test_loading_a_model_file_runs_no_code(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save({"format": "softnerf-model/1", "config": {}, "payload": _Payload()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="evil.pt"):
        SelfModel.load(tmp_path / "evil.pt")
    assert not (tmp_path / "softnerf-pwned").exists()


def test_a_field_that_would_not_see_the_cables_is_refused():
    from softnerf.config import FieldConfig

    with pytest.raises(ValueError, match="field.kinematic_concat"):
        FieldConfig(kinematic_concat=False)
    assert FieldConfig(backbone=True, kinematic_concat=False).kinematic_concat is False


def test_configs_with_removed_options_load_when_off_and_are_refused_when_used():
    """Old run folders and the shipped model hold the deleted options at their off values: they load.
    A config that used one cannot be rebuilt faithfully, and says so naming the option."""
    from softnerf.config import Config

    data = tiny().to_dict()
    data["field"].update(deformation=False, deform_width=64, kinematic_init="torch")
    data["train"].update(cable_jitter=0.0, config_error_share=0.0, config_error_rate=0.1, error_map="image")
    assert Config.from_dict(data, source="old.json").to_dict() == tiny().to_dict()
    data["train"]["cable_jitter"] = 0.05
    with pytest.raises(ValueError, match="old.json: cable_jitter = 0.05: this option was removed"):
        Config.from_dict(data, source="old.json")
    data["train"]["cable_jitter"] = 0.0
    data["field"]["backbone_gravity"] = True  # a tendon map with gravity (measured, deleted)
    with pytest.raises(ValueError, match="old.json: backbone_gravity = True: this option was removed"):
        Config.from_dict(data, source="old.json")
    data["field"]["backbone_gravity"] = False
    assert Config.from_dict(data, source="old.json").to_dict() == tiny().to_dict()
    data["train"]["no_such_option"] = 1
    with pytest.raises(ValueError, match="unknown field 'no_such_option'"):
        Config.from_dict(data, source="old.json")


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"include_xyz": False},
        {"backbone": True},
        {"backbone": True, "kinematic_concat": False},
    ],
    ids=["paper", "no-xyz", "backbone", "backbone-only"],
)
def test_inference_query_equals_the_training_graph(changes, monkeypatch):
    """The no-autograd path (blocks of rows, the decoder's first layer in parts, a shared F_k computed
    once) gives the values of the concatenated-input forward, for one F_k shared by all points and for
    one per point, across block boundaries."""
    import softnerf.model.fields as fields

    monkeypatch.setattr(fields, "INFERENCE_ROWS", 64)
    cfg = tiny()
    for key, value in changes.items():
        setattr(cfg.field, key, value)
    torch.manual_seed(0)
    field = SelfModel.create(cfg, BOX, RANGE, device="cpu").net.field
    with torch.no_grad():  # a trained-looking field: no zero weights from the geometric init
        for p in field.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    x = torch.rand(300, 3) * 2 - 1
    cables = torch.rand(300, RANGE.shape[0]) * 2 - 1
    for f_k in (field.kinematic_features(cables[:1]).expand(300, -1), field.kinematic_features(cables)):
        f_k = f_k.detach()
        sdf, h = field.sdf_and_features(x, f_k)  # grad mode: the training forward
        assert sdf.requires_grad
        with torch.no_grad():
            sdf_i, h_i = field.sdf_and_features(x, f_k)
        assert not sdf_i.requires_grad
        assert torch.allclose(sdf_i, sdf, atol=1e-5, rtol=1e-5)
        assert torch.allclose(h_i, h, atol=1e-5, rtol=1e-5)
        assert sdf.std() > 1e-3  # the values vary: the comparison is not between constants
