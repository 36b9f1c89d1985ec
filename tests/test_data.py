"""Cameras, the ray-caster, the dataset format and simulated datasets (softnerf.data).

Answers are analytic (pinhole formula, the silhouette and depth of a sphere) or come from an
independent rasteriser written here, never from the code under test.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from softnerf.cli import main
from softnerf.data import (
    Camera,
    DatasetError,
    DatasetWriter,
    camera_rig,
    load_dataset,
    look_at,
    simulate_dataset,
)
from softnerf.data.dataset import decode_rgb
from softnerf.data.raycast import RayCaster, make_backdrop, mask_from_colour, render_mesh, robot_surface
from softnerf.data.simulate import choose_test_configs, sample_cable_lengths


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def _camera(rng: np.random.Generator, **kw) -> Camera:
    c2w = np.eye(4)
    c2w[:3, :3] = _random_rotation(rng)
    c2w[:3, 3] = rng.normal(size=3)
    args = dict(fx=80.0, fy=95.0, cx=33.3, cy=21.7, width=64, height=48)
    args.update(kw)
    return Camera(c2w, **args)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


# ---------------------------------------------------------------- cameras
def test_point_on_optical_axis_lands_on_principal_point():
    cam = _camera(np.random.default_rng(0))
    eye, back = cam.c2w[:3, 3], cam.c2w[:3, 2]
    uv, depth = cam.project((eye - 2.5 * back)[None])  # the camera looks along -Z
    np.testing.assert_allclose(uv[0], [cam.cx, cam.cy], atol=1e-9)
    np.testing.assert_allclose(depth, [2.5], atol=1e-12)


def test_pinhole_formula_with_opengl_axes():
    cam = _camera(np.random.default_rng(1))
    x, y, z = 0.3, -0.2, 1.7  # camera frame: +X right, +Y up, the point 1.7 in front (-Z)
    world = cam.c2w @ np.array([x, y, -z, 1.0])
    uv, depth = cam.project(world[None, :3])
    np.testing.assert_allclose(uv[0], [cam.cx + cam.fx * x / z, cam.cy - cam.fy * y / z], atol=1e-9)
    np.testing.assert_allclose(depth, [z], atol=1e-12)
    # Behind the camera: no pixel.
    uv_b, depth_b = cam.project((cam.c2w @ np.array([x, y, +z, 1.0]))[None, :3])
    assert depth_b[0] < 0 and np.all(np.isnan(uv_b))


def test_look_at_axes():
    c2w = look_at([1.0, 0.0, 0.0], [0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0])
    # Looking along -X from +X with +Z up: right is +Y, up is +Z, back (+Z_cam) is +X.
    np.testing.assert_allclose(c2w[:3, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 2], [1, 0, 0], atol=1e-12)
    # Straight down the up axis still gives a proper rotation.
    top = look_at([0.0, 0.0, 2.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(top[:3, :3].T @ top[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(-top[:3, 2], [0, 0, -1], atol=1e-12)


@pytest.mark.parametrize("distortion", [{}, {"k1": 0.08, "k2": -0.02, "p1": 0.004, "p2": -0.003}])
def test_rays_and_project_are_inverse(distortion):
    rng = np.random.default_rng(2)
    cam = _camera(rng, **distortion)
    pixels = np.stack([rng.integers(0, cam.width, 200), rng.integers(0, cam.height, 200)], axis=1)
    origins, dirs = cam.rays(pixels)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(origins, np.broadcast_to(cam.c2w[:3, 3], origins.shape))
    t = rng.uniform(0.5, 5.0, size=(200, 1))
    uv, depth = cam.project(origins + t * dirs)
    np.testing.assert_allclose(uv, pixels + 0.5, atol=1e-6)
    np.testing.assert_allclose(depth, t[:, 0] * (dirs @ cam.forward), atol=1e-9)


def test_rays_all_pixels_row_major():
    cam = _camera(np.random.default_rng(3))
    _, dirs = cam.rays()
    assert dirs.shape == (cam.width * cam.height, 3)
    _, one = cam.rays(np.array([[5, 2]]))  # (col, row) -> index row * W + col
    np.testing.assert_allclose(dirs[2 * cam.width + 5], one[0])


def test_camera_dict_roundtrip_uses_nerfstudio_names():
    cam = _camera(np.random.default_rng(4), k1=0.01)
    d = json.loads(json.dumps(cam.to_dict()))
    assert {"fl_x", "fl_y", "cx", "cy", "w", "h", "transform_matrix", "k1"} <= set(d)
    back = Camera.from_dict(d)
    np.testing.assert_allclose(back.c2w, cam.c2w)
    assert (back.fx, back.fy, back.cx, back.cy, back.width, back.height, back.k1) == (
        cam.fx,
        cam.fy,
        cam.cx,
        cam.cy,
        cam.width,
        cam.height,
        cam.k1,
    )


def test_camera_rejects_bad_matrix():
    with pytest.raises(ValueError, match="c2w"):
        Camera(np.diag([2.0, 1.0, 1.0, 1.0]), 10, 10, 5, 5, 10, 10)
    with pytest.raises(ValueError, match="c2w"):
        Camera(np.eye(3), 10, 10, 5, 5, 10, 10)


def test_camera_rig_sees_the_box_from_all_around():
    box = np.array([[-0.02, -0.15, -0.2], [0.22, 0.15, 0.1]])
    center = box.mean(axis=0)
    cams = camera_rig(center, 0.6, n_views=65, width=100, box=box)
    assert len(cams) == 65
    corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    elevations = []
    for cam in cams:
        to_center = center - cam.position
        np.testing.assert_allclose(cam.forward, to_center / np.linalg.norm(to_center), atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(to_center), 0.6, atol=1e-9)
        uv, depth = cam.project(corners)
        assert np.all(depth > 0)
        assert np.all((uv >= 0) & (uv <= [cam.width, cam.height]))
        elevations.append(math.degrees(math.asin(-cam.forward[2])))
    assert min(elevations) < -45 and max(elevations) > 45 and any(abs(e) < 1 for e in elevations)
    azimuths = [math.atan2(-c.forward[1], -c.forward[0]) for c in cams]
    assert np.ptp(np.cos(azimuths)) > 1.9 and np.ptp(np.sin(azimuths)) > 1.9
    # The box is fitted tightly: some corner lands near the image border.
    extent = max(np.max(np.abs(c.project(corners)[0] - 50.0)) for c in cams)
    assert 42 < extent <= 50


# ---------------------------------------------------------------- ray-caster
def _sphere_view(radius: float = 0.1, distance: float = 0.5, size: int = 96):
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    c2w = look_at([0.0, -distance, 0.0], [0.0, 0.0, 0.0])
    cam = Camera(c2w, fx=120.0, fy=120.0, cx=size / 2 + 1.3, cy=size / 2 - 2.1, width=size, height=size)
    return mesh, cam


def test_sphere_silhouette_and_depth_are_analytic():
    radius, distance = 0.1, 0.5
    mesh, cam = _sphere_view(radius, distance)
    result = render_mesh(mesh, cam)
    # Analytic: the ray at angle theta from the axis to the centre hits iff sin(theta) < R / D.
    _, dirs = cam.rays()
    cos_t = dirs @ cam.forward
    sin_t = np.sqrt(np.clip(1 - cos_t**2, 0, None))
    disk = (sin_t < radius / distance).reshape(cam.height, cam.width)
    assert _iou(result.mask, disk) > 0.985
    # Disagreement only within a pixel of the rim.
    rim = np.abs(sin_t - radius / distance).reshape(disk.shape) < 1.5 * (1 / cam.fx)
    assert not np.any((result.mask != disk) & ~rim)
    t = distance * cos_t - np.sqrt(np.clip(radius**2 - distance**2 * sin_t**2, 0, None))
    depth = (t * cos_t).reshape(disk.shape)
    inner = (sin_t < 0.9 * radius / distance).reshape(disk.shape)
    np.testing.assert_allclose(result.depth[inner], depth[inner], atol=2e-4 * radius / 0.1)
    assert np.all(np.isinf(result.depth[~result.mask]))
    assert result.rgb.dtype == np.uint8 and result.rgb.shape == (cam.height, cam.width, 3)


def test_mask_recovered_from_colour_and_shading_is_lambertian():
    mesh, cam = _sphere_view()
    result = render_mesh(mesh, cam)
    np.testing.assert_array_equal(mask_from_colour(result.rgb), result.mask)
    grey = result.rgb[result.mask].astype(int)
    assert np.all(grey[:, 0] == grey[:, 1]) and np.all(grey[:, 1] == grey[:, 2])
    assert np.ptp(grey[:, 0]) > 60  # shaded, not flat
    assert len(np.unique(result.rgb[~result.mask].reshape(-1, 3), axis=0)) == 1  # one background grey


def test_backdrop_is_textured_but_not_in_the_mask():
    mesh, cam = _sphere_view()
    plain = render_mesh(mesh, cam)
    with_room = render_mesh(mesh, cam, backdrop=make_backdrop([0, 0, 0], 2.0))
    np.testing.assert_array_equal(with_room.mask, plain.mask)
    np.testing.assert_array_equal(with_room.rgb[plain.mask], plain.rgb[plain.mask])
    assert np.all(np.isfinite(with_room.depth))  # every ray hits the room
    background = with_room.rgb[~plain.mask].astype(float)
    assert background.std(axis=0).min() > 5  # a texture, not a flat colour


def test_culling_to_the_footprint_changes_nothing():
    mesh, cam = _sphere_view(radius=0.05)
    caster = RayCaster([robot_surface(mesh)])
    assert caster.footprint(cam) is not None and len(caster.footprint(cam)) < 0.5 * cam.width * cam.height
    # Also a sphere cut by the image border (shifted principal point).
    shifted = Camera(cam.c2w, cam.fx, cam.fy, 5.0, 90.0, cam.width, cam.height)
    for c in (cam, shifted):
        a, b = caster.render(c), caster.render(c, cull=False)
        assert a.mask.any()
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_array_equal(a.depth, b.depth)
        origins, dirs = c.rays()
        np.testing.assert_array_equal(caster.render(c, rays=(origins, dirs)).mask, b.mask)


def test_raycaster_reuses_scene_for_many_views():
    mesh, _ = _sphere_view()
    caster = RayCaster([robot_surface(mesh)])
    cams = camera_rig([0, 0, 0], 0.6, n_views=6, width=40, box=np.array([[-0.1] * 3, [0.1] * 3]))
    for cam in cams:  # a sphere looks the same from everywhere
        r = caster.render(cam)
        assert abs(int(r.mask.sum()) - int(caster.render(cams[0]).mask.sum())) <= 0.05 * r.mask.sum()


# ---------------------------------------------------------------- dataset format
NAMES = ["cable0", "cable1", "cable2", "cable3"]
RANGE = np.array([[0.18, 0.2]] * 4)
BOX = np.array([[-0.12, -0.12, -0.12], [0.12, 0.12, 0.12]])


def _write_standin(out: Path, n_configs: int = 3, n_views: int = 4, size: int = 32, **kw) -> list:
    """A small dataset of capsules bent to different angles (stand-in for the robot)."""
    cams = camera_rig(BOX.mean(0), 0.5, n_views=n_views, width=size, box=BOX)
    meshes = []
    with DatasetWriter(out, cable_names=NAMES, cable_length_range=RANGE, scene_box=BOX, **kw) as w:
        for c in range(n_configs):
            mesh = trimesh.creation.capsule(height=0.12, radius=0.02)
            mesh.apply_transform(trimesh.transformations.rotation_matrix(0.5 * c + 0.3, [1, 0, 0]))
            caster = RayCaster([robot_surface(mesh)])
            for v, cam in enumerate(cams):
                r = caster.render(cam)
                split = "test" if c == n_configs - 1 else "train"
                w.add_frame(
                    camera=cam,
                    cable_lengths=RANGE[:, 0] + 0.005 * c,
                    config=c,
                    split=split,
                    view=v,
                    image=r.rgb,
                    mask=r.mask,
                    depth=r.depth,
                )
            w.write_mesh(c, mesh)
            meshes.append(mesh)
    return meshes


def test_dataset_roundtrip(tmp_path):
    out = tmp_path / "ds"
    _write_standin(out)
    ds = load_dataset(out)
    assert (out / "images" / "c000_v00.png").is_file() and (out / "masks" / "c002_v03.png").is_file()
    assert len(ds.frames) == 12 and ds.num_cables == 4 and ds.cable_names == NAMES
    np.testing.assert_allclose(ds.cable_length_range, RANGE)
    np.testing.assert_allclose(ds.scene_box, BOX)
    assert sorted(ds.configs()) == [0, 1, 2] and sorted(ds.configs("test")) == [2]
    np.testing.assert_allclose(ds.configs()[1], RANGE[:, 0] + 0.005)
    assert [f.config for f in ds.split("test")] == [2] * 4
    frame = ds.frames[5]
    image, mask = ds.load_image(frame), ds.load_mask(frame)
    assert image.shape == (32, 32, 3) and image.dtype == np.uint8
    assert mask.dtype == bool and 0 < mask.sum() < mask.size
    np.testing.assert_array_equal(mask_from_colour(image), mask)
    raw_mask = np.asarray(Image.open(frame.mask_path))
    assert raw_mask.dtype == np.uint8 and set(np.unique(raw_mask)) == {0, 255}
    depth = ds.load_depth(frame)
    assert np.all(np.isfinite(depth[mask])) and np.all(np.isinf(depth[~mask]))
    assert ds.mesh_path(1) == out / "meshes" / "c001.ply" and ds.mesh_path(7) is None
    assert trimesh.load(ds.mesh_path(1)).is_watertight
    tf = json.loads((out / "transforms.json").read_text())
    assert tf["camera_model"] == "OPENCV" and tf["w"] == 32 and tf["h"] == 32
    assert {"file_path", "mask_path", "transform_matrix", "cable_lengths", "config", "split"} <= set(
        tf["frames"][0]
    )
    assert not list(tmp_path.glob(".ds*"))  # no temporary folders left


def test_overwrite_refused_then_allowed(tmp_path):
    out = tmp_path / "ds"
    _write_standin(out, n_configs=1, n_views=1)
    with pytest.raises(FileExistsError, match="overwrite"):
        _write_standin(out, n_configs=1, n_views=1)
    _write_standin(out, n_configs=2, n_views=1, overwrite=True)
    assert len(load_dataset(out).frames) == 2
    other = tmp_path / "not_a_dataset"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="not a dataset"):
        _write_standin(other, n_configs=1, n_views=1, overwrite=True)
    assert (other / "precious.txt").read_text() == "keep"


def test_failed_write_leaves_nothing(tmp_path):
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        with DatasetWriter(out, cable_names=NAMES, cable_length_range=RANGE, scene_box=BOX):
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def _corrupt(root: Path, edit) -> None:
    tf = json.loads((root / "transforms.json").read_text())
    edit(tf)
    (root / "transforms.json").write_text(json.dumps(tf))


def _frame(i: int, **changes):
    def edit(tf):
        for k, v in changes.items():
            if v is None:
                tf["frames"][i].pop(k)
            else:
                tf["frames"][i][k] = v

    return edit


@pytest.mark.parametrize(
    "case, field",
    [
        ("no_transforms", "transforms.json"),
        ("missing_image", "frames[1].file_path"),
        ("mask_wrong_size", "frames[2].mask_path"),
        ("no_cable_lengths", "frames[3].cable_lengths"),
        ("cable_count", "frames[4].cable_lengths"),
        ("nan_lengths", "frames[1].cable_lengths"),
        ("inf_matrix", "frames[0].transform_matrix"),
        ("unknown_split", "frames[2].split"),
        ("bad_matrix_shape", "frames[1].transform_matrix"),
        ("not_a_rotation", "frames[3].transform_matrix"),
        ("nan_scene_box", "scene_box"),
    ],
)
def test_load_dataset_errors_name_file_and_field(tmp_path, case, field):
    root = tmp_path / "ds"
    _write_standin(root, n_configs=2, n_views=3, size=16)
    if case == "no_transforms":
        (root / "transforms.json").unlink()
    elif case == "missing_image":
        (root / "images" / "c000_v01.png").unlink()
    elif case == "mask_wrong_size":
        Image.fromarray(np.zeros((16, 17), np.uint8)).save(root / "masks" / "c000_v02.png")
    elif case == "no_cable_lengths":
        _corrupt(root, _frame(3, cable_lengths=None))
    elif case == "cable_count":
        _corrupt(root, _frame(4, cable_lengths=[0.19, 0.19, 0.19]))
    elif case == "nan_lengths":
        _corrupt(root, _frame(1, cable_lengths=[0.19, float("nan"), 0.19, 0.19]))
    elif case == "inf_matrix":
        m = np.eye(4).tolist()
        m[0][3] = float("inf")
        _corrupt(root, _frame(0, transform_matrix=m))
    elif case == "unknown_split":
        _corrupt(root, _frame(2, split="training"))
    elif case == "bad_matrix_shape":
        _corrupt(root, _frame(1, transform_matrix=np.eye(3).tolist()))
    elif case == "not_a_rotation":
        _corrupt(root, _frame(3, transform_matrix=np.diag([1.0, 2.0, 1.0, 1.0]).tolist()))
    elif case == "nan_scene_box":
        _corrupt(root, lambda tf: tf.update(scene_box=[[0, 0, float("nan")], [1, 1, 1]]))
    with pytest.raises(DatasetError) as info:
        load_dataset(root)
    message = str(info.value)
    assert field in message
    if case != "no_transforms":
        assert "transforms.json" in message or ".png" in message


def test_frames_of_one_config_must_agree(tmp_path):
    root = tmp_path / "ds"
    _write_standin(root, n_configs=1, n_views=2, size=16)
    _corrupt(root, _frame(1, cable_lengths=[0.1, 0.1, 0.1, 0.1]))
    with pytest.raises(DatasetError, match=r"frames\[1\]\.cable_lengths"):
        load_dataset(root)


def test_top_level_lens_terms_are_read_or_refused_as_a_frames_are(tmp_path):
    """The shared intrinsics at the top of transforms.json reach `Camera.from_dict` whole: a top-level k3,
    or nerfstudio's distortion_params, is read; a lens term it cannot model (k4) or a bad value is refused
    in one line naming the file and the field, never dropped."""
    root = tmp_path / "ds"
    _write_standin(root, n_configs=1, n_views=2, size=16)
    tf_path = root / "transforms.json"
    _corrupt(root, lambda tf: tf.update(k3=0.004))
    assert [f.camera.k3 for f in load_dataset(root).frames] == [0.004, 0.004]
    _corrupt(root, lambda tf: (tf.pop("k3"), tf.update(distortion_params=[0.0, 0.0, 0.002, 0.0, 0.0, 0.0])))
    assert [f.camera.k3 for f in load_dataset(root).frames] == [0.002, 0.002]
    _corrupt(root, _frame(1, k3=0.001))  # a frame's own value wins, key by key
    assert [f.camera.k3 for f in load_dataset(root).frames] == [0.002, 0.001]
    for top, expect in [
        ({"k4": 0.01}, "k4: 0.01 is not modelled"),
        ({"k3": "0.004"}, "k3: not a number"),
        ({"distortion_params": [0.0] * 4}, "distortion_params: 4 values"),
    ]:
        _corrupt(root, lambda tf, top=top: (tf.pop("distortion_params", None), tf.update(top)))
        with pytest.raises(DatasetError) as info:
            load_dataset(root)
        message = str(info.value)
        assert message.startswith(f"{tf_path}: {expect}") and "\n" not in message, message
        _corrupt(root, lambda tf, top=top: [tf.pop(k) for k in top])


def _outside(tmp_path: Path, root: Path, rel: str) -> str:
    """A copy of the dataset's file `rel` outside the dataset folder; its absolute path."""
    outside = tmp_path / "elsewhere" / Path(rel).name
    outside.parent.mkdir(exist_ok=True)
    outside.write_bytes((root / rel).read_bytes())
    return str(outside)


def _empty_masks(root: Path) -> None:
    for path in (root / "masks").glob("*.png"):
        Image.fromarray(np.zeros((16, 16), np.uint8)).save(path)


def _translate(i: int, t: float):
    def edit(tf):
        tf["frames"][i]["transform_matrix"][0][3] = t

    return edit


@pytest.mark.parametrize(
    "case, field",
    [
        ("focal_huge_top", "transforms.json: fl_x: focal length"),
        ("focal_huge_frame", "frames[1].fl_y: focal length"),
        ("focal_tiny", "frames[0]: fl_x, fl_y, transform_matrix: the scene_box spans"),
        ("pose_far", "frames[2].transform_matrix: the camera is"),
        ("box_tiny", "transforms.json: scene_box: sides"),
        ("box_huge", "transforms.json: scene_box: sides"),
        ("duplicate_file", "frames[1].file_path: 'images/c000_v00.png' is also frames[0]'s"),
        ("duplicate_spelt_otherwise", "frames[4].file_path: './images//c001_v00.png' is also frames[3]'s"),
        ("absolute_image", "frames[0].file_path: "),
        ("dotdot_mask", "frames[2].mask_path: '../elsewhere/c000_v02.png' leaves the dataset folder"),
        ("absolute_depth", "frames[3].depth_file_path: "),
        ("dotdot_mesh", "configs[0].mesh_path: '../elsewhere/c000.ply' leaves the dataset folder"),
        ("all_masks_empty", "mask_path: every training mask is empty"),
    ],
)
def test_load_dataset_refuses_absurd_cameras_boxes_duplicates_outside_paths_and_empty_masks(
    tmp_path, case, field
):
    """Data that would train to garbage, or read files outside the dataset, is refused in one line naming
    the file and the field (docs/reliability.md, "Bad training data")."""
    root = tmp_path / "ds"
    _write_standin(root, n_configs=2, n_views=3, size=16)
    load_dataset(root)  # the intact data loads
    outside_mask = _outside(tmp_path, root, "masks/c000_v02.png")
    edits = {
        "focal_huge_top": lambda tf: tf.update(fl_x=1e308),
        "focal_huge_frame": _frame(1, fl_y=1e12),
        "focal_tiny": lambda tf: tf.update(fl_x=1e-6, fl_y=1e-6),
        "pose_far": _translate(2, 1e300),
        "box_tiny": lambda tf: tf.update(scene_box=[[0, 0, 0], [1e-9, 1e-9, 1e-9]]),
        "box_huge": lambda tf: tf.update(scene_box=[[-1e30, -1e30, -1e30], [1e30, 1e30, 1e30]]),
        "duplicate_file": _frame(1, file_path="images/c000_v00.png"),
        "duplicate_spelt_otherwise": _frame(4, file_path="./images//c001_v00.png"),
        "absolute_image": _frame(0, file_path=_outside(tmp_path, root, "images/c000_v00.png")),
        "dotdot_mask": _frame(2, mask_path=os.path.relpath(outside_mask, root)),
        "absolute_depth": _frame(3, depth_file_path=_outside(tmp_path, root, "depth/c001_v00.png")),
        "dotdot_mesh": lambda tf: tf["configs"][0].update(mesh_path="../elsewhere/c000.ply"),
        "all_masks_empty": lambda tf: _empty_masks(root),
    }  # fmt: skip
    _corrupt(root, edits[case])
    with pytest.raises(DatasetError) as info:
        load_dataset(root)
    message = str(info.value)
    assert field in message and "\n" not in message, message
    where = str(root) if case == "all_masks_empty" else str(root / "transforms.json")
    assert message.startswith(where), message


def test_outside_paths_are_read_only_when_allowed(tmp_path, monkeypatch):
    """SOFTNERF_ALLOW_OUTSIDE_PATHS=1 (or allow_outside_paths=True) reads an image named by an absolute
    path; without it the same transforms.json is refused."""
    root = tmp_path / "ds"
    _write_standin(root, n_configs=1, n_views=2, size=16)
    original = load_dataset(root).load_image(load_dataset(root).frames[0])
    outside = _outside(tmp_path, root, "images/c000_v00.png")
    (root / "images" / "c000_v00.png").unlink()
    _corrupt(root, _frame(0, file_path=outside))
    monkeypatch.delenv("SOFTNERF_ALLOW_OUTSIDE_PATHS", raising=False)
    with pytest.raises(DatasetError, match="SOFTNERF_ALLOW_OUTSIDE_PATHS=1"):
        load_dataset(root)
    ds = load_dataset(root, allow_outside_paths=True)
    assert ds.frames[0].image_path == Path(outside)
    monkeypatch.setenv("SOFTNERF_ALLOW_OUTSIDE_PATHS", "1")
    ds = load_dataset(root)
    np.testing.assert_array_equal(ds.load_image(ds.frames[0]), original)


def test_a_camera_facing_away_from_the_scene_box_is_a_warning(tmp_path, caplog):
    root = tmp_path / "ds"
    _write_standin(root, n_configs=1, n_views=3, size=16)

    def turn_round(tf):  # 180 degrees about the camera's own y axis: it looks away from the robot
        m = np.array(tf["frames"][1]["transform_matrix"])
        m[:3, 0], m[:3, 2] = -m[:3, 0], -m[:3, 2]
        tf["frames"][1]["transform_matrix"] = m.tolist()

    _corrupt(root, turn_round)
    with caplog.at_level("WARNING", logger="softnerf.data.dataset"):
        assert len(load_dataset(root).frames) == 3
    warned = [r.getMessage() for r in caplog.records if "scene_box lies outside the image" in r.getMessage()]
    assert len(warned) == 1 and "frames[1]" in warned[0] and "1 of 3 cameras" in warned[0], warned


def test_16_bit_greyscale_images_are_scaled_to_8_bits_not_white(tmp_path):
    """A 16-bit greyscale PNG as the RGB image: Pillow's own convert("RGB") clips it at 255 (solid white);
    it is read as grey v / 257 in all three channels."""
    root = tmp_path / "ds"
    _write_standin(root, n_configs=1, n_views=1, size=16)
    want = np.arange(256, dtype=np.uint8).reshape(16, 16)
    path = root / "images" / "c000_v00.png"
    Image.fromarray(want.astype(np.uint16) * 257).save(path)  # 0..65535
    with Image.open(path) as im:
        assert im.mode == "I;16" and (np.asarray(im.convert("RGB")) == 255).mean() > 0.99  # Pillow: white
    ds = load_dataset(root)
    rgb = ds.load_image(ds.frames[0])
    assert rgb.shape == (16, 16, 3) and rgb.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(rgb[..., c], want)
    # 32-bit (I) and float (F) greyscale, as other formats give them: 16-bit values, 8-bit values, 0..1
    for im in [
        Image.fromarray(want.astype(np.int32) * 257, mode="I"),
        Image.fromarray(want.astype(np.int32), mode="I"),
        Image.fromarray(want.astype(np.float32) / 255, mode="F"),
    ]:
        np.testing.assert_array_equal(decode_rgb(im), np.repeat(want[..., None], 3, axis=-1), err_msg=im.mode)
    with pytest.raises(ValueError, match="out of the 16-bit range"):
        decode_rgb(Image.fromarray(np.full((2, 2), 70000, np.int32), mode="I"))


# ---------------------------------------------------------------- sampling
def test_cable_lengths_quasi_random_and_deterministic():
    rng = np.array([[0.17, 0.2], [0.17, 0.2], [0.16, 0.2], [0.18, 0.2]])
    a, b = sample_cable_lengths(rng, 123, seed=3), sample_cable_lengths(rng, 123, seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, sample_cable_lengths(rng, 123, seed=4))
    assert np.all(a >= rng[:, 0]) and np.all(a <= rng[:, 1])
    # Low discrepancy: every tenth of each cable's range is hit 12 +- 4 times.
    unit = (a - rng[:, 0]) / (rng[:, 1] - rng[:, 0])
    for k in range(4):
        counts = np.histogram(unit[:, k], bins=10, range=(0, 1))[0]
        assert counts.min() >= 8 and counts.max() <= 16
    test = choose_test_configs(123, 21, seed=3)
    assert len(set(test.tolist())) == 21 and np.all(test < 123)
    np.testing.assert_array_equal(test, choose_test_configs(123, 21, seed=3))


# ---------------------------------------------------------------- simulated datasets (the real robot)
def _rasterise(mesh: trimesh.Trimesh, frame: dict, intr: dict) -> np.ndarray:
    """Silhouette of `mesh` by filling its projected triangles, with the pinhole formula applied here
    to transforms.json's numbers (camera-to-world, OpenGL axes): the pixels whose centre lies in a
    triangle (edge functions, vectorised over triangles, one pass per offset in the bounding boxes)."""
    c2w = np.array(frame["transform_matrix"])
    p = (np.asarray(mesh.vertices) - c2w[:3, 3]) @ c2w[:3, :3]
    z = -p[:, 2]
    assert np.all(z > 0)
    uv = np.stack([intr["cx"] + intr["fl_x"] * p[:, 0] / z, intr["cy"] - intr["fl_y"] * p[:, 1] / z], axis=1)
    tri = uv[np.asarray(mesh.faces)]  # (F, 3, 2)
    lo = np.floor(tri.min(axis=1) - 0.5).astype(int)
    span = np.ceil(tri.max(axis=1) - 0.5).astype(int) - lo + 1
    out = np.zeros((intr["h"], intr["w"]), bool)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]

    def edge(p0, p1, q):
        return (p1[:, 0] - p0[:, 0]) * (q[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (q[:, 0] - p0[:, 0])

    for dx in range(span[:, 0].max()):
        for dy in range(span[:, 1].max()):
            pix = lo + [dx, dy]
            q = pix + 0.5
            e = np.stack([edge(a, b, q), edge(b, c, q), edge(c, a, q)], axis=1)
            inside = (np.all(e >= 0, axis=1) | np.all(e <= 0, axis=1)) & (dx < span[:, 0]) & (dy < span[:, 1])
            ok = (
                inside
                & (pix[:, 0] >= 0)
                & (pix[:, 0] < out.shape[1])
                & (pix[:, 1] >= 0)
                & (pix[:, 1] < out.shape[0])
            )
            out[pix[ok, 1], pix[ok, 0]] = True
    return out


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "tiny"
    simulate_dataset(out, preset="tiny", seed=7, progress=False, workers=1, depth=True)
    return out


def test_simulated_masks_match_projected_ground_truth_mesh(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    tf = json.loads((tiny_dataset / "transforms.json").read_text())
    assert len(ds.frames) == 6 * 8 and len(ds.configs("test")) == 2 and len(ds.configs("train")) == 4
    checked = 0
    for i in (0, 3, 13, 22, 38, 47):
        frame = ds.frames[i]
        mesh = trimesh.load(ds.mesh_path(frame.config), process=False)
        silhouette = _rasterise(mesh, tf["frames"][i], tf)
        mask = ds.load_mask(frame)
        assert mask.sum() > 20
        assert _iou(silhouette, mask) >= 0.98, f"frame {i}: IoU {_iou(silhouette, mask):.3f}"
        checked += 1
    assert checked == 6


def test_simulated_dataset_contents(tiny_dataset):
    ds = load_dataset(tiny_dataset)
    assert ds.robot is not None and ds.robot.get("removed_discs") == 0
    assert (tiny_dataset / "preview.png").is_file()
    lengths = np.stack(list(ds.configs().values()))
    assert np.all(lengths >= ds.cable_length_range[:, 0]) and np.all(lengths <= ds.cable_length_range[:, 1])
    for frame in ds.frames[:8]:
        image, mask = ds.load_image(frame), ds.load_mask(frame)
        np.testing.assert_array_equal(mask_from_colour(image), mask)
        depth = ds.load_depth(frame)
        assert np.all(np.isfinite(depth[mask])) and np.all(np.isinf(depth[~mask]))
        # The robot stays inside the scene box: every mesh vertex is within it.
    for c in ds.configs():
        v = np.asarray(trimesh.load(ds.mesh_path(c), process=False).vertices)
        assert np.all(v >= ds.scene_box[0] - 1e-9) and np.all(v <= ds.scene_box[1] + 1e-9)


def test_simulate_is_deterministic_and_refuses_overwrite(tmp_path):
    kw = dict(preset="tiny", configs=3, views=2, resolution=24, test_configs=1, progress=False, workers=1)
    a = simulate_dataset(tmp_path / "a", seed=5, **kw)
    b = simulate_dataset(tmp_path / "b", seed=5, **kw)
    assert (a / "transforms.json").read_text() == (b / "transforms.json").read_text()
    for name in ("images/c001_v01.png", "masks/c002_v00.png"):
        np.testing.assert_array_equal(np.asarray(Image.open(a / name)), np.asarray(Image.open(b / name)))
    with pytest.raises(FileExistsError):
        simulate_dataset(tmp_path / "a", seed=5, **kw)
    c = simulate_dataset(tmp_path / "a", seed=6, overwrite=True, **kw)
    assert not np.allclose(
        np.stack(list(load_dataset(c).configs().values())), np.stack(list(load_dataset(b).configs().values()))
    )


def test_damaged_dataset_shares_commands_box_and_cameras(tmp_path):
    kw = dict(preset="tiny", configs=2, views=2, resolution=24, test_configs=1, progress=False, workers=1)
    intact = load_dataset(simulate_dataset(tmp_path / "intact", seed=2, **kw))
    damaged = load_dataset(simulate_dataset(tmp_path / "damaged", seed=2, damage=2, **kw))
    assert damaged.robot["removed_discs"] == 2 and damaged.robot["length"] < intact.robot["length"]
    np.testing.assert_allclose(damaged.scene_box, intact.scene_box)
    np.testing.assert_allclose(damaged.cable_length_range, intact.cable_length_range)
    for c, lengths in intact.configs().items():
        np.testing.assert_allclose(damaged.configs()[c], lengths)
        physical = np.array(damaged.config_info(c)["physical_cable_lengths"])
        # The winches pull the same amount: the physical lengths keep the same contraction from rest.
        lost = intact.robot["length"] - damaged.robot["length"]
        assert np.all(lengths - physical > 0.9 * lost) and np.all(lengths - physical < lost + 1e-3)
        reach = [np.asarray(trimesh.load(ds.mesh_path(c)).vertices)[:, 0].max() for ds in (intact, damaged)]
        assert reach[1] < reach[0]
    for fi, fd in zip(intact.frames, damaged.frames):
        np.testing.assert_allclose(fd.camera.c2w, fi.camera.c2w)


def test_per_frame_intrinsics_roundtrip(tmp_path):
    cams = camera_rig(BOX.mean(0), 0.5, n_views=2, width=24, box=BOX)
    odd = Camera(cams[1].c2w, 30.0, 31.0, 10.5, 8.5, 20, 16, k1=0.01)
    mesh = trimesh.creation.icosphere(2, radius=0.05)
    with DatasetWriter(tmp_path / "ds", cable_names=NAMES, cable_length_range=RANGE, scene_box=BOX) as w:
        for v, cam in enumerate([cams[0], odd]):
            r = render_mesh(mesh, cam)
            w.add_frame(camera=cam, cable_lengths=RANGE[:, 0], config=0, split="train", view=v, image=r.rgb)
    ds = load_dataset(tmp_path / "ds")
    assert ds.frames[0].mask_path is None
    back = ds.frames[1].camera
    got = (back.fx, back.fy, back.cx, back.cy, back.width, back.height, back.k1)
    assert got == (30, 31, 10.5, 8.5, 20, 16, 0.01)
    assert ds.load_image(ds.frames[1]).shape == (16, 20, 3)
    with pytest.raises(DatasetError, match="mask_path"):
        ds.load_mask(ds.frames[0])


def test_simulate_command_line(tmp_path, capsys):
    args = ["simulate", "--out", str(tmp_path / "ds"), "--preset", "tiny", "--configs", "2", "--views", "2"]
    args += ["--resolution", "16", "--test-configs", "1", "--workers", "1"]
    main(args)
    assert "2 configurations (1 train, 1 test)" in capsys.readouterr().out
    with pytest.raises(SystemExit) as info:
        main(args)
    assert info.value.code == 1 and "already exists" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(args[:-2] + ["--test-configs", "2", "--overwrite"])
    assert "test_configs" in capsys.readouterr().err


def test_simulate_another_robot_from_its_robot_json(tmp_path):
    """`simulate --robot`: the 3-cable trunk of examples/robots (longer, thicker, 14 necks) gives a
    3-cable dataset whose masks match its own meshes and whose robot.json is that spec."""
    from softnerf.data.simulate import SimulateConfig
    from softnerf.robot import TrunkSpec

    robot = Path(__file__).resolve().parents[1] / "examples" / "robots" / "trunk3.json"
    spec = TrunkSpec.load(robot)
    cfg = SimulateConfig(tmp_path / "t3", preset="tiny", configs=3, views=3, resolution=48, test_configs=1,
                         workers=1, robot=robot)  # fmt: skip
    ds = load_dataset(simulate_dataset(cfg, progress=False))
    assert ds.num_cables == 3 and len(ds.cable_names) == 3
    assert TrunkSpec.from_dict(ds.robot) == spec
    np.testing.assert_allclose(ds.cable_length_range, spec.cable_length_range)
    tf = json.loads((ds.root / "transforms.json").read_text())
    for i in (0, 4, 8):
        frame = ds.frames[i]
        mesh = trimesh.load(ds.mesh_path(frame.config), process=False)
        assert _iou(_rasterise(mesh, tf["frames"][i], tf), ds.load_mask(frame)) >= 0.97
        # the longer trunk reaches past the default one's 0.195 m
    assert max(trimesh.load(ds.mesh_path(c), process=False).bounds[1, 0] for c in ds.configs()) > 0.2
    with pytest.raises(FileNotFoundError, match="nope.json"):
        simulate_dataset(SimulateConfig(tmp_path / "x", preset="tiny", robot=tmp_path / "nope.json"),
                         progress=False)  # fmt: skip
    assert not (tmp_path / "x").exists()
