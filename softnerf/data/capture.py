"""A simulated "realistic capture" of the real-robot experiment (Sec. III-E): one hand-held phone video per
actuation, a `cables.csv`, and the true poses and masks kept aside for checking the importer.

The scene: the simulated trunk (a grey, unsaturated surface) in a room whose walls and floor carry a
saturated, multi-scale procedural texture, so that structure-from-motion finds features and colour keying
can tell the robot from the background. The room is static across actuations; only the robot moves.

The camera: a hand-held loop around the robot, not a perfect rig: the azimuth sweeps most of a circle,
height and distance wander smoothly, the aim and the roll wobble, and a share of the frames is motion
blurred (as when the hand jerks), which the importer's sharpness score has to skip.

Layout written by `simulate_capture`::

    videos/c000.mp4 ...        one video per actuation (or photos/c000/000000.png ... with photos=True)
    cables.csv                 name,cable0,...: the cable lengths (metres) of each video
    truth/capture.json         per video: intrinsics, camera-to-world (OpenGL) of every frame, blurred
                               frames; the scene box; the settings
    truth/masks/c000/000000.png  the exact robot mask of every frame (255 = robot)
    truth/meshes/c000.ply      the robot's surface per actuation (metres)
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image
from tqdm import tqdm

from softnerf.data.cameras import Camera, look_at
from softnerf.data.dataset import Dataset, check_target, encode_mask, move_into_place, read_json, write_png
from softnerf.data.optional import optional_import
from softnerf.data.raycast import RayCaster, Surface, robot_surface, value_noise
from softnerf.data.simulate import sample_cable_lengths
from softnerf.robot import TrunkSpec, simulate_shapes, workspace_box
from softnerf.utils import json_ready


@dataclass(frozen=True)
class HandheldPath:
    """A hand-held loop around the robot.

    Attributes:
        frames: video frames per actuation.
        sweep_deg: azimuth covered by one video (a full loop is 360).
        elevation_deg: (low, high) camera elevation above the robot's centre, degrees.
        fill: the robot's bounding sphere covers this share of the image height (sets the distance).
        distance_wander: relative amplitude of the smooth change of distance along the loop.
        aim_wander: amplitude of the aim point's wobble, as a share of the robot's size.
        roll_deg: amplitude of the smooth roll of the phone.
        shake_deg: standard deviation of the per-frame angular shake.
        blur_fraction: share of the frames that get motion blur.
        blur_px: length of the motion blur, pixels at 1024 px image width.
    """

    frames: int = 48
    sweep_deg: float = 345.0
    elevation_deg: tuple[float, float] = (8.0, 38.0)
    fill: float = 0.9
    distance_wander: float = 0.1
    aim_wander: float = 0.06
    roll_deg: float = 3.0
    shake_deg: float = 0.25
    blur_fraction: float = 0.15
    blur_px: float = 14.0


@dataclass(frozen=True)
class PhoneCamera:
    """The phone's video camera.

    Attributes:
        width, height: frame size in pixels (even numbers, as H.264 in 4:2:0 needs).
        hfov_deg: horizontal field of view.
        k1: radial distortion (OpenCV model), 0 = ideal pinhole.
        fps: frame rate of the video.
        crf: H.264 constant rate factor (lower = better; phones record at about 18-23).
    """

    width: int = 1024
    height: int = 576
    hfov_deg: float = 64.0
    k1: float = 0.0
    fps: float = 30.0
    crf: int = 18

    def intrinsics(self) -> dict[str, float]:
        fx = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2.0)
        return {"fx": fx, "fy": fx, "cx": self.width / 2.0, "cy": self.height / 2.0, "k1": self.k1}

    def camera(self, c2w: np.ndarray) -> Camera:
        return Camera(c2w=c2w, width=self.width, height=self.height, **self.intrinsics())


@dataclass(frozen=True)
class CaptureSettings:
    """Sizes and scene of a simulated capture.

    Attributes:
        actuations: number of videos (cable settings).
        path: the hand-held camera path.
        phone: the camera.
        floor_gap: distance (m) from the lowest point of the workspace to the floor.
        room_half_size: half the room's side (m).
        texture_cell: the checker's cell (m); the texture is baked at 1/32 of it.
        seed: seeds the cable lengths, the paths, the blur and the texture.
        photos: write a folder of PNG frames per actuation instead of an mp4.
    """

    actuations: int = 3
    path: HandheldPath = field(default_factory=HandheldPath)
    phone: PhoneCamera = field(default_factory=PhoneCamera)
    floor_gap: float = 0.04
    room_half_size: float = 0.8
    texture_cell: float = 0.12
    seed: int = 0
    photos: bool = False


# ---------------------------------------------------------------- scene
def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV (all in [0, 1]) -> RGB in [0, 1]."""
    h6 = (h % 1.0) * 6.0
    i = np.floor(h6).astype(np.int64) % 6
    f = h6 - np.floor(h6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    choices = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    rgb = np.zeros((len(h), 3))
    for k, (r, g, b) in enumerate(choices):
        sel = i == k
        rgb[sel] = np.stack([r[sel], g[sel], b[sel]], axis=1)
    return rgb


def saturated_texture(cell: float, seed: int = 0):
    """A procedural albedo with strong texture at several scales but never unsaturated colours, so that a
    grey robot stands out by saturation alone: hue from coarse noise, brightness from a checker, sharp-edged
    spots and four octaves of noise (down to cell / 16), saturation kept in [0.6, 1]."""

    def albedo(points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        hue = 1.6 * value_noise(p, 2.0 * cell, seed + 3)
        checker = (np.floor(p / cell + 0.25).astype(np.int64).sum(axis=1) % 2).astype(np.float64)
        detail = sum(value_noise(p, cell / 2**o, seed + o) for o in range(1, 5)) / 4.0
        spots = sum((value_noise(p, cell / k, seed + 5 + k) > 0.64).astype(np.float64) for k in (3, 8))
        sat = 0.6 + 0.4 * value_noise(p, cell / 3.0, seed + 11)
        val = 0.45 + 0.55 * np.clip(0.25 * checker + 1.6 * (detail - 0.5) + 0.55 - 0.3 * spots, 0.0, 1.0)
        return _hsv_to_rgb(hue, sat, val)

    return albedo


class BakedBoxTexture:
    """An albedo on the faces of an axis-aligned box, baked into one image per face (texel size `texel`
    metres) and looked up bilinearly: the procedural texture's cost is paid once, not once per frame."""

    def __init__(self, box: np.ndarray, texel: float, albedo: Any):
        self.box = np.asarray(box, dtype=np.float64)
        self.texel = float(texel)
        self.faces: list[tuple[int, int, np.ndarray]] = []  # (axis, side, image (nu, nv, 3))
        for axis in range(3):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            nu, nv = np.ceil((self.box[1, [u_ax, v_ax]] - self.box[0, [u_ax, v_ax]]) / texel).astype(int) + 1
            for side in (0, 1):
                uu, vv = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
                pts = np.empty((nu * nv, 3))
                pts[:, axis] = self.box[side, axis]
                pts[:, u_ax] = self.box[0, u_ax] + uu.ravel() * texel
                pts[:, v_ax] = self.box[0, v_ax] + vv.ravel() * texel
                self.faces.append((axis, side, albedo(pts).reshape(nu, nv, 3).astype(np.float32)))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        dist = np.abs(p[:, :, None] - self.box.T[None, :, :])  # (N, 3 axes, 2 sides)
        face = np.argmin(dist.reshape(len(p), 6), axis=1)  # index axis * 2 + side
        out = np.zeros((len(p), 3))
        for axis, side, image in self.faces:
            sel = np.nonzero(face == axis * 2 + side)[0]
            if len(sel) == 0:
                continue
            u_ax, v_ax = [a for a in range(3) if a != axis]
            fu = np.clip((p[sel, u_ax] - self.box[0, u_ax]) / self.texel, 0, image.shape[0] - 1.001)
            fv = np.clip((p[sel, v_ax] - self.box[0, v_ax]) / self.texel, 0, image.shape[1] - 1.001)
            iu, iv = fu.astype(np.int64), fv.astype(np.int64)
            wu, wv = (fu - iu)[:, None], (fv - iv)[:, None]
            out[sel] = (
                (1 - wu) * (1 - wv) * image[iu, iv] + wu * (1 - wv) * image[iu + 1, iv]
                + (1 - wu) * wv * image[iu, iv + 1] + wu * wv * image[iu + 1, iv + 1]
            )  # fmt: skip
        return out


def capture_room(robot_box: np.ndarray, settings: CaptureSettings) -> Surface:
    """The static room: an inward-facing box whose floor is `floor_gap` below the workspace, with a baked
    saturated texture (texels fine enough for the phone's resolution at the robot's distance)."""
    box = np.asarray(robot_box, dtype=np.float64)
    half = settings.room_half_size
    center = box.mean(axis=0)
    floor = box[0, 2] - settings.floor_gap
    room = trimesh.creation.box(extents=[2.0 * half] * 3)
    room.invert()
    room.apply_translation([center[0], center[1], floor + half])
    bounds = np.asarray(room.bounds, dtype=np.float64)
    texel = settings.texture_cell / 32.0
    texture = BakedBoxTexture(bounds, texel, saturated_texture(settings.texture_cell, settings.seed))
    return Surface(mesh=room, albedo=texture, smooth=False)


# ---------------------------------------------------------------- camera path
def _smooth_noise(rng: np.random.Generator, t: np.ndarray, waves: int = 3) -> np.ndarray:
    """A smooth random signal of t in [0, 1] with values roughly in [-1, 1] (a few random sines)."""
    out = np.zeros_like(t)
    for k in range(1, waves + 1):
        out += rng.normal() * np.sin(2 * np.pi * (k * t + rng.random())) / k
    return out / 1.3


def handheld_path(
    center: np.ndarray, radius: float, phone: PhoneCamera, path: HandheldPath, rng: np.random.Generator
) -> list[np.ndarray]:
    """Camera-to-world matrices (OpenGL) of one hand-held loop around a sphere (center, radius)."""
    n = path.frames
    t = np.arange(n) / max(n - 1, 1)
    vfov = 2.0 * math.atan(math.tan(math.radians(phone.hfov_deg) / 2.0) * phone.height / phone.width)
    base_distance = radius / (path.fill * math.tan(vfov / 2.0))
    start = rng.uniform(0.0, 360.0)
    direction = rng.choice([-1.0, 1.0])
    azimuth = np.radians(start + direction * path.sweep_deg * t)
    lo, hi = path.elevation_deg
    elevation = np.radians(0.5 * (lo + hi) + 0.5 * (hi - lo) * np.clip(_smooth_noise(rng, t, 2), -1, 1))
    distance = base_distance * (1.0 + path.distance_wander * _smooth_noise(rng, t))
    aim = center + path.aim_wander * radius * np.stack([_smooth_noise(rng, t) for _ in range(3)], axis=1)
    roll = np.radians(path.roll_deg * _smooth_noise(rng, t))
    poses = []
    for k in range(n):
        e, a = elevation[k], azimuth[k]
        eye = center + distance[k] * np.array(
            [math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]
        )
        c2w = look_at(eye, aim[k])
        shake = np.radians(path.shake_deg) * rng.normal(size=3)
        rot = _rotation(np.array([0.0, 0.0, 1.0]), roll[k] + shake[2])  # about the camera's viewing axis
        rot = (
            _rotation(np.array([1.0, 0.0, 0.0]), shake[0])
            @ _rotation(np.array([0.0, 1.0, 0.0]), shake[1])
            @ rot
        )
        c2w[:3, :3] = c2w[:3, :3] @ rot
        poses.append(c2w)
    return poses


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by `angle` (rad) about a unit `axis`."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def motion_blur(rgb: np.ndarray, length: float, angle: float) -> np.ndarray:
    """Average of the image shifted along a line of `length` pixels at `angle` (rad): a linear motion blur."""
    steps = max(2, int(round(length)))
    acc = np.zeros(rgb.shape, dtype=np.float64)
    for s in np.linspace(-length / 2.0, length / 2.0, steps):
        dx, dy = int(round(s * math.cos(angle))), int(round(s * math.sin(angle)))
        acc += np.roll(rgb, (dy, dx), axis=(0, 1))
    return np.clip(np.rint(acc / steps), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- writing
def write_video(path: Path, frames: list[np.ndarray], fps: float, crf: int) -> None:
    """Encode RGB frames as H.264 mp4 (yuv420p, as phones record) with imageio-ffmpeg."""
    imageio_ffmpeg = optional_import(
        "imageio_ffmpeg", "writing videos", install="pip install 'softnerf[real]' (or pass photos=True)"
    )
    h, w = frames[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(
        str(path), (w, h), fps=fps, quality=None, macro_block_size=2, pix_fmt_out="yuv420p",
        output_params=["-crf", str(int(crf)), "-preset", "medium"], ffmpeg_log_level="error",
    )  # fmt: skip
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


def write_cables_csv(path: Path, names: list[str], cable_names: list[str], lengths: np.ndarray) -> None:
    buf = io.StringIO()
    out = csv.writer(buf, lineterminator="\n")
    out.writerow(["name", *cable_names])
    for name, row in zip(names, lengths):
        out.writerow([name, *(f"{v:.6f}" for v in row)])
    path.write_text(buf.getvalue())


def _check_settings(settings: CaptureSettings) -> None:
    p = settings.phone
    if settings.actuations < 1:
        raise ValueError(f"actuations: must be >= 1, got {settings.actuations}")
    if settings.path.frames < 2:
        raise ValueError(f"frames: a video needs >= 2 frames, got {settings.path.frames}")
    if p.width % 2 or p.height % 2 or p.width < 16 or p.height < 16:
        raise ValueError(f"width, height: must be even and >= 16 (H.264 4:2:0), got {p.width}x{p.height}")
    if not 0.0 <= settings.path.blur_fraction < 1.0:
        raise ValueError(f"blur_fraction: must be in [0, 1), got {settings.path.blur_fraction}")


def simulate_capture(
    out: str | os.PathLike[str],
    settings: CaptureSettings = CaptureSettings(),
    cable_lengths: np.ndarray | None = None,
    spec: TrunkSpec | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Simulate a hand-held capture of the trunk: videos (or photo folders), cables.csv and the truth.

    Args:
        out: the folder to create (written to a temporary folder beside it, then renamed).
        settings: sizes, camera path, phone, scene.
        cable_lengths: (A, C) cable lengths per actuation; None draws `settings.actuations` sets
            quasi-randomly over the spec's cable-length range.
        spec: the robot (default `TrunkSpec()`).
        overwrite: replace an existing capture folder at `out`.
        progress: show a progress bar.

    Returns:
        the folder.
    """
    _check_settings(settings)
    out = Path(out)
    check_target(out, overwrite, marker="truth/capture.json", kind="capture folder")
    spec = TrunkSpec() if spec is None else spec
    length_range = np.asarray(spec.cable_length_range, dtype=np.float64)
    if cable_lengths is None:
        lengths = sample_cable_lengths(length_range, settings.actuations, settings.seed)
    else:
        lengths = np.asarray(cable_lengths, dtype=np.float64)
        if lengths.ndim != 2 or lengths.shape[1] != spec.n_cables:
            raise ValueError(f"cable_lengths: expected shape (A, {spec.n_cables}), got {lengths.shape}")
    names = [f"c{a:03d}" for a in range(len(lengths))]
    box = np.asarray(workspace_box(spec), dtype=np.float64)
    shapes = simulate_shapes(spec, lengths)
    room = capture_room(box, settings)
    rng = np.random.default_rng([settings.seed, 7])

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    os.chmod(tmp, 0o755)
    try:
        for sub in ("truth/masks", "truth/meshes", "photos" if settings.photos else "videos"):
            (tmp / sub).mkdir(parents=True)
        videos: dict[str, Any] = {}
        bar = tqdm(
            total=len(shapes) * settings.path.frames, desc="capture", unit="frame", disable=not progress
        )
        for name, shape in zip(names, shapes):
            mesh = shape.mesh
            mesh.export(tmp / "truth" / "meshes" / f"{name}.ply")
            center = np.asarray(mesh.bounds, dtype=np.float64).mean(axis=0)
            radius = 0.5 * float(np.linalg.norm(np.ptp(mesh.bounds, axis=0)))
            poses = handheld_path(center, radius, settings.phone, settings.path, rng)
            n_blur = int(round(settings.path.blur_fraction * len(poses)))
            blurred = sorted(rng.choice(len(poses), size=n_blur, replace=False).tolist()) if n_blur else []
            caster = RayCaster([robot_surface(mesh), room])
            (tmp / "truth" / "masks" / name).mkdir()
            frames = []
            for k, c2w in enumerate(poses):
                result = caster.render(settings.phone.camera(c2w))
                rgb = result.rgb
                if k in blurred:
                    length = settings.path.blur_px * settings.phone.width / 1024.0
                    rgb = motion_blur(rgb, length, rng.uniform(0.0, np.pi))
                write_png(tmp / "truth" / "masks" / name / f"{k:06d}.png", encode_mask(result.mask))
                if settings.photos:
                    (tmp / "photos" / name).mkdir(exist_ok=True)
                    write_png(tmp / "photos" / name / f"{k:06d}.png", rgb)
                else:
                    frames.append(rgb)
                bar.update()
            if not settings.photos:
                write_video(tmp / "videos" / f"{name}.mp4", frames, settings.phone.fps, settings.phone.crf)
            videos[name] = {
                "cable_lengths": lengths[len(videos)].tolist(),
                "c2w": [p.tolist() for p in poses],
                "blurred": blurred,
                "robot_box": np.asarray(mesh.bounds).tolist(),
            }
        bar.close()
        write_cables_csv(tmp / "cables.csv", names, list(spec.cable_names), lengths)
        truth = {
            "intrinsics": {"width": settings.phone.width, "height": settings.phone.height,
                           **settings.phone.intrinsics()},
            "scene_box": box.tolist(),
            "cable_names": list(spec.cable_names),
            "cable_length_range": length_range.tolist(),
            "settings": asdict(settings),
            "videos": videos,
        }  # fmt: skip
        (tmp / "truth" / "capture.json").write_text(
            json.dumps(json_ready(truth, nonfinite="raise"), indent=1)
        )
        move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


@dataclass
class CaptureTruth:
    """The true cameras and masks of a simulated capture (`load_capture_truth`)."""

    root: Path
    data: dict[str, Any]

    @property
    def names(self) -> list[str]:
        return list(self.data["videos"])

    def camera(self, name: str, frame: int) -> Camera:
        intr = self.data["intrinsics"]
        c2w = np.asarray(self.data["videos"][name]["c2w"][frame])
        return Camera(c2w=c2w, fx=intr["fx"], fy=intr["fy"], cx=intr["cx"], cy=intr["cy"],
                      width=intr["width"], height=intr["height"], k1=intr.get("k1", 0.0))  # fmt: skip

    def mask(self, name: str, frame: int) -> np.ndarray:
        with Image.open(self.root / "truth" / "masks" / name / f"{frame:06d}.png") as im:
            return np.asarray(im.convert("L")) > 127

    def blurred(self, name: str) -> list[int]:
        return list(self.data["videos"][name]["blurred"])

    def mesh_path(self, name: str) -> Path:
        return self.root / "truth" / "meshes" / f"{name}.ply"


def load_capture_truth(root: str | os.PathLike[str]) -> CaptureTruth:
    """Read truth/capture.json of a simulated capture."""
    root = Path(root)
    path = root / "truth" / "capture.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found (is {root} a simulated capture?)")
    return CaptureTruth(root, read_json(path, ValueError))


# ---------------------------------------------------------------- checking an import against the truth
def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (s, R, t) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991), points (N, 3)."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / (a**2).sum(axis=1).mean())
    return scale, rot, mu_d - scale * rot @ mu_s


@dataclass
class PoseErrors:
    """Camera errors of an imported dataset against the capture's truth, after a similarity alignment.

    Attributes:
        rotation_deg: (N,) angle between each aligned and true camera orientation.
        position: (N,) distance between aligned and true camera centres, metres.
        scene_size: the diameter of the true camera centres' bounding sphere (approx.: max pair distance).
        scale: the similarity's scale (true metres per dataset unit).
        frames: (N,) (name, video frame) of each compared frame.
    """

    rotation_deg: np.ndarray
    position: np.ndarray
    scene_size: float
    scale: float
    frames: list[tuple[str, int]]


def pose_errors(dataset: Dataset, truth: CaptureTruth) -> PoseErrors:
    """Compare every frame of an imported dataset (`softnerf.data.load_dataset`) with the true camera of
    the video frame it came from (the dataset's `configs` records name and frame numbers)."""
    est, true, frames = [], [], []
    for config in dataset.configs():
        info = dataset.config_info(config)
        for frame, index in zip(dataset.frames_of(config), info["frames"]):
            est.append(frame.camera.c2w)
            true.append(truth.camera(info["name"], int(index)).c2w)
            frames.append((info["name"], int(index)))
    est_c, true_c = np.array(est), np.array(true)
    s, r, t = umeyama(est_c[:, :3, 3], true_c[:, :3, 3])
    aligned = s * est_c[:, :3, 3] @ r.T + t
    position = np.linalg.norm(aligned - true_c[:, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", true_c[:, :3, :3], r @ est_c[:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    centres = true_c[:, :3, 3]
    size = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=-1)))
    return PoseErrors(np.degrees(np.arccos(cos)), position, size, s, frames)


__all__ = [
    "CaptureSettings",
    "CaptureTruth",
    "HandheldPath",
    "PhoneCamera",
    "PoseErrors",
    "load_capture_truth",
    "pose_errors",
    "simulate_capture",
    "umeyama",
]
