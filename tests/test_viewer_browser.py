"""`softnerf view` in a real browser: the command is started on a tiny trained run and the page is opened
in headless Chromium (Debian's package, driven by playwright; scripts/setup.sh installs both). From the
browser side it checks that the page connects and draws the predicted mesh (a screenshot that is not
blank where the robot is), and that moving a slider with the keyboard changes the mesh the server sends
(the websocket frames the browser receives, decoded).

Screenshots are kept under the test's tmp folder (and copied to $SOFTNERF_TEST_ARTIFACTS when set).
Skipped, with the reason, where Chromium, playwright or viser is missing."""

from __future__ import annotations

import hashlib
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_viewer import tiny_run

from softnerf import cli

CHROMIUM = shutil.which("chromium") or next(
    (p for p in ("/usr/bin/chromium", "/usr/bin/chromium-browser") if os.path.exists(p)), None
)
pytestmark = [
    pytest.mark.skipif(
        CHROMIUM is None,
        reason="Debian's chromium is not installed (bash scripts/setup.sh installs it when run as root)",
    ),
    pytest.mark.slow,
]
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
]
VIEWPORT = {"width": 1100, "height": 760}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def viewer_command(run: Path, port: int) -> list[str]:
    """`softnerf view` through the CLI (python -m softnerf view), or its module where the CLI lacks it."""
    entry = ["-m", "softnerf", "view"] if "view" in cli.COMMANDS else ["-m", "softnerf.viewer"]
    options = ["--run", str(run), "--port", str(port), "--device", "cpu"]
    return [sys.executable, *entry, *options, "--coarse", "24", "--fine", "48", "--debounce", "0.2"]


class Viewer:
    """The `softnerf view` subprocess; its output lines collected by a thread."""

    def __init__(self, cmd: list[str]):
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            found = next((ln for ln in self.lines if text in ln), None)
            if found is not None:
                return found
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"softnerf view never printed {text!r}; output:\n" + "\n".join(self.lines))

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def decode_meshes(payload: bytes) -> list[tuple[str, str]]:
    """(scene name, sha1 of the vertex buffer) of every mesh in one viser websocket frame (viser 1.x
    wire format: 8-byte msgpack length, 8-byte compressed length, zstd msgpack, 8-byte aligned buffers)."""
    import msgspec
    import zstandard

    if not isinstance(payload, bytes | bytearray) or len(payload) < 16:
        return []
    inner_len = int.from_bytes(payload[:8], "little")
    comp_len = int.from_bytes(payload[8:16], "little")
    doc = msgspec.msgpack.decode(
        zstandard.ZstdDecompressor().decompress(payload[16 : 16 + comp_len], max_output_size=inner_len)
    )
    offsets, pos = [], 16 + comp_len
    for n in doc.get("binaryBufferLengths", []):
        pos += (8 - pos % 8) % 8
        offsets.append((pos, n))
        pos += n
    out = []
    for msg in doc.get("messages", []):
        if msg.get("type") != "MeshMessage":
            continue
        v = msg["props"]["vertices"]
        start, n = offsets[v["__binary_index"]]
        out.append((msg["name"], hashlib.sha1(payload[start : start + n]).hexdigest()))
    return out


def orange_pixels(path: Path) -> int:
    """Pixels of the model's colour (orange, however lit) in the 3D view, outside the GUI panel."""
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    view = rgb[:, : VIEWPORT["width"] - 360].copy()
    view[:160, :330] = 255  # the browser's "software WebGL" notice
    r, g, b = view[..., 0], view[..., 1], view[..., 2]
    return int(np.count_nonzero((r > 120) & (r - g > 35) & (g - b > 20)))


def test_view_in_headless_chromium(tmp_path_factory, tmp_path):
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="playwright is not installed (pip install -e .[dev])"
    )
    pytest.importorskip("viser", reason="viser is not installed (pip install -e .[viewer])")
    run, _ = tiny_run(tmp_path_factory)
    shots = tmp_path / "screenshots"
    shots.mkdir()
    viewer = Viewer(viewer_command(run, free_port()))
    try:
        url = viewer.wait_for("open http://", timeout=240).split("open ", 1)[1].strip()
        assert "ssh -N -L" in viewer.wait_for("tunnel", timeout=5)
        frames: list[tuple[float, bytes]] = []
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport=VIEWPORT)
            page.on(
                "websocket",
                lambda ws: ws.on("framereceived", lambda f: frames.append((time.monotonic(), f))),
            )
            page.goto(url, wait_until="domcontentloaded")
            page.get_by_text("SoftNeRF · run").first.wait_for(timeout=60_000)  # sent by the server
            page.get_by_text("48³ (fine", exact=False).first.wait_for(timeout=120_000)
            page.get_by_text("show simulator body").first.click()  # leave the model's body alone
            page.wait_for_timeout(1500)
            first = shots / "viewer_connected.png"
            page.screenshot(path=str(first), timeout=120_000)
            assert orange_pixels(first) > 300, f"no predicted mesh drawn in {first}"
            sent = [m for _, f in frames for m in decode_meshes(f) if m[0] == "/model/mesh"]
            assert sent, "the browser received no mesh of the model"
            before, t_move = sent[-1][1], time.monotonic()
            slider = page.get_by_role("slider").first
            slider.focus()
            page.keyboard.press("End")  # cable 0 to its maximum
            deadline = time.monotonic() + 90
            after: list[str] = []
            while time.monotonic() < deadline and len(after) < 2:  # the coarse and then the fine mesh
                page.wait_for_timeout(250)
                after = [
                    m[1] for t, f in frames if t > t_move for m in decode_meshes(f) if m[0] == "/model/mesh"
                ]
            assert after, "moving the slider sent no new mesh to the browser"
            assert after[-1] != before, "the mesh sent after moving the slider is the same as before"
            page.get_by_text("48³ (fine", exact=False).first.wait_for(timeout=60_000)
            page.wait_for_timeout(1000)
            second = shots / "viewer_slider_moved.png"
            page.screenshot(path=str(second), timeout=120_000)
            assert orange_pixels(second) > 300, f"no predicted mesh drawn in {second}"
            browser.close()
    finally:
        viewer.stop()
    print(f"screenshots: {sorted(str(s) for s in shots.iterdir())}")
    keep = os.environ.get("SOFTNERF_TEST_ARTIFACTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        for s in shots.iterdir():
            shutil.copy2(s, Path(keep) / s.name)
