"""Our datasets against nerfstudio's own parser (nerfstudio 1.1.5), field by field, without nerfstudio.

Every check says which key, what nerfstudio does with it and where that was read:
NS_PARSER = nerfstudio/data/dataparsers/nerfstudio_dataparser.py, `Nerfstudio._generate_dataparser_outputs`
(and `_get_fname`, `_load_3D_points`); the other files are named where they are used. `_ns_split` below
re-states the parser's split selection so that the tests run it on what we write.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial.transform import Rotation

from softnerf.cli import main
from softnerf.data import load_dataset, simulate_dataset
from softnerf.data.capture import (
    CaptureSettings,
    HandheldPath,
    PhoneCamera,
    load_capture_truth,
    simulate_capture,
)
from softnerf.data.dataset import DEPTH_UNIT_SCALE, DatasetError
from softnerf.data.export import export_nerfstudio
from softnerf.data.real.importer import ImportOptions, import_capture
from softnerf.data.real.poses import cam_from_world_from_c2w

HAVE_REAL = all(importlib.util.find_spec(m) is not None for m in ("cv2", "pycolmap"))

# nerfstudio/cameras/cameras.py CAMERA_MODEL_TO_TYPE: the camera_model values the parser accepts.
NS_CAMERA_MODELS = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE",
                    "EQUIRECTANGULAR", "FISHEYE624"}  # fmt: skip
# NS_PARSER: "orientation_override" replaces the config's orientation_method, a Literal of these
# (camera_utils.auto_orient_and_center_poses; "none" = no rotation).
NS_ORIENTATIONS = {"pca", "up", "vertical", "none"}


def _ns_split(meta: dict, root: Path, split: str) -> list[Path]:
    """The image files nerfstudio loads for `split`, as NS_PARSER chooses them (downscale factor 1):
    frames sorted by `_get_fname(file_path)` = root / file_path; if any of train/val/test_filenames
    exists, `{split}_filenames` must exist (else RuntimeError "list of filenames for split ... is
    missing"), each entry resolved the same way must be one of the frames (else RuntimeError "Some
    filenames ... were not found"), and the split is the frames in the list. Without any list it would
    split 90/10 by sorted name (eval_mode "fraction"), ignoring our per-frame `split`."""
    images = sorted(root / Path(f["file_path"]) for f in meta["frames"])
    if not any(f"{s}_filenames" in meta for s in ("train", "val", "test")):
        raise AssertionError("no split lists: nerfstudio would split 90/10 by file name")
    if f"{split}_filenames" not in meta:
        raise AssertionError(f"nerfstudio: RuntimeError: the list of filenames for split {split} is missing")
    wanted = {root / Path(x) for x in meta[f"{split}_filenames"]}
    assert wanted <= set(images), f"nerfstudio: RuntimeError: not found: {wanted - set(images)}"
    return [p for p in images if p in wanted]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_dataset(
        tmp_path_factory.mktemp("ns") / "ds", preset="tiny", configs=3, views=2, resolution=24,
        test_configs=1, progress=False, workers=1, depth=True,
    )  # fmt: skip


def test_splits_as_nerfstudio_reads_them(dataset: Path) -> None:
    meta = json.loads((dataset / "transforms.json").read_text())
    ds = load_dataset(dataset)
    path_of = {f.index: f.image_path for f in ds.frames}
    train = [path_of[f.index] for f in ds.split("train")]
    test = [path_of[f.index] for f in ds.split("test")]
    # train_filenames: every frame our trainer trains on (Dataset.split("train"), Trainer's split).
    assert _ns_split(meta, dataset, "train") == sorted(train)
    # test_filenames: the held-out configurations (ns-eval loads split "test").
    assert _ns_split(meta, dataset, "test") == sorted(test) and test
    # val_filenames (ns-train evaluates on split "val"): one view of each training configuration, taken
    # from train: those frames keep split=train in our format, so our own training loses none.
    val = _ns_split(meta, dataset, "val")
    assert set(val) <= set(train)
    by_path = {f.image_path: f for f in ds.frames}
    assert sorted(by_path[p].config for p in val) == sorted(ds.configs("train"))
    assert len({meta["frames"][by_path[p].index]["view"] for p in val}) == len(val)  # the views rotate
    assert ds.split("val") == []  # nothing moved out of our train split
    # The lists hold the frames' file_path strings exactly (no "./", no absolute paths).
    assert set(meta["train_filenames"]) | set(meta["test_filenames"]) == {
        f["file_path"] for f in meta["frames"]
    }


def test_no_test_configurations_still_gives_every_split(tmp_path: Path) -> None:
    out = simulate_dataset(tmp_path / "d", preset="tiny", configs=2, views=2, resolution=16, test_configs=0,
                           progress=False, workers=1)  # fmt: skip
    meta = json.loads((out / "transforms.json").read_text())
    # NS_PARSER raises when one list exists and the asked split has none; an empty test list would give
    # nerfstudio an empty evaluation set: test falls back to the val list.
    assert _ns_split(meta, out, "test") == _ns_split(meta, out, "val") != []


def test_cameras_and_frame_fields(dataset: Path) -> None:
    meta = json.loads((dataset / "transforms.json").read_text())
    ds = load_dataset(dataset)
    # NS_PARSER: fl_x, fl_y, cx, cy, h, w at the top level are "fixed" for every frame (else each frame
    # must carry them); camera_model maps through CAMERA_MODEL_TO_TYPE; any of k1, k2, k3, p1, p2 at the
    # top level makes the distortion fixed too (camera_utils.get_distortion_params).
    cam = ds.frames[0].camera
    assert meta["camera_model"] in NS_CAMERA_MODELS and meta["camera_model"] == "OPENCV"
    assert (meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]) == (cam.fx, cam.fy, cam.cx, cam.cy)
    assert (meta["w"], meta["h"]) == (cam.width, cam.height) and isinstance(meta["w"], int)
    assert all(k in meta for k in ("k1", "k2", "p1", "p2"))
    for rec, frame in zip(meta["frames"], ds.frames):
        # transform_matrix: camera-to-world, OpenGL axes (the camera looks along -Z): nerfstudio's
        # Cameras(camera_to_worlds=poses[:, :3, :4]); pixel centres at +0.5 as ours.
        c2w = np.array(rec["transform_matrix"])
        assert c2w.shape == (4, 4) and np.allclose(c2w[3], [0, 0, 0, 1])
        assert np.allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-9)
        to_box = ds.scene_box.mean(axis=0) - c2w[:3, 3]
        assert -c2w[:3, 2] @ to_box / np.linalg.norm(to_box) > 0.9  # looks at the robot
        # mask_path: NS_PARSER requires it on every frame or none; data_utils.get_image_mask_tensor_from_path
        # reads it as one channel, non-zero = "use this pixel" (our 255 = robot: see export for nerfstudio).
        with Image.open(frame.mask_path) as im:
            assert im.mode == "L"
    # orientation_override "none": no rotation (our +Z is up already); centring and auto-scaling are
    # dataparser options, not transforms.json keys (see softnerf.data.dataset.nerfstudio_keys).
    assert meta["orientation_override"] in NS_ORIENTATIONS and meta["orientation_override"] == "none"
    assert "applied_scale" not in meta  # NS_PARSER would multiply dataparser_scale by it


def test_depth_as_nerfstudio_reads_it(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    meta = json.loads((dataset / "transforms.json").read_text())
    ds = load_dataset(dataset)
    # depth_file_path (not depth_path): NS_PARSER reads only this key, on every frame or none.
    assert all("depth_file_path" in f and "depth_path" not in f for f in meta["frames"])
    # The unit: nerfstudio's DepthDataset.get_metadata (nerfstudio/data/datasets/depth_dataset.py) scales the
    # raw PNG (data_utils.get_depth_image_from_path: cv2.IMREAD_ANYDEPTH, 16-bit) by its *option*
    # depth_unit_scale_factor (default 1e-3) times dataparser_scale; we state ours at the top level.
    assert meta["depth_unit_scale_factor"] == DEPTH_UNIT_SCALE == 1e-4
    assert (
        "depth_unit_scale_factor" in meta["depth_unit"] and "--depth-unit-scale-factor" in meta["depth_unit"]
    )
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])  # `softnerf simulate --depth`'s help states the unit and the option
    help_text = " ".join(capsys.readouterr().out.split())
    assert "1e-4" in help_text and "depth_file_path" in help_text and "--depth-unit-scale-factor" in help_text
    frame = ds.frames[0]
    with Image.open(frame.depth_path) as im:
        raw = np.asarray(im).astype(np.float64)
    assert raw.ndim == 2 and raw.max() > 255  # one 16-bit channel
    metres = raw * meta["depth_unit_scale_factor"]
    np.testing.assert_allclose(np.where(raw > 0, metres, np.inf), ds.load_depth(frame), rtol=1e-6)
    # z-depth, as depth-nerfacto assumes by default (is_euclidean_depth False: it multiplies by the ray's
    # directions_norm, nerfstudio/models/depth_nerfacto.py): back-projected along each ray by depth /
    # cos(angle to the viewing axis), the pixels land on the true surface.
    mesh = trimesh.load(ds.mesh_path(frame.config), process=False)
    rows, cols = np.nonzero(raw > 0)
    origins, dirs = frame.camera.rays(np.stack([cols, rows], axis=1))
    hit, index_ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    z_true = (hit - origins[index_ray]) @ frame.camera.forward
    np.testing.assert_allclose(metres[rows[index_ray], cols[index_ray]], z_true, atol=2e-4)


def test_older_datasets_with_depth_path_still_read(dataset: Path, tmp_path: Path) -> None:
    meta = json.loads((dataset / "transforms.json").read_text())
    for f in meta["frames"]:
        f["depth_path"] = f.pop("depth_file_path")
    old = tmp_path / "old"
    old.mkdir()
    for sub in ("images", "masks", "depth"):
        (old / sub).symlink_to(dataset / sub)
    (old / "transforms.json").write_text(json.dumps(meta))
    a, b = load_dataset(dataset), load_dataset(old)
    assert b.frames[0].depth_key == "depth_path" and a.frames[0].depth_key == "depth_file_path"
    np.testing.assert_array_equal(a.load_depth(a.frames[1]), b.load_depth(b.frames[1]))
    (old / "depth").unlink()
    with pytest.raises(DatasetError, match=r"frames\[0\]\.depth_path"):
        load_dataset(old)


# ---------------------------------------------------------------- softnerf export nerfstudio
def test_export_one_configuration(dataset: Path, tmp_path: Path) -> None:
    ds = load_dataset(dataset)
    out = export_nerfstudio(dataset, 2, tmp_path / "scene", eval_every=8)
    meta = json.loads((out / "transforms.json").read_text())
    frames = ds.frames_of(2)
    assert len(meta["frames"]) == len(frames) and meta["softnerf_export"]["config"] == 2
    np.testing.assert_allclose(meta["softnerf_export"]["cable_lengths"], frames[0].cable_lengths)
    # Splits: views 0, 8, ... are val and test (nerfstudio's eval_interval 8 rule), the others train.
    assert [p.name for p in _ns_split(meta, out, "val")] == [frames[0].image_path.name]
    assert [p.name for p in _ns_split(meta, out, "train")] == [frames[1].image_path.name]
    assert _ns_split(meta, out, "test") == _ns_split(meta, out, "val")
    assert meta["orientation_override"] == "none"
    # the ns-train line that reads it right: metres kept, and nerfstudio's own depth unit option
    command = meta["nerfstudio_notes"]["train_command"]
    assert f"--data {tmp_path / 'scene'} " in command and "--auto-scale-poses False" in command
    assert f"--depth-unit-scale-factor {meta['depth_unit_scale_factor']:g}" in command
    for key in ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h"):
        assert meta[key] == ds.meta[key]
    for rec, frame in zip(meta["frames"], frames):
        # No mask_path: nerfstudio would sample rays only inside it (pixel_samplers.PixelSampler,
        # splatfacto's loss mask), never teaching the empty space around the robot.
        assert "mask_path" not in rec
        assert np.allclose(rec["transform_matrix"], frame.camera.c2w)
        # RGBA: base_dataset.InputDataset.get_numpy_image keeps 4 channels (the parser sets no
        # alpha_color) and the models composite them on their background before the loss
        # (renderers.RGBRenderer.blend_background_for_loss_computation, splatfacto composite_with_background).
        with Image.open(out / rec["file_path"]) as im:
            assert im.mode == "RGBA"
            rgba = np.asarray(im)
        mask = ds.load_mask(frame)
        np.testing.assert_array_equal(rgba[..., 3], np.where(mask, 255, 0))
        np.testing.assert_array_equal(rgba[..., :3], ds.load_image(frame))
        # depth_file_path in our unit, only on the robot (a backdrop's depth would contradict alpha = 0).
        with Image.open(out / rec["depth_file_path"]) as im:
            raw = np.asarray(im)
        assert not raw[~mask].any()
        np.testing.assert_allclose(
            raw[mask] * meta["depth_unit_scale_factor"], ds.load_depth(frame)[mask], rtol=1e-6
        )
    # ply_file_path (NS_PARSER with load_3D_points, as splatfacto sets it: `data_dir / ply_file_path`,
    # then the points get the same transform and scale as the poses): the robot's surface, in metres.
    assert meta["ply_file_path"] == "sparse_pc.ply"
    cloud = trimesh.load(out / meta["ply_file_path"])
    assert len(cloud.vertices) > 0 and cloud.colors.shape[0] == len(cloud.vertices)
    mesh = trimesh.load(ds.mesh_path(2), process=False)
    bounds = np.asarray(mesh.bounds)
    assert np.all(cloud.vertices >= bounds[0] - 2e-3) and np.all(cloud.vertices <= bounds[1] + 2e-3)


def test_export_every_view_everywhere(dataset: Path, tmp_path: Path) -> None:
    out = export_nerfstudio(dataset, 0, tmp_path / "all", eval_every=0)
    meta = json.loads((out / "transforms.json").read_text())
    assert _ns_split(meta, out, "train") == _ns_split(meta, out, "val") == _ns_split(meta, out, "test")
    assert len(_ns_split(meta, out, "train")) == 2


def test_export_bad_input(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tf = dataset / "transforms.json"
    with pytest.raises(DatasetError, match=rf"{tf}: config: no configuration 9 in the dataset; it has 0-2"):
        export_nerfstudio(dataset, 9, tmp_path / "x")
    with pytest.raises(ValueError, match="eval_every"):
        export_nerfstudio(dataset, 0, tmp_path / "x", eval_every=-1)
    with pytest.raises(ValueError, match="inside the dataset"):
        export_nerfstudio(dataset, 0, dataset / "scene")
    assert not (tmp_path / "x").exists() and not (dataset / "scene").exists()
    # An existing non-empty folder is never replaced without overwrite, and with it only an earlier export.
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="already exists"):
        export_nerfstudio(dataset, 0, busy)
    with pytest.raises(FileExistsError, match="not a nerfstudio scene"):
        export_nerfstudio(dataset, 0, busy, overwrite=True)
    assert (busy / "notes.txt").read_text() == "mine"
    with pytest.raises(FileExistsError, match="not a softnerf export"):  # e.g. another dataset
        export_nerfstudio(dataset, 0, _copy_of_transforms(dataset, tmp_path / "other"), overwrite=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    export_nerfstudio(dataset, 0, empty)  # an empty folder is no data to lose
    export_nerfstudio(dataset, 1, empty, overwrite=True)  # an earlier export is replaced
    assert json.loads((empty / "transforms.json").read_text())["softnerf_export"]["config"] == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary leftovers
    # The command line: one line naming the file and field, exit status 1.
    with pytest.raises(SystemExit) as exit_info:
        main(["export", "nerfstudio", "--data", str(dataset), "--config", "5", "--out", str(tmp_path / "y")])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "transforms.json: config: no configuration 5" in err
    main(["export", "nerfstudio", "--data", str(dataset), "--config", "1", "--out", str(tmp_path / "y")])
    out = capsys.readouterr().out
    assert "configuration 1" in out and (tmp_path / "y" / "images").is_dir()
    assert "train it with: ns-train" in out and f"--data {tmp_path / 'y'} " in out


def _copy_of_transforms(dataset: Path, where: Path) -> Path:
    """A folder holding a dataset's transforms.json (not an export): --overwrite must not replace it."""
    where.mkdir()
    (where / "transforms.json").write_text((dataset / "transforms.json").read_text())
    return where


# ---------------------------------------------------------------- the real-robot import
@pytest.mark.skipif(not HAVE_REAL, reason="needs the `real` extra (pycolmap, OpenCV)")
def test_import_writes_applied_transform_and_colmap_points(tmp_path: Path) -> None:
    settings = CaptureSettings(actuations=2, path=HandheldPath(frames=8, blur_fraction=0.0),
                               phone=PhoneCamera(width=192, height=108), photos=True)  # fmt: skip
    cap = simulate_capture(tmp_path / "cap", settings)
    truth = load_capture_truth(cap)
    # A COLMAP model of the true cameras in a world of its own: x_colmap = s R x_true + t.
    s, rot, t = (
        2.5,
        Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix(),
        np.array([0.3, -1, 2]),
    )
    model = tmp_path / "model"
    model.mkdir()
    intr = truth.data["intrinsics"]
    (model / "cameras.txt").write_text(
        f"1 PINHOLE {intr['width']} {intr['height']} {intr['fx']} {intr['fy']} {intr['cx']} {intr['cy']}\n"
    )
    lines, colmap_c2w = [], {}
    for name in truth.names:
        for k in range(settings.path.frames):
            c2w = truth.camera(name, k).c2w.copy()
            c2w[:3, :3] = rot @ c2w[:3, :3]
            c2w[:3, 3] = s * rot @ c2w[:3, 3] + t
            w2c = cam_from_world_from_c2w(c2w)
            qx, qy, qz, qw = Rotation.from_matrix(w2c[:, :3]).as_quat()
            key = f"{name}/{k:06d}.png"
            colmap_c2w[key] = c2w
            lines += [
                f"{len(lines) // 2 + 1} {qw} {qx} {qy} {qz} {w2c[0, 3]} {w2c[1, 3]} {w2c[2, 3]} 1 {key}",
                "",
            ]
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    verts = np.asarray(trimesh.load(truth.mesh_path("c000")).vertices)[::7]
    points = s * verts @ rot.T + t
    i = np.arange(len(points))
    colours = np.stack([i % 256, i // 256 % 256, np.full_like(i, 77)], axis=1)  # distinct: a key per point
    (model / "points3D.txt").write_text(
        "".join(
            f"{i + 1} {p[0]} {p[1]} {p[2]} {c[0]} {c[1]} {c[2]} 0.5\n"
            for i, (p, c) in enumerate(zip(points, colours))
        )
    )
    opts = ImportOptions(frames=settings.path.frames, colmap_model=model, test_configs=("c001",))
    out = import_capture(tmp_path / "ds", cap / "cables.csv", cap / "photos", opts, log=None)
    meta = json.loads((out / "transforms.json").read_text())
    ds = load_dataset(out)

    # applied_transform: 3x4, source (COLMAP) world -> saved world, as ns-process-data writes it. NS_PARSER
    # applies it to nothing; it becomes part of dataparser_transform (base_dataparser
    # transform_poses_to_original_space maps back with it): positions must map exactly.
    applied = np.array(meta["applied_transform"])
    assert applied.shape == (3, 4) and "applied_scale" not in meta
    for c in ds.configs():
        info = ds.config_info(c)
        for frame, file in zip(ds.frames_of(c), info["files"]):
            src = colmap_c2w[f"{info['name']}/{file}"]
            np.testing.assert_allclose(
                applied @ np.append(src[:3, 3], 1.0), frame.camera.c2w[:3, 3], atol=1e-9
            )
            scale = np.cbrt(np.linalg.det(applied[:, :3]))
            np.testing.assert_allclose(
                applied[:, :3] / scale @ src[:3, :3], frame.camera.c2w[:3, :3], atol=1e-9
            )
    # ply_file_path: COLMAP's points in the saved world (NS_PARSER `_load_3D_points` gives them the
    # dataparser's own transform and scale only), with their colours (it reads pcd.colors unconditionally).
    assert meta["ply_file_path"] == "sparse_pc.ply"
    cloud = trimesh.load(out / meta["ply_file_path"])
    order = np.lexsort(np.asarray(cloud.colors[:, :3]).T)
    expect = points @ applied[:, :3].T + applied[:, 3]
    want = np.lexsort(np.asarray(colours, dtype=np.uint8).T)
    np.testing.assert_allclose(cloud.vertices[order], expect[want], atol=1e-5 * np.abs(expect).max())
    # The splits: the held-out actuation is nerfstudio's test split.
    assert {p.name[:4] for p in _ns_split(meta, out, "test")} == {"c001"}
    assert {p.name[:4] for p in _ns_split(meta, out, "train")} == {"c000"}
