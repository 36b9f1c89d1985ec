"""The real-robot importer (softnerf.data.real) and the simulated phone capture (softnerf.data.capture).

Answers come from the capture's truth (the true camera of every video frame, the exact robot masks), from
analytic geometry (pinhole projection, a sphere's silhouette, lens distortion), or from hand-made inputs;
never from the code under test. The end-to-end tests need the `real` extra (pycolmap, OpenCV,
imageio-ffmpeg) and are skipped without it; the CSV, frame-choice and geometry tests need nothing extra.
"""

from __future__ import annotations

import importlib.util
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from softnerf.cli import main
from softnerf.data import Camera, load_dataset, look_at
from softnerf.data.capture import (
    CaptureSettings,
    HandheldPath,
    PhoneCamera,
    load_capture_truth,
    pose_errors,
    simulate_capture,
    umeyama,
)
from softnerf.data.real.colmap import SfMOptions, reference_pairs
from softnerf.data.real.importer import (
    CaptureError,
    ImportOptions,
    _Actuation,
    _check_registered,
    find_sources,
    import_capture,
    read_cables_csv,
)
from softnerf.data.real.normalize import (
    Normalization,
    focus_point,
    point_set_diameter,
    up_direction,
    visual_hull,
)
from softnerf.data.real.poses import (
    PoseResult,
    SfMError,
    c2w_from_cam_from_world,
    cam_from_world_from_c2w,
)
from softnerf.data.real.segment import ColorKey, GrabCut, make_segmenter, sam_prompts
from softnerf.data.real.undistort import undistort
from softnerf.data.real.video import VideoError, choose_frames

HAVE_REAL = all(importlib.util.find_spec(m) is not None for m in ("cv2", "pycolmap", "imageio_ffmpeg"))
needs_real = pytest.mark.skipif(
    not HAVE_REAL, reason="needs the `real` extra (pycolmap, OpenCV, imageio-ffmpeg)"
)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


# ---------------------------------------------------------------- cables.csv and sources
def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_read_cables_csv(tmp_path: Path) -> None:
    p = _write(tmp_path / "cables.csv", "name,a,b,split\nv0,0.19,0.2,train\nv1.mp4,0.18,0.21,test\n")
    table = read_cables_csv(p)
    assert table.names == ["v0", "v1.mp4"]
    assert table.cable_names == ["a", "b"]
    np.testing.assert_allclose(table.lengths, [[0.19, 0.2], [0.18, 0.21]])
    assert table.splits == ["train", "test"]


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("name,a\n", "needs a header"),
        ("v0,0.19,0.2\nv1,0.18,0.21\n", "line 1: must be a header"),
        ("name,a,b\nv0,0.19\n", "line 2: 2 fields, the header has 3"),
        ("name,a,b\nv0,0.19,abc\n", "line 2: b: not a number ('abc')"),
        ("name,a,b\nv0,0.19,0.2\nv0,0.18,0.21\n", "line 3: name: 'v0' appears twice"),
        ("name,a,b\nv0,0.19,-0.2\n", "line 2: b: cable lengths are positive"),
        ("name,a,split\nv0,0.19,dev\n", "line 2: split: expected train, val or test"),
    ],
)
def test_read_cables_csv_errors(tmp_path: Path, text: str, expect: str) -> None:
    p = _write(tmp_path / "cables.csv", text)
    with pytest.raises(CaptureError) as info:
        read_cables_csv(p)
    assert str(p) in str(info.value) and expect in str(info.value)


def test_find_sources_mismatch(tmp_path: Path) -> None:
    videos = tmp_path / "videos"
    (videos / "v2").mkdir(parents=True)
    (videos / "v2" / "0001.png").write_bytes(b"")
    for name in ("v0.mp4", "v1.MOV", "notes.txt"):
        (videos / name).write_bytes(b"")
    ok = read_cables_csv(_write(tmp_path / "ok.csv", "name,a\nv0,0.2\nv1.mov,0.2\nv2,0.2\n"))
    found = find_sources(videos, ok)
    assert {k: p.name for k, p in found.items()} == {"v0": "v0.mp4", "v1.mov": "v1.MOV", "v2": "v2"}
    missing = read_cables_csv(_write(tmp_path / "m.csv", "name,a\nv0,0.2\nv1,0.2\nv2,0.2\nv9,0.2\n"))
    with pytest.raises(CaptureError, match=r"rows without a video or photo folder in .*videos: v9"):
        find_sources(videos, missing)
    extra = read_cables_csv(_write(tmp_path / "e.csv", "name,a\nv0,0.2\nv2,0.2\n"))
    with pytest.raises(CaptureError, match=r"without a row in .*e\.csv: v1\.MOV"):
        find_sources(videos, extra)


def test_too_few_registered_names_the_videos() -> None:
    acts = [_Actuation(i, f"c{i}", Path(f"c{i}.mp4"), np.zeros(1), "train") for i in range(3)]
    for a in acts:
        a.keys = [f"{a.name}/{k:06d}.png" for k in range(10)]
    registered = acts[0].keys + acts[1].keys[:3] + acts[2].keys[:6]
    poses = PoseResult({k: None for k in registered}, info={"reconstructions": [19, 4]})  # type: ignore[misc]
    with pytest.raises(SfMError) as info:
        _check_registered(acts, poses, 0.5, "structure from motion")
    msg = str(info.value)
    assert "c1: 3 of 10" in msg and "c0" not in msg.split("(")[0] and "c2" not in msg.split("(")[0]
    assert "19 of 30 registered" in msg and "[19, 4]" in msg
    _check_registered(acts, poses, 0.3, "structure from motion")  # 3 of 10 is enough at 0.3


# ---------------------------------------------------------------- frames
def test_choose_frames_even_and_sharp() -> None:
    scores = np.ones(40)
    blurred = [3, 4, 5, 14, 21, 22, 36]
    scores[blurred] = 0.1
    chosen = choose_frames(scores, 10, window=0.5)
    assert len(chosen) == len(set(chosen)) == 10
    assert not set(chosen) & set(blurred)
    spacing = 40 / 10
    for i, k in enumerate(chosen):  # each within its own slice's window of +-1 frame
        assert abs(k - math.floor((i + 0.5) * spacing)) <= 1
    assert choose_frames(np.ones(5), 8) == [0, 1, 2, 3, 4]
    assert choose_frames(np.ones(40), 10, window=0.0) == [2, 6, 10, 14, 18, 22, 26, 30, 34, 38]


# ---------------------------------------------------------------- geometry
def test_pose_conversion_matches_pinhole_projection() -> None:
    rng = np.random.default_rng(0)
    c2w = look_at([0.4, -0.3, 0.2], [0.0, 0.05, 0.0])
    cam = Camera(c2w=c2w, fx=300.0, fy=310.0, cx=160.5, cy=90.25, width=320, height=180)
    points = rng.normal(scale=0.05, size=(20, 3))
    cfw = cam_from_world_from_c2w(c2w)
    p_cam = points @ cfw[:, :3].T + cfw[:, 3]  # OpenCV camera frame: +z forward, +y down
    assert np.all(p_cam[:, 2] > 0)
    uv_colmap = np.stack(
        [300.0 * p_cam[:, 0] / p_cam[:, 2] + 160.5, 310.0 * p_cam[:, 1] / p_cam[:, 2] + 90.25], 1
    )
    uv_ours, _ = cam.project(points)
    np.testing.assert_allclose(uv_ours, uv_colmap, atol=1e-9)
    np.testing.assert_allclose(c2w_from_cam_from_world(cfw), c2w, atol=1e-12)


def _ring(center: np.ndarray, n: int, radius: float, pitch_deg: float, up: np.ndarray) -> list[np.ndarray]:
    """Cameras on a circle around `center` (in the plane orthogonal to `up`), looking at it from above."""
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    out = []
    e = math.radians(pitch_deg)
    for k in range(n):
        t = 2 * math.pi * k / n
        eye = center + radius * (math.cos(e) * (math.cos(t) * a + math.sin(t) * b) + math.sin(e) * up)
        out.append(look_at(eye, center, up=up))
    return out


def test_up_direction_and_focus_point() -> None:
    up = np.array([0.3, -0.5, 0.8])
    up /= np.linalg.norm(up)
    center = np.array([1.0, 2.0, -0.5])
    c2ws = _ring(center, 9, 2.0, 35.0, up)
    np.testing.assert_allclose(up_direction(c2ws), up, atol=1e-9)
    np.testing.assert_allclose(focus_point(c2ws), center, atol=1e-9)
    # The mean +Y axis is tilted towards the centre on a partial arc; the +X axes are still level.
    np.testing.assert_allclose(up_direction(c2ws[:3]), up, atol=1e-9)


def _sphere_mask(cam: Camera, center: np.ndarray, r: float) -> np.ndarray:
    o, d = cam.rays()
    oc = o - center
    b = np.einsum("ij,ij->i", oc, d)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - r * r)
    return (disc >= 0).reshape(cam.height, cam.width)


def test_visual_hull_of_a_sphere() -> None:
    center, r = np.array([0.1, -0.2, 0.3]), 0.05
    views = []
    for c2w in _ring(center, 8, 0.5, 20.0, np.array([0.0, 0.0, 1.0])) + _ring(
        center, 4, 0.5, -30.0, np.array([0.0, 0.0, 1.0])
    ):
        cam = Camera(c2w=c2w, fx=200.0, fy=200.0, cx=80.0, cy=60.0, width=160, height=120)
        views.append((cam, _sphere_mask(cam, center, r)))
    pts = visual_hull(views, center + 0.01, 0.1, resolution=48)
    step = 0.2 / 48
    inside = np.linalg.norm(pts - center, axis=1) <= r + step
    assert inside.mean() > 0.95  # the hull hugs the sphere (12 views: a little larger)
    assert point_set_diameter(pts) == pytest.approx(2 * r, rel=0.1)
    lin = np.linspace(-1, 1, 11)
    grid = np.stack(np.meshgrid(lin, lin, lin), -1).reshape(-1, 3) * 0.7 * r + center
    ball = grid[np.linalg.norm(grid - center, axis=1) < 0.7 * r]
    tree_d = np.min(np.linalg.norm(ball[:, None] - pts[None], axis=-1), axis=1)
    assert tree_d.max() < 1.5 * step  # every point well inside the sphere is in the hull


def test_normalization_maps_cameras_rigidly() -> None:
    rot = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))
    norm = Normalization(
        rot, np.array([1.0, 2.0, 3.0]), 2.5, np.array([[-1.0] * 3, [1.0] * 3]), False, np.ones(3)
    )
    c2w = look_at([2.0, 2.0, 4.0], [1.0, 2.0, 3.0])
    new = norm.apply_c2w(c2w)
    np.testing.assert_allclose(new[:3, 3], norm.apply_points(c2w[:3, 3][None])[0])
    np.testing.assert_allclose(new[:3, :3] @ new[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose((norm.matrix() @ np.r_[c2w[:3, 3], 1.0])[:3], new[:3, 3])


def test_reference_pairs() -> None:
    groups = {"a": ["a/0", "a/1", "a/2", "a/3"], "b": ["b/0", "b/1", "b/2"]}
    pairs = reference_pairs(groups, overlap=1)
    assert ("a/0", "a/3") in pairs and ("a/0", "a/1") in pairs  # sequence + loop closure
    assert ("a/2", "b/1") in pairs  # against the first video
    assert ("a/0", "a/2") not in pairs and len(pairs) == len(set(pairs)) == 4 + 3 + 12


# ---------------------------------------------------------------- segmentation and undistortion
@needs_real
def test_color_key_on_a_saturated_background() -> None:
    rng = np.random.default_rng(0)
    h, w = 120, 200
    yy, xx = np.mgrid[:h, :w]
    hue = (np.sin(xx / 9.0) + np.cos(yy / 13.0)) * 0.25 + 0.5
    import cv2

    hsv = np.stack([hue * 179, 150 + 100 * rng.random((h, w)), 90 + 160 * rng.random((h, w))], -1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)
    truth = ((xx - 100) ** 2 / 60.0**2 + (yy - 60) ** 2 / 18.0**2) <= 1.0
    grey = (80 + 120 * (xx / w))[..., None].repeat(3, axis=-1)
    rgb[truth] = grey[truth].astype(np.uint8)
    assert _iou(ColorKey()(rgb), truth) > 0.98
    assert _iou(GrabCut()(rgb), truth) > 0.97
    given = ColorKey(hsv_low=(0, 0, 60), hsv_high=(179, 40, 255))
    assert _iou(given(rgb), truth) > 0.98
    with pytest.raises(ValueError, match="give both"):
        ColorKey(hsv_low=(0, 0, 0))


@needs_real
def test_color_key_when_the_robot_reaches_the_frame_edge() -> None:
    import cv2

    rng = np.random.default_rng(1)
    h, w = 120, 200
    yy, xx = np.mgrid[:h, :w]
    hsv = np.stack(
        [rng.random((h, w)) * 179, 150 + 100 * rng.random((h, w)), 90 + 160 * rng.random((h, w))], -1
    )
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)
    truth = (np.abs(xx - 100) <= 30) & (yy >= 40)  # a grey trunk hanging out of the bottom edge
    rgb[truth] = 120
    key = ColorKey()
    assert key.raw(rgb).sum() < 0.05 * truth.sum()  # its grey is in the border: the plain key fails
    assert key.disagreeing_sides(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)) == [1]
    assert _iou(key(rgb), truth) > 0.98
    # no robot, a floor of another colour along the bottom: the empty mask stands
    floor = rgb.copy()
    floor[100:] = cv2.cvtColor(np.full((20, w, 3), (30, 60, 60), np.uint8), cv2.COLOR_HSV2RGB)
    floor[truth] = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[truth]
    assert not key(floor).any()


@needs_real
def test_sam_is_never_downloaded(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="sam_checkpoint: .*never downloads"):
        make_segmenter("sam")
    with pytest.raises(FileNotFoundError, match="sam_vit_b.pth: SAM checkpoint not found"):
        make_segmenter("sam", tmp_path / "sam_vit_b.pth")
    mask = np.zeros((50, 80), dtype=bool)
    mask[10:20, 30:60] = True
    box, points = sam_prompts(mask, 3)
    assert box[0] <= 30 and box[1] <= 10 and box[2] >= 59 and box[3] >= 19
    assert points is not None and all(mask[int(y), int(x)] for x, y in points)


@needs_real
def test_undistort_onto_the_pinhole_camera() -> None:
    c2w = np.eye(4)
    cam = Camera(c2w=c2w, fx=150.0, fy=150.0, cx=100.0, cy=75.0, width=200, height=150, k1=-0.15, k2=0.02)
    # The distorted image of a pattern that is smooth in ideal (pinhole) normalised coordinates.
    pattern = lambda x, y: 127.5 + 120.0 * np.sin(9.0 * x) * np.cos(7.0 * y)
    _, d = cam.rays()  # unit directions through the distorted pixels (the lens model inverted)
    d_cam = d @ c2w[:3, :3]
    x, y = d_cam[:, 0] / -d_cam[:, 2], -d_cam[:, 1] / -d_cam[:, 2]
    img = np.clip(pattern(x, y), 0, 255).reshape(150, 200)
    rgb = np.repeat(img[..., None], 3, axis=-1).astype(np.uint8)
    out, _, pinhole = undistort(rgb, None, cam)
    assert not pinhole.has_distortion and (pinhole.fx, pinhole.cx) == (150.0, 100.0)
    u, v = np.meshgrid(np.arange(200) + 0.5, np.arange(150) + 0.5)
    expected = pattern((u - 100.0) / 150.0, (v - 75.0) / 150.0)
    core = (slice(20, 130), slice(25, 175))
    after = np.abs(out[..., 0].astype(float) - expected)[core].max()
    before = np.abs(rgb[..., 0].astype(float) - expected)[core].max()
    assert after < 3.0 and before > 15.0  # the distortion was visible, and is gone


@needs_real
def test_undistort_moves_each_point_to_its_pinhole_projection_with_k3() -> None:
    """With k3 (OpenCV's r^6 term) as strong as the others: a scene of small Gaussian spots around world
    points, imaged by the distorted camera through `Camera.rays` (spots that peak at `Camera.project`),
    lies after `undistort` where the pinhole camera projects those points. Spot centroids are read to
    ~0.02 px (bilinear resampling of spots the barrel lens squeezes); leaving k3 out moves them ~1.9 px."""
    w, h, sigma, r = 320, 240, 2.5, 9  # image, spot radius (pinhole px), centroid window half-width
    c2w = look_at([0.3, -2.0, 0.8], [0.0, 0.0, 0.0])
    cam = Camera(c2w=c2w, fx=260.0, fy=255.0, cx=161.3, cy=118.9, width=w, height=h,
                 k1=-0.24, k2=0.07, p1=0.0011, p2=-0.0008, k3=-0.06)  # fmt: skip
    pinhole = Camera(c2w=c2w, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=w, height=h)
    no_k3 = Camera(c2w=c2w, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=w, height=h,
                   k1=cam.k1, k2=cam.k2, p1=cam.p1, p2=cam.p2)  # fmt: skip
    # World points on the pinhole camera's rays through a grid reaching the image corners.
    grid = np.stack(np.meshgrid(np.linspace(10.0, w - 10.0, 9), np.linspace(10.0, h - 10.0, 7)), -1)
    grid = grid.reshape(-1, 2)
    origins, dirs = pinhole.rays(grid - 0.5)  # (col, row) pixel indices: pixel centres at +0.5
    world = origins + dirs * np.linspace(1.0, 3.0, len(grid))[:, None]
    uv_pinhole, _ = pinhole.project(world)
    np.testing.assert_allclose(uv_pinhole, grid, atol=1e-9)
    uv_distorted, _ = cam.project(world)
    assert np.all((uv_distorted > r) & (uv_distorted < [w - r, h - r]))
    assert np.max(np.abs(no_k3.project(world)[0] - uv_distorted)) > 1.0  # k3 matters here
    # The distorted image: each pixel sees the scene where its ray meets the pinhole image plane.
    o, d = cam.rays()
    seen, _ = pinhole.project(o + d)
    img = np.zeros(w * h)
    for q in uv_pinhole:
        img += np.exp(-np.sum((seen - q) ** 2, axis=1) / (2.0 * sigma**2))
    rgb = np.repeat(img.reshape(h, w, 1), 3, axis=-1).astype(np.float32)
    out, _, got = undistort(rgb, None, cam)
    assert not got.has_distortion and (got.fx, got.fy, got.cx, got.cy) == (260.0, 255.0, 161.3, 118.9)

    def centroid(image: np.ndarray, at: np.ndarray) -> np.ndarray:
        c0, r0 = np.floor(at - r).astype(int)
        win = image[r0 : r0 + 2 * r + 1, c0 : c0 + 2 * r + 1].astype(np.float64)
        rows, cols = np.mgrid[r0 : r0 + 2 * r + 1, c0 : c0 + 2 * r + 1] + 0.5
        return np.array([(cols * win).sum(), (rows * win).sum()]) / win.sum()

    before = max(np.abs(centroid(rgb[..., 0], u) - u).max() for u in uv_distorted)
    assert before < 0.1, f"distorted spots {before:.3f} px from Camera.project"  # warped by the lens: ~0.04
    after = max(np.abs(centroid(out[..., 0], q) - q).max() for q in uv_pinhole)
    assert after < 0.05, f"undistorted spots {after:.3f} px from the pinhole projection"


# ---------------------------------------------------------------- the simulated capture, end to end
ACTUATIONS, VIDEO_FRAMES, KEPT = 3, 30, 10


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not HAVE_REAL:
        pytest.skip("needs the `real` extra")
    settings = CaptureSettings(
        actuations=ACTUATIONS,
        path=HandheldPath(frames=VIDEO_FRAMES),
        phone=PhoneCamera(width=480, height=270),
    )
    return simulate_capture(tmp_path_factory.mktemp("capture") / "cap", settings)


def _options(**kw):
    return ImportOptions(frames=KEPT, sfm=SfMOptions(threads=1, first_octave=0), **kw)


@pytest.fixture(scope="module")
def imported(capture: Path) -> Path:
    out = capture.parent / "dataset"
    return import_capture(
        out, capture / "cables.csv", capture / "videos", _options(test_configs=("c002",)), log=None
    )


def test_capture_layout(capture: Path) -> None:
    truth = load_capture_truth(capture)
    assert sorted(p.name for p in (capture / "videos").iterdir()) == ["c000.mp4", "c001.mp4", "c002.mp4"]
    table = read_cables_csv(capture / "cables.csv")
    assert table.names == truth.names
    for name, row in zip(table.names, table.lengths):
        np.testing.assert_allclose(row, truth.data["videos"][name]["cable_lengths"], atol=1e-6)
    c2w = np.array(truth.data["videos"]["c000"]["c2w"])
    steps = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 3 * np.median(steps)  # a smooth hand-held path, not scattered views
    assert len(truth.blurred("c000")) == round(0.15 * VIDEO_FRAMES)


def test_import_registers_every_frame_with_accurate_poses(capture: Path, imported: Path) -> None:
    ds = load_dataset(imported)
    truth = load_capture_truth(capture)
    assert len(ds.frames) == ACTUATIONS * KEPT
    for c in ds.configs():
        assert ds.config_info(c)["unregistered"] == []
    err = pose_errors(ds, truth)
    assert err.rotation_deg.max() < 1.0, err.rotation_deg
    assert err.position.max() < 0.01 * err.scene_size, err.position / err.scene_size


def test_import_masks_match_the_truth(capture: Path, imported: Path) -> None:
    ds = load_dataset(imported)
    truth = load_capture_truth(capture)
    ious, blurred = [], 0
    for c in ds.configs():
        info = ds.config_info(c)
        for frame, index in zip(ds.frames_of(c), info["frames"]):
            ious.append(_iou(ds.load_mask(frame), truth.mask(info["name"], index)))
            blurred += index in truth.blurred(info["name"])
    assert blurred == 0  # the sharpness score skipped every motion-blurred frame
    assert np.mean(ious) >= 0.95 and np.min(ious) >= 0.9, np.round(ious, 3)


def test_import_dataset_format_and_world_frame(capture: Path, imported: Path) -> None:
    ds = load_dataset(imported)
    meta = json.loads((imported / "transforms.json").read_text())
    for key in ("cable_names", "cable_length_range", "scene_box", "fl_x", "w", "h"):
        assert key in meta
    assert not (imported / "meshes").exists() and (imported / "masks_preview.png").is_file()
    assert {f.split for f in ds.frames_of(2)} == {"test"} and {f.split for f in ds.frames_of(0)} == {"train"}
    truth = load_capture_truth(capture)
    table = read_cables_csv(capture / "cables.csv")
    np.testing.assert_allclose(ds.cable_length_range[:, 0], table.lengths.min(axis=0))
    np.testing.assert_allclose(ds.frames_of(1)[0].cable_lengths, table.lengths[1])
    assert np.all(np.abs(ds.scene_box) <= 1.0 + 1e-9) and np.isclose(np.abs(ds.scene_box).max(), 1.0)
    # The true robot, mapped into the dataset frame, lies inside the scene box; +Z is up.
    est = np.array([f.camera.c2w[:3, 3] for f in ds.frames])
    tru = np.array([truth.camera(n, i).c2w[:3, 3] for n, i in pose_errors(ds, truth).frames])
    s, rot, t = umeyama(est, tru)
    assert np.degrees(np.arccos(np.clip(rot[:, 2] @ [0.0, 0.0, 1.0], -1, 1))) < 3.0
    for name in truth.names:
        verts = np.asarray(trimesh.load(truth.mesh_path(name)).vertices)
        in_ds = (verts - t) @ rot / s
        assert np.all(in_ds >= ds.scene_box[0]) and np.all(in_ds <= ds.scene_box[1])


def test_import_maps_back_to_the_truth_through_applied_transform(capture: Path, imported: Path) -> None:
    """The import's COLMAP model and applied_transform reproduce the dataset's cameras, and the map from
    the dataset into the true frame (`softnerf.eval.truth_frame`) carries the true meshes into the scene
    box and the dataset's cameras onto the true ones."""
    from softnerf.eval.truth_frame import applied_transform, sfm_cameras, truth_alignment

    ds = load_dataset(imported)
    truth = load_capture_truth(capture)
    a, sfm = applied_transform(ds), sfm_cameras(ds)
    assert sfm is not None and len(sfm) == len(ds.frames)
    for frame in ds.frames:
        np.testing.assert_allclose(
            (a @ sfm[frame.image_path.stem])[:3, 3], frame.camera.c2w[:3, 3], atol=1e-9
        )
    al = truth_alignment(ds, truth)
    assert al.cameras == "colmap"
    err = pose_errors(ds, truth)
    np.testing.assert_allclose(al.camera_error_m, err.position, atol=1e-9)  # the same alignment
    assert al.scale == pytest.approx(err.scale, rel=1e-9)  # true metres per dataset unit
    back = np.linalg.inv(al.matrix)
    for name in truth.names:
        verts = np.asarray(trimesh.load(truth.mesh_path(name)).vertices)
        in_ds = verts @ back[:3, :3].T + back[:3, 3]
        assert np.all(in_ds >= ds.scene_box[0]) and np.all(in_ds <= ds.scene_box[1])


def _photo_folders(ds, root: Path) -> Path:
    """The dataset's images as photo folders <name>/<video frame:06d>.png (the COLMAP model's names)."""
    for c in ds.configs():
        info = ds.config_info(c)
        (root / info["name"]).mkdir(parents=True)
        for frame, index in zip(ds.frames_of(c), info["frames"]):
            shutil.copy(frame.image_path, root / info["name"] / f"{index:06d}.png")
    return root


def _errors_by_file(ds, truth) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation errors (deg), position errors (m) and scale (m per dataset unit) after a similarity
    alignment, for a dataset made from photo folders named by video frame."""

    est, true = [], []
    for c in ds.configs():
        info = ds.config_info(c)
        for frame, file in zip(ds.frames_of(c), info["files"]):
            est.append(frame.camera.c2w)
            true.append(truth.camera(info["name"], int(Path(file).stem)).c2w)
    est, true = np.array(est), np.array(true)
    s, rot, t = umeyama(est[:, :3, 3], true[:, :3, 3])
    pos = np.linalg.norm(s * est[:, :3, 3] @ rot.T + t - true[:, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", true[:, :3, :3], rot @ est[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))
    return ang, pos, s


def test_reimport_photos_with_colmap_model_and_metric_scale(
    capture: Path, imported: Path, tmp_path: Path
) -> None:
    truth = load_capture_truth(capture)
    first = load_dataset(imported)
    photos = _photo_folders(first, tmp_path / "photos")
    verts = np.asarray(trimesh.load(truth.mesh_path("c001")).vertices)
    length = point_set_diameter(verts)  # the robot's largest dimension, metres
    opts = _options(colmap_model=imported / "colmap", scale=length, scale_config="c001")
    out = import_capture(tmp_path / "metric", capture / "cables.csv", photos, opts, log=None)
    ds = load_dataset(out)
    assert ds.meta["import"]["normalization"]["metric"] is True
    assert len(ds.frames) == ACTUATIONS * KEPT
    ang, pos, scale = _errors_by_file(ds, truth)
    assert scale == pytest.approx(1.0, rel=0.05)  # dataset units are metres
    assert ang.max() < 1.0
    # The same poses as the SfM import, only scaled: relative camera distances agree.
    a = np.array([f.camera.c2w[:3, 3] for f in ds.frames])
    b = np.array([f.camera.c2w[:3, 3] for f in first.frames])
    da, db = np.linalg.norm(a - a[0], axis=1), np.linalg.norm(b - b[0], axis=1)
    np.testing.assert_allclose(da / da.max(), db / db.max(), atol=1e-6)


def test_import_nerfstudio_transforms(capture: Path, imported: Path, tmp_path: Path) -> None:
    truth = load_capture_truth(capture)
    first = load_dataset(imported)
    root = tmp_path / "ns"
    frames = []
    for c in first.configs():
        info = first.config_info(c)
        (root / "images" / info["name"]).mkdir(parents=True)
        for frame, index in zip(first.frames_of(c), info["frames"]):
            rel = f"images/{info['name']}/{index:06d}.png"
            shutil.copy(frame.image_path, root / rel)
            frames.append(
                {"file_path": rel, "transform_matrix": truth.camera(info["name"], index).c2w.tolist()}
            )
    intr = truth.data["intrinsics"]
    ns = {"camera_model": "OPENCV", "fl_x": intr["fx"], "fl_y": intr["fy"], "cx": intr["cx"],
          "cy": intr["cy"], "w": intr["width"], "h": intr["height"], "frames": frames}  # fmt: skip
    (root / "transforms.json").write_text(json.dumps(ns))
    out = import_capture(
        tmp_path / "from_ns",
        capture / "cables.csv",
        None,
        _options(transforms=root / "transforms.json"),
        log=None,
    )
    ang, pos, scale = _errors_by_file(load_dataset(out), truth)
    assert len(ang) == ACTUATIONS * KEPT
    assert ang.max() < 1e-5 and pos.max() < 1e-9  # the given poses, up to the normalisation


# ---------------------------------------------------------------- bad input
def _no_leftovers(parent: Path, name: str) -> None:
    assert not (parent / name).exists()
    assert not [p for p in parent.iterdir() if p.name.startswith(f".{name}.")]


@needs_real
def test_unreadable_video(tmp_path: Path) -> None:
    videos = tmp_path / "videos"
    videos.mkdir()
    (videos / "c000.mp4").write_bytes(b"this is not a video" * 100)
    cables = _write(tmp_path / "cables.csv", "name,a\nc000,0.2\n")
    with pytest.raises(VideoError, match=r"c000\.mp4: (cannot open|no frame could be decoded)"):
        import_capture(tmp_path / "out", cables, videos, _options(), log=None)
    _no_leftovers(tmp_path, "out")


@needs_real
def test_cli_reports_bad_csv(capture: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cables = _write(tmp_path / "cables.csv", "name,cable0,cable1,cable2,cable3\nc000,0.2,0.2,0.2,0.2\n")
    with pytest.raises(SystemExit) as info:
        main(["import-video", "--videos", str(capture / "videos"), "--cables", str(cables), "--out",
              str(tmp_path / "out")])  # fmt: skip
    assert info.value.code == 1
    err = capsys.readouterr().err
    assert "without a row in" in err and "c001.mp4" in err and "c002.mp4" in err
    _no_leftovers(tmp_path, "out")
