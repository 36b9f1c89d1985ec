"""The viewer's Python side without a browser: scene building, slider callbacks, coarse/fine mesh updates,
ground truth and tip error, dataset frusta, model views, planning, damage, reload, bad input.

Most tests drive `ViewerApp` on `RecordingUI` (the UI adapter in memory) and `threaded=False`; one test
runs the real `MeshScheduler` thread, one starts the viser server. The real-model tests share one tiny
run (`tiny_run`, also used by tests/test_viewer_browser.py), trained once per session."""

from __future__ import annotations

import http.client
import os
import shutil
import socket
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from softnerf.robot import TrunkSpec
from softnerf.tasks.planning import PlanConfig
from softnerf.viewer.app import (
    SPLIT_COLORS,
    MeshScheduler,
    ViewerApp,
    ViewerSettings,
    body_tip,
    load_inputs,
    newest_checkpoint,
    open_dataset,
    parse_cables_mm,
)
from softnerf.viewer.commands import address_lines, view
from softnerf.viewer.ui import RecordingUI, RequestGate, check_host


def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(run, data): the `tiny` dataset (seed 3) and a 30-iteration tiny model on it, made once per
    session (both viewer test files call this)."""
    from softnerf.config import tiny
    from softnerf.data import simulate_dataset
    from softnerf.train.trainer import train_run

    root = tmp_path_factory.getbasetemp() / "viewer_tiny"
    data, run = root / "data", root / "run"
    if not (root / "done").exists():
        shutil.rmtree(root, ignore_errors=True)
        root.mkdir(parents=True)
        simulate_dataset(data, preset="tiny", seed=3, progress=False)
        cfg = tiny()
        cfg.train.iters = 30
        train_run(data, run, cfg, device="cpu", progress=False)
        (root / "done").write_text("ok\n")
    return run, data


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    return tiny_run(tmp_path_factory)


SETTINGS = dict(
    coarse=24, fine=40, debounce=0.05, render_size=32, thumbnail=16, damage_views=2, damage_configs=2
)
QUICK_PLAN = PlanConfig(points=8, samples=32, rounds=1, refine_steps=2)


class CapsuleModel:
    """A stand-in self-model of any number of cables: a capsule along +X from the origin whose length
    grows with the mean cable length; records the mesh resolutions asked for."""

    def __init__(self, num_cables: int = 3):
        self.num_cables = num_cables
        self.cable_names = [f"tendon{i}" for i in range(num_cables)]
        self.cable_length_range = np.tile([0.18, 0.21], (num_cables, 1))
        self.scene_box = np.array([[-0.02, -0.12, -0.12], [0.22, 0.12, 0.12]])
        self.config = SimpleNamespace(preset="capsule", train=SimpleNamespace(error_downsample=4))
        self.method = "capsule"
        self.resolutions: list[int] = []

    def mesh(self, cable_lengths, resolution=256):
        self.resolutions.append(resolution)
        length = 0.1 + 3.0 * (float(np.mean(cable_lengths)) - 0.18)
        m = trimesh.creation.capsule(height=length, radius=0.01, count=[8, 8])
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        m.apply_translation([length / 2 + 0.01, 0, 0])
        return m


def test_sliders_meshes_and_resolution_for_any_number_of_cables():
    ui = RecordingUI()
    model = CapsuleModel(num_cables=3)
    app = ViewerApp(ui, model, settings=ViewerSettings(**SETTINGS), threaded=False)
    app.build()
    sliders = [ui.control(f"tendon{i} (mm)") for i in range(3)]
    assert [s.range[:2] for s in sliders] == [(180.0, 210.0)] * 3  # mm, the model's range
    assert all(s.value == 195.0 for s in sliders)  # mid-range without a dataset
    assert ui.scene["/model/mesh"]["kind"] == "mesh" and app.shown["level"] == "coarse"
    assert "24³ (coarse" in app.controls["status"].value
    assert "No robot.json" in "".join(str(c.value) for c in ui.controls.values() if c.kind == "markdown")
    app.scheduler.settle()
    assert model.resolutions == [24, 40] and "40³ (fine" in app.controls["status"].value
    before = ui.scene["/model/mesh"]["vertices"].copy()
    sliders[1].user(210.0)  # a user drags cable 1 to its maximum
    assert app.cables[1] == pytest.approx(0.210) and model.resolutions[-1] == 24
    assert not np.array_equal(before, ui.scene["/model/mesh"]["vertices"])  # the mesh sent changed
    app.scheduler.settle()
    assert model.resolutions[-1] == 40
    app.set_cables(np.array([0.25, 0.17, 0.2]))  # clipped to the range, sliders moved without callbacks
    assert [s.value for s in sliders] == [210.0, 180.0, 200.0] and model.resolutions[-1] == 24
    assert app.history[-1]["cables"] == pytest.approx([0.21, 0.18, 0.2])


def test_scheduler_is_coarse_while_dragging_then_fine_once_at_rest():
    calls = []

    def update(cables, level):
        calls.append((float(cables[0]), level))
        time.sleep(0.02)

    sched = MeshScheduler(update, debounce=0.15, threaded=True)
    try:
        for k in range(10):  # a drag: a request every 10 ms
            sched.request(np.array([0.18 + k * 1e-3]))
            time.sleep(0.01)
        assert sched.settle(timeout=10)
    finally:
        sched.close()
    fine = [c for c, lvl in calls if lvl == "fine"]
    assert fine == [pytest.approx(0.189)]  # one fine mesh, for where the slider came to rest
    assert calls[-1][1] == "fine" and calls[-2] == (pytest.approx(0.189), "coarse")
    assert len(calls) < 11  # drag events arriving during a mesh update are coalesced


def test_tip_and_typed_cables():
    m = trimesh.creation.box(extents=[0.1, 0.02, 0.02])
    m.apply_translation([0.05, 0, 0])
    assert np.linalg.norm(body_tip(m)) == pytest.approx(np.linalg.norm([0.1, 0.01, 0.01]))
    assert body_tip(trimesh.Trimesh()) is None
    assert parse_cables_mm("180, 190.5 200", 3) == pytest.approx([0.18, 0.1905, 0.2])
    with pytest.raises(ValueError, match="expected 4 numbers in mm"):
        parse_cables_mm("180 190", 4)


def test_bad_input_is_one_clear_error(tmp_path, tiny):
    run, data = tiny
    with pytest.raises(FileNotFoundError, match="not a run folder"):
        newest_checkpoint(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        view(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="transforms.json"):
        view(run, data=tmp_path)
    with pytest.raises(ValueError, match=r"has 4 cables, the model of .* has 3"):
        open_dataset(data, 3, "RUN")
    from softnerf.viewer.__main__ import main

    with pytest.raises(SystemExit) as exc:
        main(["--run", str(tmp_path)])
    assert exc.value.code == 1


def test_port_in_use_falls_back_to_the_next_free_port():
    pytest.importorskip("viser")
    from softnerf.viewer.ui import ViserUI

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        ui = ViserUI(host="127.0.0.1", port=taken)
        try:
            assert ui.port != taken
        finally:
            ui.close()
    lines = address_lines("127.0.0.1", taken + 1, taken)
    assert lines[0] == f"softnerf view: port {taken} is in use; serving on port {taken + 1} instead"
    assert lines[1] == f"softnerf view: open http://localhost:{taken + 1}"
    assert f"ssh -N -L {taken + 1}:localhost:{taken + 1}" in lines[2]
    assert len(address_lines("127.0.0.1", 8080, 8080)) == 2


def test_the_viewer_on_a_tiny_run(tiny, tmp_path):
    run, data = tiny
    ui = RecordingUI()
    settings = ViewerSettings(**SETTINGS, plan=QUICK_PLAN)
    app = ViewerApp.open(ui, run, device="cpu", settings=settings, threaded=False)  # data from the run
    app.build()
    ds = app.dataset
    assert ds is not None and app.robot is not None and Path(ds.root) == Path(data)
    # the first configuration shown is a test one; its frusta carry images, coloured by split
    first = app.config
    assert ui.control("configuration").value.startswith("test") and ds.frames_of(first)[0].split == "test"
    frusta = {k: v for k, v in ui.scene.items() if k.startswith("/cameras/")}
    assert len(frusta) == len(ds.frames_of(first))
    assert all(v["color"] == SPLIT_COLORS["test"] and v["image"].shape[1] == 16 for v in frusta.values())
    assert [s.value for s in app.sliders] == pytest.approx(
        1000 * ds.frames_of(first)[0].cable_lengths, abs=0.06
    )
    # ground truth beside it, with the tip error, toggled and side by side
    assert ui.visible("/truth/mesh") and "tip_error_mm" in app.shown
    assert "Tip error:" in app.controls["tip"].value and "mm" in app.controls["tip"].value
    ui.control("show simulator body").user(False)
    assert not ui.visible("/truth/mesh") and ui.visible("/model/mesh")
    ui.control("side by side").user(True)
    assert ui.scene["/truth/mesh"]["position"][1] == pytest.approx(settings.side_offset)
    assert not ui.visible("/truth/mesh")  # still hidden after the update
    # picking a train configuration sets the sliders to its cables and shows its cameras
    label = next(o for o in ui.control("configuration").options if o.startswith("train"))
    ui.control("configuration").user(label)
    cfg = ViewerApp.config_id(label)
    assert app.cables == pytest.approx(np.clip(ds.configs()[cfg], *app.range.T))
    assert all(v["color"] == SPLIT_COLORS["train"] for k, v in ui.scene.items() if k.startswith("/cameras/"))
    # the model view: image | mask | depth | error map, and the error map of error-guided sampling
    view_out = app.render_view()
    n = app.model.config.train.error_downsample
    h = -(-ds.frames[0].camera.height // n)
    assert view_out["error_map"].shape == (h, h) and view_out["downsample"] == n
    assert ui.control("image | model mask | model depth | error map").value.shape[1] > 4 * 32
    assert "mask IoU" in app.controls["view_text"].value
    frustum = next(v for k, v in ui.scene.items() if k.startswith("/cameras/"))
    frustum["on_click"]()  # clicking a frustum renders that camera (inline here)
    assert "Frame" in app.controls["view_text"].value
    # planning toward a test configuration: target, predicted body, simulated result
    plan = app.run_plan(f"config {app._plan_configs()[0]}", "")
    assert {"/plan/target", "/plan/predicted", "/plan/simulated"} <= set(ui.scene)
    assert "tip_error_mm" in plan and "Simulated: tip error" in app.controls["plan_text"].value
    ui.control("set sliders to the plan").user()
    assert app.cables == pytest.approx(plan["cable_lengths"])
    typed = app.run_plan("typed cables", "190 195 200 195")
    assert "typed cables" in app.controls["plan_text"].value and len(typed["target"]) > 2
    # damage: per-view mask error and the verdict, on a second dataset (here the same robot)
    report = app.run_damage(data)
    assert report.frames == 4 and "damage detected" in app.controls["damage_text"].value
    assert any(k.startswith("/damage/view") for k in ui.scene) and app.damage_views
    # a run still training: reload takes the newest checkpoint
    newer = run / "checkpoints" / "last.pt"
    os.utime(newer, (time.time() + 5, time.time() + 5))
    assert app.reload() == newer and str(newer) in app.controls["reload_text"].value
    # errors in a job are shown on the page, not raised into viser
    ui.control("dataset folder").user(str(tmp_path / "missing"))
    ui.control("detect damage").user()
    assert "**Error** in damage" in app.controls["damage_text"].value
    app.close()


def test_a_model_alone_uses_its_own_robot_json():
    """The shipped model has no dataset beside it: the robot.json in its folder gives the simulator's
    ground truth (and so the live tip error)."""
    shipped = Path(__file__).resolve().parents[1] / "models" / "trunk_fast"
    inputs = load_inputs(shipped, device="cpu")
    assert inputs["dataset"] is None and inputs["robot"] is not None
    assert inputs["robot"].length == pytest.approx(TrunkSpec.load(shipped / "robot.json").length)


def test_a_bad_host_is_one_line_before_binding(tmp_path, capsys):
    """`--host 999.1.1.1` used to hang (viser retries the address on 1000 ports, then waits for ever)."""
    t0 = time.monotonic()
    with pytest.raises(ValueError, match=r"^--host 999\.1\.1\.1: not an address \("):
        check_host("999.1.1.1")
    with pytest.raises(ValueError, match=r"^--host 192\.0\.2\.1: cannot listen there"):  # not this machine's
        check_host("192.0.2.1")
    assert time.monotonic() - t0 < 10
    check_host("127.0.0.1")
    pytest.importorskip("viser")
    from softnerf.viewer.__main__ import main
    from softnerf.viewer.ui import ViserUI

    with pytest.raises(ValueError, match="cannot listen there"):
        ViserUI(host="192.0.2.1", port=8080)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # checked before the run is read
        main(["--run", str(tmp_path / "nope"), "--host", "999.1.1.1"])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("softnerf view: error: --host 999.1.1.1: not an address") and "\n" not in err
    with pytest.raises(ValueError, match="--data-root .*: not a folder"):
        view(tmp_path, data_root=tmp_path / "nope")


def test_the_dataset_box_loads_only_below_the_data_root(tmp_path):
    """A client typing paths outside the data root gets one message, the same whether the path exists,
    is a dataset, a symlink out of the root, a `..` or nothing at all."""
    root, outside = tmp_path / "root", tmp_path / "elsewhere"
    (root / "notdata").mkdir(parents=True)
    (outside / "data").mkdir(parents=True)
    (outside / "data" / "transforms.json").write_text("{}")
    (root / "link").symlink_to(outside / "data")
    ui = RecordingUI()
    settings = ViewerSettings(**SETTINGS)
    app = ViewerApp(ui, CapsuleModel(), settings=settings, threaded=False, data_roots=[root])
    app.build()
    messages = set()
    for typed in [outside / "data", outside / "missing", root / ".." / "elsewhere" / "data", "link",
                  "../elsewhere/data", "/etc", "/no/such/folder", "notdata/../../elsewhere"]:  # fmt: skip
        ui.control("dataset folder").user(str(typed))
        ui.control("detect damage").user()
        messages.add(app.controls["damage_text"].value)
    assert len(messages) == 1, messages
    (message,) = messages
    assert "must lie below the data root" in message and str(outside) not in message
    assert app.dataset_path("notdata") == (root / "notdata").resolve() == app.dataset_path(root / "notdata")
    ui.control("dataset folder").user("notdata")  # inside the root: read, and its error said
    ui.control("detect damage").user()
    assert "transforms.json" in app.controls["damage_text"].value
    # by default: the folders holding the run and the dataset
    (tmp_path / "a" / "run").mkdir(parents=True)
    default = ViewerApp(RecordingUI(), CapsuleModel(), run=tmp_path / "a" / "run", threaded=False)
    assert default.data_roots == [(tmp_path / "a").resolve()]
    with pytest.raises(ValueError, match="below the data root"):
        ViewerApp(RecordingUI(), CapsuleModel(), threaded=False).dataset_path(tmp_path)  # no run: no root


def test_the_server_answers_only_its_own_origin_and_host_and_the_token():
    viser = pytest.importorskip("viser")
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from softnerf.viewer.ui import ViserUI

    gate = RequestGate("0.0.0.0")  # every interface: any IP literal, never a DNS name
    assert gate.served("10.1.2.3:8080", 8080) and gate.served("localhost:8080", 8080)
    assert not gate.served("evil.example:8080", 8080) and not gate.served("localhost:8081", 8080)
    assert not gate.served("a@localhost:8080", 8080) and not gate.served("localhost:8080/x", 8080)
    assert not RequestGate("127.0.0.1").served("10.1.2.3:8080", 8080)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    ui = ViserUI(host="127.0.0.1", port=free, token="s3cret")
    port, protocol = ui.port, [f"viser-v{viser.__version__}"]

    def websocket(path: str = "/?token=s3cret", origin: str | None = f"http://localhost:{ui.port}") -> object:
        try:
            with connect(f"ws://127.0.0.1:{port}{path}", origin=origin, subprotocols=protocol,
                         open_timeout=20) as ws:  # fmt: skip
                ws.recv(timeout=20)  # the scene
                return "open"
        except InvalidStatus as exc:
            return exc.response.status_code

    def page(host: str) -> int:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=20)
        try:
            conn.request("GET", "/", headers={"Host": host})
            return conn.getresponse().status
        finally:
            conn.close()

    try:
        assert websocket() == "open"
        assert websocket(origin=f"http://127.0.0.1:{port}") == "open"
        assert websocket("/") == 403 and websocket("/?token=guess") == 403  # no or a wrong token
        assert websocket(origin="http://evil.example") == 403  # a page of another site in the browser
        assert websocket(origin=f"http://localhost:{port + 1}") == 403 and websocket(origin=None) == 403
        assert page(f"localhost:{port}") == 200
        assert page(f"evil.example:{port}") == 403  # DNS rebinding: a foreign name for 127.0.0.1
        assert ui.gate.refused.count("no or wrong token") == 2 and len(ui.gate.refused) == 6
    finally:
        ui.close()
    url = f"http://localhost:{port}/?websocket=ws://localhost:{port}/?token=tok"
    assert address_lines("127.0.0.1", port, port, "tok")[0] == f"softnerf view: open {url}"
