"""Camera maths against independent oracles: OpenCV (`cv2.projectPoints`, `cv2.undistortPoints`) and
COLMAP (`pycolmap.Camera.img_from_cam` / `cam_from_img`, `pycolmap.Image.project_point`), for every
camera model softnerf reads, and the refusal, by name, of every lens term it cannot model.

Conventions bridged here, by the test's own arithmetic (never by the code under test): our c2w has OpenGL
axes (+X right, +Y up, the camera looking along -Z); OpenCV and COLMAP cameras look along +Z with +Y down,
so their world-to-camera is inverse(c2w @ diag(1, -1, -1, 1)). OpenCV puts the centre of the top-left
pixel at (0, 0), COLMAP and softnerf at (0.5, 0.5).

Tolerances: projection is closed-form in all three, so it must agree to 1e-6 px (it does to ~1e-12).
Undistortion is iterative everywhere: against OpenCV iterated to convergence (COUNT + EPS, 100, 1e-14)
and against COLMAP (its own stopping rule, a 1e-10 normalised step with a numerical Jacobian) we state a
bound of 1e-6 px (seen: ~1e-12 and ~1e-7). OpenCV's default of exactly 5 iterations is no oracle: it is
off by tenths of a pixel at the corners of the strong lens below.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from softnerf.data.cameras import (
    COLMAP_PARAMS,
    NERFSTUDIO_MODELS,
    Camera,
    CameraError,
    colmap_intrinsics,
)
from softnerf.data.real.colmap import read_colmap_model
from softnerf.data.real.nerfstudio import read_nerfstudio_transforms
from softnerf.data.real.poses import SfMError

cv2 = pytest.importorskip("cv2")
pycolmap = pytest.importorskip("pycolmap")

W, H = 640, 480
EXACT_PX = 1e-6  # closed-form projection
ITER_PX = 1e-6  # iterative undistortion, stated bound
CV2_CONVERGED = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])

# A strong barrel lens (a phone's wide camera) and a mild pincushion one, OpenCV's k1, k2, p1, p2, k3.
BARREL = {"k1": -0.28, "k2": 0.09, "p1": 0.0012, "p2": -0.0009, "k3": -0.012}
PINCUSHION = {"k1": 0.11, "k2": 0.02, "p1": -0.0015, "p2": 0.0011, "k3": 0.004}

# transforms.json intrinsics for every nerfstudio camera_model softnerf reads.
NERFSTUDIO_CASES = {
    "SIMPLE_PINHOLE": {"camera_model": "SIMPLE_PINHOLE", "fl_x": 505.0, "cx": 318.7, "cy": 243.2},
    "PINHOLE": {"camera_model": "PINHOLE", "fl_x": 505.0, "fl_y": 497.5, "cx": 318.7, "cy": 243.2},
    "SIMPLE_RADIAL": {"camera_model": "SIMPLE_RADIAL", "fl_x": 505.0, "fl_y": 505.0, "cx": 318.7, "cy": 243.2,
                      "k1": -0.21},
    "RADIAL": {"camera_model": "RADIAL", "fl_x": 505.0, "fl_y": 505.0, "cx": 318.7, "cy": 243.2, "k1": -0.21,
               "k2": 0.05},
    "OPENCV-barrel": {"camera_model": "OPENCV", "fl_x": 505.0, "fl_y": 497.5, "cx": 318.7, "cy": 243.2,
                      **BARREL},
    "OPENCV-pincushion": {"camera_model": "OPENCV", "fl_x": 505.0, "fl_y": 497.5, "cx": 318.7, "cy": 243.2,
                          **PINCUSHION},
    "OPENCV-distortion_params": {"camera_model": "OPENCV", "fl_x": 505.0, "fl_y": 497.5, "cx": 318.7,
                                 "cy": 243.2, "distortion_params": [BARREL["k1"], BARREL["k2"], BARREL["k3"],
                                                                    0.0, BARREL["p1"], BARREL["p2"]]},
}  # fmt: skip

# COLMAP cameras (model, params in COLMAP's order) for every COLMAP model softnerf reads.
COLMAP_CASES = {
    "SIMPLE_PINHOLE": [505.0, 318.7, 243.2],
    "PINHOLE": [505.0, 497.5, 318.7, 243.2],
    "SIMPLE_RADIAL": [505.0, 318.7, 243.2, -0.21],
    "RADIAL": [505.0, 318.7, 243.2, -0.21, 0.05],
    "OPENCV": [505.0, 497.5, 318.7, 243.2, -0.28, 0.09, 0.0012, -0.0009],
    "FULL_OPENCV": [
        505.0,
        497.5,
        318.7,
        243.2,
        *(BARREL[k] for k in ("k1", "k2", "p1", "p2", "k3")),
        0,
        0,
        0,
    ],
}


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def _c2w(rng: np.random.Generator) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = _rotation(rng), rng.normal(size=3)
    return m


def _opencv_extrinsics(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of OpenCV's / COLMAP's world-to-camera (+Z forward, +Y down) for an OpenGL c2w."""
    cam_from_world = np.linalg.inv(c2w @ GL_FROM_CV)
    return cam_from_world[:3, :3], cam_from_world[:3, 3]


def _opencv_intrinsics(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's camera matrix (top-left pixel centre at (0, 0)) and distCoeffs (k1, k2, p1, p2, k3)."""
    k = np.array([[cam.fx, 0.0, cam.cx - 0.5], [0.0, cam.fy, cam.cy - 0.5], [0.0, 0.0, 1.0]])
    return k, np.array([cam.k1, cam.k2, cam.p1, cam.p2, cam.k3])


def _points_in_view(cam: Camera, rng: np.random.Generator, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """(world points, the same in the OpenCV camera frame) whose undistorted projection covers the image."""
    x = (rng.uniform(0.0, W, n) - cam.cx) / cam.fx
    y = (rng.uniform(0.0, H, n) - cam.cy) / cam.fy
    z = rng.uniform(0.1, 5.0, n)
    p_cv = np.stack([x * z, y * z, z], axis=1)
    r, t = _opencv_extrinsics(cam.c2w)
    return (p_cv - t) @ r, p_cv


def _pixels(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """Random (col, row) pixels and the four corner pixels, where undistortion is hardest."""
    corners = [[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]]
    return np.concatenate([np.stack([rng.integers(0, W, n), rng.integers(0, H, n)], axis=1), corners])


def _normalised_from_rays(cam: Camera, dirs: np.ndarray) -> np.ndarray:
    """World ray directions -> OpenCV normalised image coordinates (x / z, y / z in the +Z-forward frame)."""
    r, _ = _opencv_extrinsics(cam.c2w)
    d = dirs @ r.T
    assert np.all(d[:, 2] > 0)
    return d[:, :2] / d[:, 2:]


def _px(cam: Camera, xy_a: np.ndarray, xy_b: np.ndarray) -> float:
    """Largest difference of two sets of normalised coordinates, in pixels."""
    return float(np.max(np.abs(xy_a - xy_b) * [cam.fx, cam.fy]))


def _nerfstudio_camera(name: str, rng: np.random.Generator) -> Camera:
    return Camera.from_dict(
        {**NERFSTUDIO_CASES[name], "w": W, "h": H, "transform_matrix": _c2w(rng).tolist()}
    )


def _colmap_camera(model: str, rng: np.random.Generator) -> Camera:
    return Camera(c2w=_c2w(rng), width=W, height=H, **colmap_intrinsics(model, COLMAP_CASES[model]))


ALL_CASES = [("nerfstudio", name) for name in NERFSTUDIO_CASES] + [("colmap", m) for m in COLMAP_CASES]


def _camera(source: str, name: str, seed: int) -> Camera:
    rng = np.random.default_rng(seed)
    return _nerfstudio_camera(name, rng) if source == "nerfstudio" else _colmap_camera(name, rng)


def test_the_cases_cover_every_model_read() -> None:
    assert {c["camera_model"] for c in NERFSTUDIO_CASES.values()} == set(NERFSTUDIO_MODELS)
    assert set(COLMAP_CASES) == set(COLMAP_PARAMS)


# ---------------------------------------------------------------- OpenCV
@pytest.mark.parametrize(("source", "name"), ALL_CASES)
def test_projection_matches_cv2_project_points(source: str, name: str) -> None:
    cam = _camera(source, name, seed=1)
    rng = np.random.default_rng(2)
    world, p_cv = _points_in_view(cam, rng)
    uv, depth = cam.project(world)
    r, t = _opencv_extrinsics(cam.c2w)
    k, dist = _opencv_intrinsics(cam)
    uv_cv, _ = cv2.projectPoints(world.reshape(-1, 1, 3), cv2.Rodrigues(r)[0], t, k, dist)
    err = np.max(np.abs(uv - (uv_cv.reshape(-1, 2) + 0.5)))
    assert err < EXACT_PX, f"{source} {name}: {err:.3g} px from cv2.projectPoints"
    np.testing.assert_allclose(depth, p_cv[:, 2], rtol=1e-12)


@pytest.mark.parametrize(("source", "name"), ALL_CASES)
def test_rays_match_cv2_undistort_points(source: str, name: str) -> None:
    cam = _camera(source, name, seed=3)
    pixels = _pixels(np.random.default_rng(4))
    origins, dirs = cam.rays(pixels)
    np.testing.assert_allclose(origins, np.broadcast_to(cam.c2w[:3, 3], origins.shape), atol=0)
    k, dist = _opencv_intrinsics(cam)
    src = pixels.astype(np.float64).reshape(-1, 1, 2)  # our pixel centre (u + 0.5) is OpenCV's u
    xy_cv = cv2.undistortPoints(src, k, dist, criteria=CV2_CONVERGED).reshape(-1, 2)
    err = _px(cam, _normalised_from_rays(cam, dirs), xy_cv)
    assert err < ITER_PX, f"{source} {name}: rays {err:.3g} px from cv2.undistortPoints"


def test_cv2_default_undistortion_is_no_oracle_for_a_strong_lens() -> None:
    """Why the tests above ask OpenCV to iterate: its default 5 steps miss by tenths of a pixel."""
    cam = _camera("nerfstudio", "OPENCV-barrel", seed=3)
    pixels = _pixels(np.random.default_rng(4))
    _, dirs = cam.rays(pixels)
    k, dist = _opencv_intrinsics(cam)
    xy_5 = cv2.undistortPoints(pixels.astype(np.float64).reshape(-1, 1, 2), k, dist).reshape(-1, 2)
    assert _px(cam, _normalised_from_rays(cam, dirs), xy_5) > 0.05


@pytest.mark.parametrize(("source", "name"), ALL_CASES)
def test_undistortion_inverts_the_distortion(source: str, name: str) -> None:
    """Our own residual: the undistorted point distorts back onto the pixel centre."""
    cam = _camera(source, name, seed=5)
    pixels = _pixels(np.random.default_rng(6))
    _, dirs = cam.rays(pixels)
    world = cam.c2w[:3, 3] + dirs * np.random.default_rng(7).uniform(0.2, 3.0, (len(dirs), 1))
    uv, _ = cam.project(world)
    assert np.max(np.abs(uv - (pixels + 0.5))) < 1e-9


# ---------------------------------------------------------------- COLMAP
def _pycolmap_camera(model: str, params: list[float], camera_id: int = 1):
    return pycolmap.Camera(model=model, width=W, height=H, params=params, camera_id=camera_id)


def test_colmap_parameter_orders_match_pycolmap() -> None:
    """Our table of COLMAP parameters is COLMAP's own (pycolmap's params_info)."""
    for model, names in COLMAP_PARAMS.items():
        info = _pycolmap_camera(model, [1.0] * len(names)).params_info
        assert [s.strip() for s in info.split(",")] == list(names), model


@pytest.mark.parametrize("model", list(COLMAP_CASES))
def test_colmap_projection_and_unprojection_match_pycolmap(model: str) -> None:
    cam = _colmap_camera(model, np.random.default_rng(8))
    ref = _pycolmap_camera(model, COLMAP_CASES[model])
    world, p_cv = _points_in_view(cam, np.random.default_rng(9))
    uv, _ = cam.project(world)
    err = np.max(np.abs(uv - ref.img_from_cam(p_cv)))
    assert err < EXACT_PX, f"{model}: {err:.3g} px from pycolmap img_from_cam"
    pixels = _pixels(np.random.default_rng(10))
    _, dirs = cam.rays(pixels)
    err = _px(cam, _normalised_from_rays(cam, dirs), ref.cam_from_img(pixels + 0.5))
    assert err < ITER_PX, f"{model}: rays {err:.3g} px from pycolmap cam_from_img"


def _write_model(folder: Path, cameras: dict[str, list[float]], rng: np.random.Generator, text: bool) -> dict:
    """A COLMAP model with one posed image per camera; returns image name -> pycolmap.Image."""
    rec = pycolmap.Reconstruction()
    for i, (model, params) in enumerate(cameras.items(), start=1):
        rec.add_camera_with_trivial_rig(_pycolmap_camera(model, params, camera_id=i))
        r, t = _opencv_extrinsics(_c2w(rng))
        image = pycolmap.Image(name=f"{model.lower()}.png", camera_id=i, image_id=i)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.c_[r, t]))
    folder.mkdir(parents=True)
    if text:
        rec.write_text(str(folder))
    else:
        rec.write_binary(str(folder))
    return {img.name: img for img in rec.images.values()}


@pytest.mark.parametrize("text", [False, True], ids=["bin", "txt"])
def test_read_colmap_model_projects_as_pycolmap(tmp_path: Path, text: bool) -> None:
    """End to end through softnerf.data.real.colmap: cameras and poses read from a model on disk project
    world points where pycolmap's Image.project_point does."""
    rng = np.random.default_rng(11)
    images = _write_model(tmp_path / "sparse" / "0", COLMAP_CASES, rng, text)
    result = read_colmap_model(tmp_path / "sparse")
    assert set(result.cameras) == set(images)
    for name, image in images.items():
        cam = result.cameras[name]
        world, _ = _points_in_view(cam, rng, n=500)
        uv, _ = cam.project(world)
        ref = np.array([image.project_point(p) for p in world])
        err = np.max(np.abs(uv - ref))
        assert err < EXACT_PX, f"{name}: {err:.3g} px from pycolmap Image.project_point"


# ---------------------------------------------------------------- refusals
@pytest.mark.parametrize(
    ("fields", "expect"),
    [
        ({"camera_model": "OPENCV_FISHEYE", "k4": 0.001}, r"^camera_model: 'OPENCV_FISHEYE' \(a fisheye"),
        ({"camera_model": "FISHEYE624"}, r"^camera_model: 'FISHEYE624'"),
        ({"camera_model": "EQUIRECTANGULAR"}, r"^camera_model: 'EQUIRECTANGULAR'"),
        ({"k4": 0.002}, r"^k4: 0.002 is not modelled"),
        ({"k5": -0.01}, r"^k5: -0.01 is not modelled"),
        ({"k6": 0.3}, r"^k6: 0.3 is not modelled"),
        ({"k3": True}, r"^k3: not a number"),
        ({"k3": "0.01"}, r"^k3: not a number"),
        ({"distortion_params": [0.1] * 12}, r"^distortion_params: 12 values"),
        ({"distortion_params": 0.1}, r"^distortion_params: expected a list"),
        ({"distortion_params": [0.1, 0.0, 0.0, 0.02, 0.0, 0.0]}, r"^k4: 0.02 is not modelled"),
        ({"distortion_params": [0.1, 0.0, 0.0, 0.0, 0.0, 0.0], "k1": 0.2}, r"^distortion_params: its k1 .* "
                                                                             r"contradicts k1"),
        ({"distortion_params": [0.1, None, 0, 0, 0, 0]}, r"^distortion_params\[1\] \(k2\): not a number"),
    ],
)  # fmt: skip
def test_transforms_fields_that_cannot_be_modelled_are_refused_by_name(fields: dict, expect: str) -> None:
    base = {"fl_x": 500.0, "cx": 320.0, "cy": 240.0, "w": W, "h": H, "transform_matrix": np.eye(4).tolist()}
    with pytest.raises(CameraError, match=expect):
        Camera.from_dict({**base, **fields})


def test_top_level_fields_are_refused_as_the_top_levels() -> None:
    base = {"fl_x": 500.0, "cx": 320.0, "cy": 240.0, "w": W, "h": H}
    frame = {"transform_matrix": np.eye(4).tolist()}
    with pytest.raises(CameraError, match=r"^k4 \(top level\): 0.01 is not modelled"):
        Camera.from_dict(frame, {**base, "k4": 0.01})
    with pytest.raises(CameraError, match=r"^distortion_params \(top level\): 4 values"):
        Camera.from_dict(frame, {**base, "distortion_params": [0.0] * 4})
    # A frame's own value wins over the top level's, key by key, as for every intrinsic.
    cam = Camera.from_dict({**frame, "k4": 0.0, "k3": 0.02}, {**base, "k4": 0.01, "k3": 0.5})
    assert (cam.k3, cam.has_distortion) == (0.02, True)


def test_zero_terms_and_consistent_distortion_params_are_accepted() -> None:
    base = {"fl_x": 500.0, "cx": 320.0, "cy": 240.0, "w": W, "h": H, "transform_matrix": np.eye(4).tolist()}
    plain = Camera.from_dict({**base, "k4": 0.0, "k5": 0, "k6": 0.0})
    assert not plain.has_distortion
    listed = Camera.from_dict({**base, "distortion_params": [0.1, 0.01, 0.003, 0.0, 0.002, 0.001], "k1": 0.1})
    assert (listed.k1, listed.k2, listed.k3, listed.p1, listed.p2) == (0.1, 0.01, 0.003, 0.002, 0.001)
    # k3 survives the dictionary round trip; a camera without it writes no k3 field.
    assert Camera.from_dict(listed.to_dict()).k3 == 0.003
    assert "k3" not in plain.to_dict()


def test_nerfstudio_transforms_name_the_frame_and_field(tmp_path: Path) -> None:
    frame = {"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist(), "k4": 0.05}
    meta = {
        "camera_model": "OPENCV",
        "fl_x": 500.0,
        "cx": 320.0,
        "cy": 240.0,
        "w": W,
        "h": H,
        "frames": [frame],
    }
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(meta))
    with pytest.raises(SfMError, match=r"transforms.json: frames\[0\]\.k4: 0.05 is not modelled"):
        read_nerfstudio_transforms(path)


def test_nerfstudio_transforms_read_or_refuse_top_level_lens_terms(tmp_path: Path) -> None:
    """Top-level k3 / distortion_params reach every frame's camera; a top-level k4 is refused in one line
    naming the file and the field (not the frame: the value is the top level's)."""
    frame = {"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist()}
    base = {"camera_model": "OPENCV", "fl_x": 500.0, "cx": 320.0, "cy": 240.0, "w": W, "h": H}
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps({**base, "k1": -0.1, "k3": 0.02, "frames": [frame]}))
    cam = read_nerfstudio_transforms(path)[0].cameras["images/a.png"]
    assert (cam.k1, cam.k3) == (-0.1, 0.02)
    path.write_text(
        json.dumps({**base, "distortion_params": [-0.1, 0.0, 0.03, 0.0, 0.0, 0.0], "frames": [frame]})
    )
    assert read_nerfstudio_transforms(path)[0].cameras["images/a.png"].k3 == 0.03
    path.write_text(json.dumps({**base, "k4": 0.05, "frames": [frame]}))
    with pytest.raises(SfMError) as info:
        read_nerfstudio_transforms(path)
    assert str(info.value).startswith(f"{path}: k4: 0.05 is not modelled") and "\n" not in str(info.value)


@pytest.mark.parametrize(
    "model",
    sorted(m for m in pycolmap.CameraModelId.__members__ if m != "INVALID" and m not in COLMAP_PARAMS),
)
def test_every_other_colmap_model_is_refused_by_name(model: str) -> None:
    params = list(pycolmap.Camera.create_from_model_name(1, model, 500.0, W, H).params)
    with pytest.raises(CameraError, match=rf"^model: '{model}' \(.*\) is not modelled"):
        colmap_intrinsics(model, params)


@pytest.mark.parametrize("k", ["k4", "k5", "k6"])
def test_full_opencv_rational_terms_are_refused_by_name(k: str) -> None:
    params = list(COLMAP_CASES["FULL_OPENCV"])
    params[COLMAP_PARAMS["FULL_OPENCV"].index(k)] = 0.01
    with pytest.raises(CameraError, match=rf"^params: FULL_OPENCV's {k} = 0.01 is not modelled"):
        colmap_intrinsics("FULL_OPENCV", params)


def test_colmap_parameter_count_and_values_are_checked() -> None:
    with pytest.raises(CameraError, match=r"^params: COLMAP's OPENCV has 8 parameters \(fx, fy, cx, cy, k1"):
        colmap_intrinsics("OPENCV", [500.0, 500.0, 320.0, 240.0])
    with pytest.raises(CameraError, match=r"^params\[3\]: must be finite"):
        colmap_intrinsics("SIMPLE_RADIAL", [500.0, 320.0, 240.0, float("nan")])


def test_read_colmap_model_refuses_a_fisheye_naming_file_camera_and_model(tmp_path: Path) -> None:
    rng = np.random.default_rng(12)
    cams = {
        "PINHOLE": COLMAP_CASES["PINHOLE"],
        "OPENCV_FISHEYE": [500.0, 500.0, 320.0, 240.0, 0.1, 0.0, 0.0, 0.0],
    }
    _write_model(tmp_path / "m", cams, rng, text=True)
    with pytest.raises(SfMError, match=r"m/cameras\.txt: camera 2 \(image opencv_fisheye\.png\): model: "
                                       r"'OPENCV_FISHEYE'"):  # fmt: skip
        read_colmap_model(tmp_path / "m")
    full = list(COLMAP_CASES["FULL_OPENCV"])
    full[COLMAP_PARAMS["FULL_OPENCV"].index("k5")] = 0.02
    _write_model(tmp_path / "f", {"FULL_OPENCV": full}, rng, text=False)
    with pytest.raises(SfMError, match=r"f/cameras\.bin: camera 1 .*FULL_OPENCV's k5 = 0.02 is not modelled"):
        read_colmap_model(tmp_path / "f")
