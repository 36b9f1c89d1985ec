"""Draw docs/images/capture_path.png: the hand-held camera loop of `softnerf capture` around the trunk.

The loop is `softnerf.data.capture.handheld_path` with the `softnerf capture` defaults (88 video frames,
a 345-degree sweep at 8-38 degrees of elevation, the robot filling 90 % of the frame height of a 64-degree
phone camera); the 22 frames the importer keeps (`--frames 22`, evenly spaced) are marked with their
viewing directions. The robot is the simulated trunk at its rest cable lengths, inside the workspace box.

    .venv/bin/python docs/images/make_capture_path.py
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from softnerf.data.capture import HandheldPath, PhoneCamera, handheld_path  # noqa: E402
from softnerf.robot import TrunkSpec, simulate_shapes, workspace_box  # noqa: E402

OUT = Path(__file__).with_name("capture_path.png")
FRAMES, KEPT = 88, 22  # `softnerf capture --frames` and `softnerf import-video --frames` defaults


def box_edges(box: np.ndarray) -> list[np.ndarray]:
    lo, hi = box
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.sum(corners[i] != corners[j]) == 1:
                edges.append(corners[[i, j]])
    return edges


def main() -> None:
    spec = TrunkSpec()
    box = np.asarray(workspace_box(spec))
    rest = np.asarray(spec.cable_length_range, dtype=np.float64).mean(axis=1)
    mesh = simulate_shapes(spec, rest[None])[0].mesh
    center = np.asarray(mesh.bounds).mean(axis=0)
    radius = 0.5 * float(np.linalg.norm(np.ptp(mesh.bounds, axis=0)))
    phone, path = PhoneCamera(), HandheldPath(frames=FRAMES)
    poses = np.array(handheld_path(center, radius, phone, path, np.random.default_rng([0, 7])))
    eyes = poses[:, :3, 3]
    kept = np.round(np.linspace(0, FRAMES - 1, KEPT)).astype(int)
    look = -poses[kept, :3, 2]  # OpenGL: the camera looks along its -Z axis
    dist = np.linalg.norm(eyes - center, axis=1)
    elev = np.degrees(np.arcsin((eyes[:, 2] - center[2]) / dist))

    fig = plt.figure(figsize=(10.0, 4.4), dpi=90)
    grid = fig.add_gridspec(1, 2, width_ratios=(1.15, 1.0))
    ax = fig.add_subplot(grid[0], projection="3d")
    verts = np.asarray(mesh.vertices)[:: max(1, len(mesh.vertices) // 1500)]
    ax.scatter(*verts.T, s=1, c="0.45", depthshade=False, label="robot (rest)")
    for e in box_edges(box):
        ax.plot(*e.T, c="tab:green", lw=0.8)
    ax.plot(*eyes.T, c="tab:blue", lw=1.0, label=f"{FRAMES} video frames")
    ax.scatter(*eyes[kept].T, c="tab:red", s=10, depthshade=False, label=f"{KEPT} kept")
    ax.quiver(*eyes[kept].T, *look.T, length=0.35 * float(np.median(dist)), color="tab:red", lw=0.6)
    span = float(dist.max()) * 1.05
    for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), center):
        set_lim(c - span, c + span)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=24, azim=-60)
    for label, axis in zip(("x (m)", "y (m)", "z (m)"), (ax.xaxis, ax.yaxis, ax.zaxis)):
        axis.set_label_text(label, fontsize=8)
        axis.set_tick_params(labelsize=7)
    ax.legend(loc="upper left", bbox_to_anchor=(-0.05, 0.98), fontsize=7, frameon=False)
    ax.set_title("hand-held loop around the workspace box (green)", fontsize=9, loc="right")

    ax2 = fig.add_subplot(grid[1])
    az = np.degrees(np.unwrap(np.arctan2(eyes[:, 1] - center[1], eyes[:, 0] - center[0])))
    az -= az[0]
    ax2.plot(np.abs(az), elev, c="tab:blue", lw=1.0)
    ax2.scatter(np.abs(az[kept]), elev[kept], c="tab:red", s=10, zorder=3)
    ax2.set_xlabel("azimuth swept (degrees)")
    ax2.set_ylabel("elevation above the robot's centre (degrees)", color="tab:blue")
    ax2.set_ylim(0, 45)
    ax3 = ax2.twinx()
    ax3.plot(np.abs(az), dist / radius, c="tab:orange", lw=1.0)
    ax3.set_ylabel("distance / robot's bounding radius", color="tab:orange")
    ax3.set_ylim(0, 1.2 * float((dist / radius).max()))
    tan_v = math.tan(math.radians(phone.hfov_deg) / 2) * phone.height / phone.width
    vfov = 2 * math.degrees(math.atan(tan_v))
    title = f"{phone.width}x{phone.height} px, field of view {phone.hfov_deg:g} x {vfov:.0f} deg"
    ax2.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(OUT, dpi=90)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
