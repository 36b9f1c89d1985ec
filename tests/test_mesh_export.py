"""`softnerf mesh --out` in every format trimesh writes, with vertex colours from the colour decoder
(`SelfModel.mesh(..., colors=True)`), on an analytic case: a model whose field is a sphere."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from softnerf.cli import main
from softnerf.config import tiny
from softnerf.eval import commands
from softnerf.model import SelfModel

BOX = np.array([[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]])  # centred at 0, scale 0.1 m
RANGE = np.array([[0.15, 0.2]] * 2)
CABLES = RANGE.mean(axis=1)
RGB8 = np.array([200, 100, 50])  # the hand-set decoder's colour, in 1/255
RES = 32


def _sphere_model(trbst: bool = False) -> tuple[SelfModel, float]:
    """A tiny model whose SDF is exactly |x| - r (the initial sphere, made exact: the decoder's fit of it
    is only approximate), and whose colour decoder gives RGB8 everywhere: its last layer's weights
    zeroed, its bias at logit(RGB8 / 255). Returns the model and the sphere's radius in metres."""
    torch.manual_seed(0)
    cfg = tiny()
    cfg.field.init_fit_steps = 0
    if trbst:
        cfg.method = "trbst"
    model = SelfModel.create(cfg, BOX, RANGE, device="cpu")
    radius = cfg.field.init_radius * float(model.net.norm.scale)
    if trbst:
        return model, radius
    field = model.net.field
    features = field.sdf_and_features

    def sphere(x: torch.Tensor, f_k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, h = features(x, f_k)  # the decoder's own geometry features still feed the colour decoder
        return x.norm(dim=-1) - cfg.field.init_radius, h

    field.sdf_and_features = sphere  # an instance attribute: field.sdf reads it too
    last = field.color_decoder[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.logit(torch.tensor(RGB8 / 255.0, dtype=torch.float32)))
    return model, radius


@pytest.fixture(scope="module")
def sphere():
    return _sphere_model()


@pytest.fixture
def run_of(tmp_path, monkeypatch):
    """A run folder whose `SelfModel.load` gives `model` (the exact sphere lives in the instance only)."""

    def make(model: SelfModel):
        run = tmp_path / "run"
        run.mkdir(exist_ok=True)
        monkeypatch.setattr(commands.SelfModel, "load", lambda path, device="auto": model)
        return run

    return make


def _read(path) -> trimesh.Trimesh:
    return trimesh.load(path, force="mesh")


def test_formats_are_trimesh_writers_less_the_non_files():
    formats = commands.mesh_formats()
    assert {"glb", "gltf", "obj", "off", "ply", "stl"} <= set(formats)
    assert not {"dict", "dict64", "stl_ascii", "xyz"} & set(formats)


def test_api_mesh_is_the_sphere_and_colors_are_the_decoders(sphere):
    model, radius = sphere
    plain = model.mesh(CABLES, resolution=RES)
    assert len(plain.faces) and plain.visual.kind is None  # no colours unless asked
    r = np.linalg.norm(plain.vertices, axis=1)
    assert np.abs(r - radius).max() < 0.01 * radius
    coloured = model.mesh(CABLES, resolution=RES, colors=True)
    np.testing.assert_array_equal(coloured.vertices, plain.vertices)
    vc = coloured.visual.vertex_colors
    assert vc.dtype == np.uint8 and vc.shape == (len(plain.vertices), 4)
    assert np.abs(vc[:, :3].astype(int) - RGB8).max() <= 1 and (vc[:, 3] == 255).all()


def test_colors_look_along_the_negative_vertex_normal(sphere, monkeypatch):
    """The decoder sees, at each vertex, the view direction -n (head-on): on a sphere about the origin,
    -x/|x|. A decoder that paints its view direction, (1 - d) / 2, paints (1 + x/|x|) / 2."""
    model, _ = sphere
    field = model.net.field
    seen = []

    def paint(x: torch.Tensor, view_dirs: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        seen.append(torch.is_grad_enabled())
        return (1.0 - view_dirs) / 2.0

    monkeypatch.setattr(field, "color", paint)
    surface = model.mesh(CABLES, resolution=RES, colors=True)
    outward = surface.vertices / np.linalg.norm(surface.vertices, axis=1, keepdims=True)
    got = surface.visual.vertex_colors[:, :3] / 255.0
    assert np.abs(got - (1.0 + outward) / 2.0).max() < 0.03  # vertex normals of a 32^3 marching cubes
    assert seen and not any(seen)  # without autograd


@pytest.mark.parametrize("fmt", ["obj", "glb", "gltf", "stl", "ply", "off"])
def test_every_format_reads_back_as_the_sphere(sphere, run_of, tmp_path, capsys, fmt):
    model, radius = sphere
    run = run_of(model)
    want = model.mesh(CABLES, resolution=RES)
    out = tmp_path / f"shape.{fmt.upper() if fmt == 'ply' else fmt}"  # the suffix in any case
    commands.mesh(run, tuple(CABLES), out, resolution=RES, device="cpu")
    assert f"wrote {out} ({len(want.vertices)} vertices" in capsys.readouterr().out
    got = _read(out)
    assert len(got.vertices) == len(want.vertices) and len(got.faces) == len(want.faces)
    assert np.abs(np.linalg.norm(got.vertices, axis=1) - radius).max() < 0.01 * radius
    assert [p.name for p in tmp_path.iterdir() if p.name != "run"] == [out.name]  # no temporary, no .mtl


@pytest.mark.parametrize("fmt", commands.COLOR_FORMATS)
def test_colors_come_back_from_the_formats_that_keep_them(sphere, run_of, tmp_path, fmt):
    model, _ = sphere
    run = run_of(model)
    out = tmp_path / f"shape.{fmt}"
    commands.mesh(run, tuple(CABLES), out, resolution=RES, colors=True, device="cpu")
    got = _read(out)
    assert got.visual.kind == "vertex"
    assert np.abs(got.visual.vertex_colors[:, :3].astype(int) - RGB8).max() <= 1


def _load_fails(path, device="auto"):
    raise AssertionError("the model was loaded: a check that must come before any work came after it")


def test_colors_refused_for_a_format_without_them_before_any_work(tmp_path, monkeypatch):
    (tmp_path / "run").mkdir()
    monkeypatch.setattr(commands.SelfModel, "load", _load_fails)
    for fmt in ("stl", "off"):
        with pytest.raises(ValueError, match=rf"--colors: a \.{fmt} file keeps no vertex colours.*\.ply"):
            commands.mesh(tmp_path / "run", tuple(CABLES), tmp_path / f"x.{fmt}", colors=True)
    assert not (tmp_path / "x.stl").exists() and not (tmp_path / "x.off").exists()


def test_bad_suffix_is_one_line_naming_out_before_any_work(tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    monkeypatch.setattr(commands.SelfModel, "load", _load_fails)
    for name in ("shape.txt", "shape", "shape.xyz", "shape.dict"):
        code = _cli(["mesh", "--run", str(run), "--cables", "0.17", "0.17", "--out", str(tmp_path / name)])
        err = capsys.readouterr().err.strip()
        assert code == 1 and len(err.splitlines()) == 1, err
        assert err.startswith("softnerf mesh: error: --out: cannot write a") and name in err
        assert ".glb, .gltf, .obj, .off, .ply, .stl" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_colors_refused_for_trbst_in_one_line(tmp_path, capsys):
    model, _ = _sphere_model(trbst=True)
    assert not model.has_colors
    with pytest.raises(ValueError, match="colors: the trbst model has no colour decoder"):
        model.mesh(CABLES, resolution=8, colors=True)
    run = tmp_path / "run"
    model.save(run / "model.pt")
    out = tmp_path / "t.ply"
    code = _cli(["mesh", "--run", str(run), "--cables", "0.17", "0.17", "--out", str(out), "--colors"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1, err
    assert "softnerf mesh: error: --colors: the trbst model has no colour decoder" in err
    assert not out.exists()


def test_a_failed_writer_leaves_no_file(sphere, run_of, tmp_path, monkeypatch):
    model, _ = sphere
    run = run_of(model)
    out = tmp_path / "shape.ply"
    out.write_bytes(b"the old mesh")

    def broken(surface, fmt):
        raise RuntimeError("writer failed")

    monkeypatch.setattr(commands, "_encode_mesh", broken)
    with pytest.raises(RuntimeError, match="writer failed"):
        commands.mesh(run, tuple(CABLES), out, resolution=RES)
    assert out.read_bytes() == b"the old mesh"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "shape.ply"]


def _cli(argv: list[str]) -> int:
    try:
        main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0
