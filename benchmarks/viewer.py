"""Time per mesh update of `softnerf view`: the coarse mesh shown while a slider moves and the fine one
shown when it rests, each with the simulator's body and the tip error (`ViewerApp.update_mesh`, sent
through the viser server, no browser connected).

    .venv/bin/python benchmarks/viewer.py --run runs/demo --data data/demo [--coarse 48 --fine 192]
    .venv/bin/python benchmarks/viewer.py ... --screenshot docs/viewer.png   # also the README picture

Without --run it makes a model to time: the `tiny` dataset and the `fast` preset trained for --iters
iterations (the `fast` architecture, so the cost per query is the real one; the shape is not converged).
Cable sets: --updates random sets inside the model's range (seeded); each is meshed coarse, then fine.
Prints a table and writes --out (docs/results/speed/viewer.json) with the machine and its load.

--screenshot serves the viewer on the run, renders one camera's model view, opens the page in headless
Chromium (Debian's /usr/bin/chromium through playwright) and saves the picture.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from softnerf.eval.report import command_line, machine_info
from softnerf.utils import setup_cpu, write_json
from softnerf.viewer.app import ViewerApp, ViewerSettings
from softnerf.viewer.ui import RecordingUI, ViserUI


def make_run(root: Path, iters: int) -> tuple[Path, Path]:
    """The tiny dataset and the fast preset trained for `iters` iterations, under `root`."""
    from softnerf.config import fast
    from softnerf.data import simulate_dataset
    from softnerf.train.trainer import train_run

    data, run = root / "data", root / "run"
    simulate_dataset(data, preset="tiny", seed=3, progress=False)
    cfg = fast()
    cfg.train.iters = iters
    cfg.train.coarse_iters = min(cfg.train.coarse_iters, iters)
    train_run(data, run, cfg, device="cpu", progress=False)
    return run, data


def time_updates(app: ViewerApp, updates: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    lo, hi = app.range[:, 0], app.range[:, 1]
    app.update_mesh(app.cables, "coarse")  # warm-up: first queries, simulator
    records = []
    for _ in range(updates):
        cables = lo + rng.random(len(lo)) * (hi - lo)
        for level in ("coarse", "fine"):
            rec = app.update_mesh(cables, level)
            records.append({k: v for k, v in rec.items() if k != "cables"} | {"cables": cables.tolist()})
    return records


def summarise(records: list[dict]) -> dict[str, dict]:
    out = {}
    for level in ("coarse", "fine"):
        rows = [r for r in records if r["level"] == level]
        stats = {"resolution": rows[0]["resolution"], "updates": len(rows)}
        for key in ("seconds_mesh", "seconds_truth", "seconds_total"):
            values = np.array([r.get(key, np.nan) for r in rows], dtype=float)
            stats[f"median_{key}"] = float(np.nanmedian(values))
            stats[f"p90_{key}"] = float(np.nanpercentile(values, 90))
        stats["median_faces"] = float(np.median([r["faces"] for r in rows]))
        out[level] = stats
    return out


def screenshot(app: ViewerApp, ui: ViserUI, path: Path) -> Path:
    """Open the served page in headless Chromium and save a screenshot of it."""
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    app.scheduler.settle(timeout=120)
    if app.dataset is not None:
        app.render_view()
    args = [
        "--no-sandbox",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--ignore-gpu-blocklist",
    ]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True, args=args)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(f"http://127.0.0.1:{ui.port}", wait_until="domcontentloaded")
        page.get_by_text("(fine, sliders at rest)", exact=False).first.wait_for(timeout=120_000)
        close = page.locator(".mantine-Notification-closeButton")
        if close.count():
            close.first.click()  # the "software WebGL" notice of a headless browser
        page.wait_for_timeout(3000)
        path.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(path), timeout=120_000)
        browser.close()
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, default=None, help="run folder (default: make one, see above)")
    ap.add_argument("--data", type=Path, default=None, help="its dataset (default: the run's own)")
    ap.add_argument("--coarse", type=int, default=ViewerSettings.coarse)
    ap.add_argument("--fine", type=int, default=ViewerSettings.fine)
    ap.add_argument("--updates", type=int, default=5, help="cable sets, each meshed coarse then fine")
    ap.add_argument("--iters", type=int, default=60, help="training iterations of the made run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--ui", choices=["viser", "recording"], default="viser")
    ap.add_argument("--out", type=Path, default=Path("docs/results/speed/viewer.json"))
    ap.add_argument("--screenshot", type=Path, default=None, help="also save a screenshot of the page here")
    a = ap.parse_args()
    setup_cpu(a.threads)
    tmp = None
    run, data = a.run, a.data
    if run is None:
        tmp = Path(tempfile.mkdtemp(prefix="softnerf_viewer_bench_"))
        print(f"making a run to time: tiny dataset, fast preset, {a.iters} iterations in {tmp}")
        run, data = make_run(tmp, a.iters)
    settings = ViewerSettings(coarse=a.coarse, fine=a.fine)
    ui = ViserUI(port=8090) if a.ui == "viser" else RecordingUI()
    try:
        app = ViewerApp.open(ui, run, data, device="cpu", settings=settings, threaded=False)
        app.build()
        shown = app.cables.copy()
        load_before = machine_info()["load_average"]
        t0 = time.perf_counter()
        records = time_updates(app, a.updates, a.seed)
        wall = time.perf_counter() - t0
        summary = summarise(records)
        print(
            f"\nrun {run} ({app.model.method}, preset {app.model.config.preset}), "
            f"{app.model.num_cables} cables"
        )
        print(f"{'level':<7} {'res':>4} {'mesh s':>8} {'sim s':>7} {'total s':>8} {'p90 s':>7} {'faces':>7}")
        for level, s in summary.items():
            print(
                f"{level:<7} {s['resolution']:>4} {s['median_seconds_mesh']:>8.2f} "
                f"{s['median_seconds_truth']:>7.2f} {s['median_seconds_total']:>8.2f} "
                f"{s['p90_seconds_total']:>7.2f} {s['median_faces']:>7.0f}"
            )
        record = {
            "benchmark": "viewer mesh updates",
            "command": command_line(),
            "run": str(run),
            "data": str(app.dataset.root) if app.dataset is not None else None,
            "made_run": tmp is not None,
            "model": {"method": app.model.method, "preset": app.model.config.preset},
            "ui": a.ui,
            "machine": {**machine_info(), "load_average_before": load_before},
            "wall_seconds": wall,
            "summary": summary,
            "updates": records,
        }
        write_json(a.out, record)
        print(f"wrote {a.out}")
        if a.screenshot is not None:
            if not isinstance(ui, ViserUI):
                raise SystemExit("--screenshot needs --ui viser")
            app.set_cables(shown)
            print(f"wrote {screenshot(app, ui, a.screenshot)}")
        app.scheduler.close()
    finally:
        ui.close()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
