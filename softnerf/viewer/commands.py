"""`softnerf view`: serve the interactive viewer of a run (softnerf.viewer.app) with viser."""

from __future__ import annotations

import getpass
import secrets
import signal
import socket
import threading
from pathlib import Path

from softnerf.tasks.planning import PlanConfig
from softnerf.utils import setup_cpu
from softnerf.viewer.app import ViewerApp, ViewerSettings, load_inputs
from softnerf.viewer.ui import ViserUI, check_host, import_viser


def address_lines(host: str, port: int, requested: int, token: str | None = None) -> list[str]:
    """What `softnerf view` prints: the port fallback (if any), the URL and the ssh tunnel line. With a
    `token`, the URL carries it in the WebSocket address that viser's page connects to (its `websocket`
    URL parameter): http://localhost:PORT/?websocket=ws://localhost:PORT/?token=TOKEN."""
    lines = []
    if port != requested:
        lines.append(f"softnerf view: port {requested} is in use; serving on port {port} instead")
    shown = "localhost" if host in ("0.0.0.0", "::", "127.0.0.1", "::1", "localhost") else host
    shown = f"[{shown}]" if ":" in shown else shown
    url = f"http://{shown}:{port}"
    if token is not None:
        url += f"/?websocket=ws://{shown}:{port}/?token={token}"
    lines.append(f"softnerf view: open {url}")
    try:
        user, machine = getpass.getuser(), socket.gethostname()
    except Exception:  # no user name in a container
        user, machine = "USER", "HOST"
    lines.append(
        f"softnerf view: from another machine, tunnel first: ssh -N -L {port}:localhost:{port} "
        f"{user}@{machine}"
    )
    return lines


def view(
    run: Path,
    data: Path | None = None,
    port: int = 8080,
    host: str = "127.0.0.1",
    device: str = "auto",
    coarse: int = 48,
    fine: int = 192,
    debounce: float = 0.35,
    plan_samples: int = 1000,
    plan_rounds: int = 15,
    threads: int = 0,
    data_root: Path | None = None,
) -> None:
    """Interactive 3D viewer of a self-model in the browser: one slider per cable, the predicted mesh
    (coarse while dragging, fine at rest), the simulator's body and tip error, the dataset's cameras,
    rendered views and error maps, planning and damage detection. Ctrl-C stops it.

    Args:
        run: the run folder (its newest of model.pt and checkpoints/last.pt) or a model .pt file.
        data: a dataset of the same robot (default: the run's own, from RUN/dataset.json).
        port: the port to serve on (the next free one when it is in use).
        host: the address to listen on (127.0.0.1: this machine only; 0.0.0.0: every interface). Only
            the printed URL (with its one-launch token) connects: docs/viewer.md, "Who can connect".
        device: "auto", "cpu" or "cuda".
        coarse: grid points per axis of the mesh while a slider moves.
        fine: grid points per axis of the mesh once the sliders rest.
        debounce: seconds without a slider move before the fine mesh.
        plan_samples: the planner's samples per round.
        plan_rounds: the planner's rounds of sampling.
        threads: torch CPU threads (0: torch's default).
        data_root: the page's "dataset folder" box loads only folders below it (default: the folders
            holding the run and the dataset).
    """
    import_viser()  # a missing extra: one clear line before anything is loaded
    if not 0 < port < 65536:
        raise ValueError(f"--port: must be in 1..65535, got {port}")
    check_host(host)  # a bad address: one line (viser would wait for ever)
    if data_root is not None and not Path(data_root).is_dir():
        raise ValueError(f"--data-root {data_root}: not a folder")
    setup_cpu(threads)
    settings = ViewerSettings(
        coarse=coarse, fine=fine, debounce=debounce, plan=PlanConfig(samples=plan_samples, rounds=plan_rounds)
    )
    inputs = load_inputs(run, data, device)  # bad input: one line before the server starts
    token = secrets.token_urlsafe(16)
    ui = ViserUI(host=host, port=port, token=token)
    app = ViewerApp.from_inputs(ui, inputs, settings, data_roots=None if data_root is None else [data_root])
    app.build()
    for line in address_lines(host, ui.port, port, token):
        print(line, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
        print("softnerf view: stopped", flush=True)
