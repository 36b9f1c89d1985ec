"""Reliability (issue 16): nothing lost, nothing silently wrong. docs/reliability.md lists the cases.

- fuzz: copies of one tiny dataset with its transforms.json, images or masks mutated (hypothesis); each
  case loads right or stops with a DatasetError naming the file and the field; the counts are printed;
- kill: SIGKILL at named steps (SOFTNERF_FAULT=STEP, `softnerf.utils.fault_point`) of simulate, train
  and eval, in forked children; each rerun or --resume finds a consistent folder and loses nothing
  beyond the last checkpoint; simulate's workers die with it;
- locks: two trainings into one run folder, the second refused naming the holder's PID; a lock left by
  a killed process is taken over;
- file-system errors through the CLI: one line naming the path, exit status 1, no traceback;
  permissions follow the umask.
"""

from __future__ import annotations

import collections
import csv
import json
import logging
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from softnerf import utils
from softnerf.cli import main
from softnerf.config import tiny
from softnerf.data import Camera, DatasetError, DatasetWriter, load_dataset, simulate_dataset
from softnerf.data.dataset import dataset_lock, decode_mask, transforms_fingerprint
from softnerf.model import SelfModel
from softnerf.train.trainer import LOG_FIELDS, TrainImages, train_run
from softnerf.utils import LockedError, atomic_write_text, hold_lock


# ---------------------------------------------------------------- helpers
def _simulate(out: Path, workers: int = 1, **kw) -> Path:
    kw = {"preset": "tiny", "configs": 3, "views": 2, "resolution": 32, "test_configs": 1, **kw}
    return simulate_dataset(out, progress=False, workers=workers, **kw)


def _cfg(iters: int = 12):
    cfg = tiny()
    cfg.train.iters = iters
    cfg.train.checkpoint_every = 4
    cfg.train.log_every = 2
    cfg.train.coarse_iters = 6
    cfg.field.init_fit_steps = 5
    cfg.train.rays_per_image, cfg.train.n_error_rays = 16, 8  # the sizes do not matter here, time does
    return cfg


def _child(fault: str, fn, args, kwargs) -> None:
    os.environ["SOFTNERF_FAULT"], os.environ["SOFTNERF_FAULT_ARMED"] = fault, "test_reliability"
    # no OpenMP pool to inherit half of across the fork: one thread, also where a training's
    # `train.threads 0` would take the idle cores (on an idle machine, more than one)
    torch.set_num_threads(1)
    utils.idle_cores = lambda: 1
    fn(*args, **kwargs)


def _children(pid: int) -> set[int]:
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                found.add(int(stat.parent.name))
        except (OSError, ValueError, IndexError):
            continue
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


def _run_killed(fault: str, fn, *args, watch: bool = False, timeout: float = 120, **kwargs) -> set[int]:
    """Run fn(*args, **kwargs) in a forked child with SOFTNERF_FAULT=fault; it must die by SIGKILL at
    that step. Returns the child's own children seen while it ran (with `watch`)."""
    proc = mp.get_context("fork").Process(target=_child, args=(fault, fn, args, kwargs))
    proc.start()
    seen: set[int] = set()
    deadline = time.monotonic() + timeout
    while proc.is_alive() and time.monotonic() < deadline:
        if watch:
            seen |= _children(proc.pid)
        time.sleep(0.01)
    proc.join(max(0.0, deadline - time.monotonic()))
    if proc.is_alive():
        proc.kill()
        pytest.fail(f"{fault}: the child did not finish in {timeout} s")
    assert proc.exitcode == -signal.SIGKILL, f"{fault}: exit code {proc.exitcode}, the fault never fired"
    return seen


def _cli(args: list[str], capsys) -> tuple[int, str]:
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(args)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return info.value.code, err


def _error_line(err: str, command: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith(f"softnerf {command}: error:")]
    assert len(lines) == 1, err
    return lines[0]


@contextmanager
def _read_only(path: Path):
    """A folder nothing can be written into, for root too (chattr +i) where the file system allows."""
    os.chmod(path, 0o555)
    immutable = False
    try:
        if os.geteuid() == 0:
            done = subprocess.run(["chattr", "+i", str(path)], capture_output=True)
            if done.returncode != 0:
                pytest.skip("running as root where chattr +i is not possible: no read-only folder")
            immutable = True
        yield path
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(path)], capture_output=True)
        os.chmod(path, 0o755)


def _sdf(model: SelfModel, dataset) -> np.ndarray:
    pts = np.random.default_rng(0).uniform(dataset.scene_box[0], dataset.scene_box[1], size=(200, 3))
    return model.sdf(pts, dataset.frames[0].cable_lengths)


def _log_iters(run: Path) -> list[int]:
    with open(run / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    for row in rows:  # every row whole: all fields, all numbers
        assert None not in row and list(row) == LOG_FIELDS, row
        assert all(v not in (None, "", "None") for v in row.values()), row
        [float(v) for v in row.values()]
    return [int(r["iter"]) for r in rows]


@pytest.fixture(scope="module")
def mini(tmp_path_factory) -> Path:
    return _simulate(tmp_path_factory.mktemp("data") / "mini")


@pytest.fixture(scope="module")
def reference(mini, tmp_path_factory) -> Path:
    """An uninterrupted run: what every killed-and-resumed run must end at."""
    run = tmp_path_factory.mktemp("runs") / "ref"
    train_run(mini, run, _cfg(), device="cpu", progress=False)
    return run


# ---------------------------------------------------------------- fuzz: mutated datasets
BAD_VALUES = ["abc", None, True, {}, [], [1.0, "x"]]
NONFINITE = [float("nan"), float("inf"), float("-inf")]
FRAME_KEYS = ["file_path", "mask_path", "transform_matrix", "cable_lengths", "config", "split"]
TOP_NUMBERS = ["fl_x", "fl_y", "cx", "cy", "w", "h", "k1"]
TOP_REQUIRED = ["fl_x", "cx", "cy", "w", "h", "scene_box", "frames"]
TOP_OPTIONAL = [
    "fl_y",
    "camera_model",
    "cable_names",
    "cable_length_range",
    "configs",
    "k1",
]  # defaults apply
TOP_KEYS = [
    *TOP_NUMBERS,
    "camera_model",
    "cable_names",
    "cable_length_range",
    "scene_box",
    "frames",
    "configs",
]


class Case:
    """What a mutation must give: "ok" (loads, with these masks and images), "error" (a DatasetError
    whose message names a path in the dataset and one of `fields`), or "error_or_same" (either; a
    damaged file that still decodes must decode to the original pixels)."""

    def __init__(
        self,
        kind: str,
        *fields: str,
        masks: dict | None = None,
        same_images: bool = True,
        source: dict | None = None,
    ):
        self.kind, self.fields, self.masks, self.same_images = kind, fields, masks or {}, same_images
        self.source = source or {}  # frame index -> the original frame it copies


def _mutate_json(tf: dict, draw, orig_masks) -> tuple[str, Case]:
    frames = tf["frames"]
    i = draw(st.integers(0, len(frames) - 1))
    frame = frames[i]
    op = draw(st.sampled_from(["delete", "type", "nonfinite", "range"]))
    scope = draw(st.sampled_from(["frame", "top"]))
    if op == "delete":
        if scope == "frame":
            key = draw(st.sampled_from(FRAME_KEYS))
            del frame[key]
            if key == "mask_path" and frame["split"] != "train":
                return f"delete frames[].{key} (test split)", Case("ok", masks={i: None})
            return f"delete frames[].{key}", Case("error", key)
        key = draw(st.sampled_from(TOP_REQUIRED + TOP_OPTIONAL))
        del tf[key]
        return f"delete {key}", Case("ok") if key in TOP_OPTIONAL else Case("error", key)
    if op == "type":
        value = draw(st.sampled_from(BAD_VALUES))
        if scope == "frame":
            key = draw(st.sampled_from([*FRAME_KEYS, "fl_x", "w", "cx"]))
            frame[key] = value
            if key == "mask_path" and value is None and frame["split"] != "train":
                return "mask_path null (test split)", Case("ok", masks={i: None})
            return f"wrong type frames[].{key}", Case("error", key)
        key = draw(st.sampled_from(TOP_KEYS))
        tf[key] = value
        if key == "configs" and value == []:
            return "configs empty", Case("ok")  # optional records: none is fine
        return f"wrong type {key}", Case("error", key)
    if op == "nonfinite":
        value = draw(st.sampled_from(NONFINITE))
        where = draw(
            st.sampled_from(["cable_lengths", "transform_matrix", "scene_box", "cable_length_range", "top"])
        )
        if where == "cable_lengths":
            frame["cable_lengths"][draw(st.integers(0, 3))] = value
        elif where == "transform_matrix":
            frame["transform_matrix"][draw(st.integers(0, 3))][draw(st.integers(0, 3))] = value
        elif where in ("scene_box", "cable_length_range"):
            tf[where][draw(st.integers(0, 1))][draw(st.integers(0, 1))] = value
        else:
            where = draw(st.sampled_from(TOP_NUMBERS))
            tf[where] = value
        return f"non-finite {where}", Case("error", where)
    # values out of range
    what = draw(
        st.sampled_from(
            ["focal", "size", "size_other", "principal", "distortion", "cable_high", "cable_low",
             "cable_count", "config_negative", "config_clash", "config_new", "split_val", "split_bad",
             "scene_box", "length_range", "rotation", "last_row", "no_frames", "duplicate_frame",
             "focal_huge", "focal_tiny", "pose_far", "box_extreme", "outside_path"]
        )
    )  # fmt: skip
    if what == "focal":
        key = draw(st.sampled_from(["fl_x", "fl_y"]))
        (frame if scope == "frame" else tf)[key] = draw(st.sampled_from([0, -1.0, -44.7]))
        return "focal <= 0", Case("error", key)
    if what == "focal_huge":
        key = draw(st.sampled_from(["fl_x", "fl_y"]))
        (frame if scope == "frame" else tf)[key] = draw(st.sampled_from([1e308, 1e12]))
        return "focal > 1e6 x the image", Case("error", key)
    if what == "focal_tiny":
        tf["fl_x"] = tf["fl_y"] = draw(st.sampled_from([1e-300, 1e-6]))
        frame.pop("fl_x", None), frame.pop("fl_y", None)
        return "focal: the box spans < 1 px", Case("error", "fl_x")
    if what == "pose_far":
        frame["transform_matrix"][draw(st.integers(0, 2))][3] = draw(st.sampled_from([1e300, -1e5]))
        return "camera far from the box", Case("error", "transform_matrix")
    if what == "box_extreme":
        tf["scene_box"] = draw(st.sampled_from([[[0, 0, 0], [1e-9] * 3], [[-1e30] * 3, [1e30] * 3]]))
        return "scene_box tiny or huge", Case("error", "scene_box")
    if what == "outside_path":
        key = draw(st.sampled_from(["file_path", "mask_path"]))
        frame[key] = draw(st.sampled_from(["/etc/passwd", "../../x.png", "images/../../" + frame[key]]))
        return "path outside the dataset", Case("error", key)
    if what == "size":
        key = draw(st.sampled_from(["w", "h"]))
        (frame if scope == "frame" else tf)[key] = draw(st.sampled_from([0, -2, 32.5]))
        return "size not a positive integer", Case("error", key)
    if what == "size_other":
        key = draw(st.sampled_from(["w", "h"]))
        (frame if scope == "frame" else tf)[key] = 33
        return "size differs from the image", Case("error", "file_path")
    if what == "principal":
        key = draw(st.sampled_from(["cx", "cy"]))
        (frame if scope == "frame" else tf)[key] = draw(st.sampled_from([-1.0, 40.0]))
        return "principal point outside", Case("error", key)
    if what == "distortion":
        (frame if scope == "frame" else tf)["k1"] = 0.1
        if scope == "frame" and frame["split"] != "train":
            return "distortion (test frame)", Case("ok")
        return "lens distortion", Case("error", "k1")
    if what in ("cable_high", "cable_low"):
        j = draw(st.integers(0, 3))
        frame["cable_lengths"][j] = frame["cable_lengths"][j] + 0.05 if what == "cable_high" else 0.01
        return "cable length out of range", Case("error", "cable_lengths")
    if what == "cable_count":
        if draw(st.booleans()):
            frame["cable_lengths"].pop()
        else:
            frame["cable_lengths"].append(0.19)
        return "cable count", Case("error", "cable_lengths")
    if what == "config_negative":
        frame["config"] = -1
        return "config < 0", Case("error", "config")
    if what == "config_clash":
        other = next(f for f in frames if f["config"] != frame["config"])
        frame["config"] = other["config"]
        return "config clash", Case("error", "cable_lengths")
    if what == "config_new":
        frame["config"] = 99
        return "config renumbered", Case("ok")
    if what == "split_val":
        frame["split"] = "val"
        return "split val", Case("ok")
    if what == "split_bad":
        frame["split"] = draw(st.sampled_from(["validation", "TRAIN", ""]))
        return "split unknown", Case("error", "split")
    if what == "scene_box":
        tf["scene_box"] = tf["scene_box"][::-1]
        return "scene_box inverted", Case("error", "scene_box")
    if what == "length_range":
        tf["cable_length_range"] = [r[::-1] for r in tf["cable_length_range"]]
        return "cable_length_range inverted", Case("error", "cable_length_range")
    if what == "rotation":
        frame["transform_matrix"] = [
            [2 * v for v in row[:3]] + row[3:] for row in frame["transform_matrix"][:3]
        ] + [frame["transform_matrix"][3]]
        return "not a rotation", Case("error", "transform_matrix")
    if what == "last_row":
        frame["transform_matrix"][3] = [0.0, 0.0, 1.0, 1.0]
        return "last row", Case("error", "transform_matrix")
    if what == "no_frames":
        tf["frames"] = []
        return "no frames", Case("error", "frames")
    frames.append(dict(frame))
    return "duplicate frame", Case("error", "file_path")


def _mask_png(path: Path, array: np.ndarray, mode: str | None = None) -> None:
    Image.fromarray(array, mode=mode).save(path) if mode else Image.fromarray(array).save(path)


def _mutate_file(root: Path, tf: dict, draw, orig_masks) -> tuple[str, Case]:
    i = draw(st.integers(0, len(tf["frames"]) - 1))
    frame = tf["frames"][i]
    key = draw(st.sampled_from(["file_path", "mask_path"]))
    path = root / frame[key]
    op = draw(
        st.sampled_from(
            [
                "truncate",
                "flip",
                "delete",
                "folder",
                "resize",
                "encoding" if key == "mask_path" else "image_mode",
            ]
        )
    )
    if op == "truncate":
        data = path.read_bytes()
        path.write_bytes(data[: draw(st.integers(0, len(data) - 1))])
        return f"truncated {key}", Case("error_or_same", key)
    if op == "flip":
        data = bytearray(path.read_bytes())
        k = draw(st.integers(0, len(data) - 1))
        data[k] = (data[k] + draw(st.integers(1, 255))) % 256
        path.write_bytes(bytes(data))
        return f"damaged byte {key}", Case("error_or_same", key)
    if op == "delete":
        path.unlink()
        return f"missing {key}", Case("error", key)
    if op == "folder":
        path.unlink()
        path.mkdir()
        return f"folder as {key}", Case("error", key)
    if op == "resize":
        with Image.open(path) as im:
            im.resize((33, 32)).save(path)
        return f"resized {key}", Case("error", key)
    if op == "image_mode":
        with Image.open(path) as im:
            im.convert(draw(st.sampled_from(["L", "RGBA", "P"]))).save(path)
        return "image as grey/RGBA/palette", Case("ok", same_images=False)
    m = orig_masks[i]
    u8 = m.astype(np.uint8)
    enc = draw(
        st.sampled_from(
            ["0/1", "bilevel", "16bit", "16bit_0/1", "rgb", "alpha", "soft", "palette", "empty", "inverted",
             "labels", "soft_low", "all_robot"]
        )
    )  # fmt: skip
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    if enc == "0/1":
        _mask_png(path, u8)
    elif enc == "bilevel":
        Image.fromarray(m).convert("1").save(path)
    elif enc == "16bit":
        _mask_png(path, u8.astype(np.uint16) * 65535)
    elif enc == "16bit_0/1":
        _mask_png(path, u8.astype(np.uint16))
    elif enc == "rgb":
        _mask_png(path, np.repeat(u8[..., None] * 255, 3, axis=-1))
    elif enc == "alpha":
        rgba = np.zeros((*m.shape, 4), np.uint8)
        rgba[..., 3] = u8 * 255
        _mask_png(path, rgba)
    elif enc == "soft":
        _mask_png(
            path, np.where(m, rng.integers(200, 256, m.shape), rng.integers(0, 60, m.shape)).astype(np.uint8)
        )
    elif enc == "palette":
        Image.fromarray(u8 * 255).convert("P").save(path)
    elif enc == "empty":
        _mask_png(path, np.zeros_like(u8))
        return "mask empty", Case("ok", masks={i: np.zeros_like(m)})
    elif enc == "inverted":
        _mask_png(path, (1 - u8) * 255)
    elif enc == "labels":
        _mask_png(path, u8 * 2)
    elif enc == "soft_low":
        _mask_png(path, np.where(m, rng.integers(60, 101, m.shape), 0).astype(np.uint8))
    else:
        _mask_png(path, np.full_like(u8, 255))
    if enc in ("inverted", "labels", "soft_low", "all_robot"):
        return f"mask {enc}", Case("error", "mask_path")
    return f"mask {enc}", Case("ok")


def _validate(root: Path):
    """What training does before its first step, and evaluation before its first render."""
    ds = load_dataset(root)
    TrainImages(ds)  # decodes the training split
    ds.check_files([f for f in ds.frames if f.split != "train"])
    return ds


def test_fuzz_mutated_datasets_load_right_or_stop_naming_file_and_field(mini, tmp_path):
    base = load_dataset(mini)
    orig_masks = [base.load_mask(f) for f in base.frames]
    orig_images = [base.load_image(f) for f in base.frames]
    tf0 = json.loads((mini / "transforms.json").read_text())
    counts: collections.Counter = collections.Counter()
    kinds: collections.Counter = collections.Counter()
    ignore = shutil.ignore_patterns("meshes", "preview.png")

    @settings(
        max_examples=300, deadline=None, derandomize=True, database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )  # fmt: skip
    @given(st.data())
    def case(data) -> None:
        with tempfile.TemporaryDirectory(dir=tmp_path) as tmp:
            root = Path(tmp) / "ds"
            shutil.copytree(mini, root, ignore=ignore)
            tf = json.loads(json.dumps(tf0))
            if data.draw(st.booleans(), label="json"):
                name, want = _mutate_json(tf, data.draw, orig_masks)
            else:
                name, want = _mutate_file(root, tf, data.draw, orig_masks)
            (root / "transforms.json").write_text(json.dumps(tf))
            kinds[name] += 1
            try:
                ds = _validate(root)
            except DatasetError as exc:
                outcome, message = "refused", str(exc)
            except ValueError as exc:  # TrainImages' refusals (no mask, distortion) are ValueErrors too
                outcome, message = "refused", str(exc)
            else:
                outcome, message = "loaded", ""
            if outcome == "refused":
                assert want.kind != "ok", f"{name}: refused a good dataset: {message}"
                assert str(root) in message, f"{name}: the message names no file: {message}"
                assert any(f in message for f in want.fields), f"{name}: no field {want.fields}: {message}"
            else:
                assert want.kind != "error", f"{name}: silent success on broken data"
                for f in ds.frames:
                    src = want.source.get(f.index, f.index)
                    expect = want.masks.get(f.index, orig_masks[src])
                    if f.mask_path is None or expect is None:
                        continue
                    assert np.array_equal(ds.load_mask(f), expect), f"{name}: frame {f.index}: wrong mask"
                    if want.same_images:
                        assert np.array_equal(ds.load_image(f), orig_images[src]), f"{name}: wrong image"
            counts[(want.kind, outcome)] += 1

    case()
    total = sum(counts.values())
    print(f"\nfuzz: {total} cases, {len(kinds)} kinds of mutation; outcomes (expected, got): {dict(counts)}")
    assert total >= 300
    assert counts[("ok", "loaded")] > 20 and counts[("error", "refused")] > 150


def test_mask_encodings_are_read_right_or_refused_by_name():
    m = np.zeros((32, 32), bool)
    m[10:20, 8:24] = True
    for values, mode in [(m * 255, None), (m * 1, None), (m * 65535, None), (m * 1, None)]:
        im = Image.fromarray(values.astype(np.uint16 if values.max() > 255 else np.uint8), mode=mode)
        assert np.array_equal(decode_mask(im, "m.png"), m)
    soft = np.where(m, 180, 30).astype(np.uint8)
    soft[10, 8] = 128  # just above half scale
    assert np.array_equal(decode_mask(Image.fromarray(soft), "m.png"), m)
    for bad, why in [((~m) * 255, "inverted"), (m * 2, "neither 0/1"), (m * 100, "neither 0/1")]:
        with pytest.raises(DatasetError, match=f"m.png: .*{why}"):
            decode_mask(Image.fromarray(bad.astype(np.uint8)), "m.png")


# ---------------------------------------------------------------- permissions and atomic writes
def test_writes_follow_the_umask_and_keep_an_existing_mode(tmp_path):
    old = os.umask(0o027)
    try:
        path = tmp_path / "a.txt"
        atomic_write_text(path, "one")
        assert path.stat().st_mode & 0o777 == 0o640  # as open() would: 0o666 less the umask
        os.chmod(path, 0o604)
        atomic_write_text(path, "two")
        assert path.stat().st_mode & 0o777 == 0o604 and path.read_text() == "two"  # overwrite keeps it
        cam = Camera(np.eye(4), fx=4.0, fy=4.0, cx=2.0, cy=2.0, width=4, height=4)
        with DatasetWriter(
            tmp_path / "ds", cable_names=["a"], cable_length_range=[[0.1, 0.2]], scene_box=[[-1] * 3, [1] * 3]
        ) as w:
            w.add_frame(
                camera=cam, cable_lengths=[0.15], config=0, split="train", image=np.zeros((4, 4, 3), np.uint8)
            )
        assert (tmp_path / "ds").stat().st_mode & 0o777 == 0o750  # not mkdtemp's 0o700
        assert (tmp_path / "ds" / "images").stat().st_mode & 0o777 == 0o750
        assert (tmp_path / "ds" / "transforms.json").stat().st_mode & 0o777 == 0o640  # not mkstemp's 0o600
        assert (tmp_path / "ds" / "images" / "c000_v00.png").stat().st_mode & 0o777 == 0o640
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "ds"]  # no lock or temporary left
    finally:
        os.umask(old)


# ---------------------------------------------------------------- kill -9: simulate
def test_simulate_killed_its_workers_die_and_the_next_run_tidies_up(tmp_path, caplog):
    out = tmp_path / "ds"
    workers = _run_killed("simulate.render", _simulate, out, 2, watch=True)
    assert workers, "the run had no worker processes"
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in workers), "worker processes outlived their killed parent"
    left = sorted(p.name for p in tmp_path.iterdir())
    assert not out.exists() and any(n.startswith(".ds.") and n.endswith(".tmp") for n in left), left
    with caplog.at_level(logging.WARNING, logger="softnerf"):
        _simulate(out)
    assert "left unfinished by an interrupted run" in caplog.text  # and it says so
    _validate(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_overwrite_killed_at_commit_or_between_the_renames_loses_neither_dataset(tmp_path, caplog):
    out = tmp_path / "ds"
    _simulate(out, seed=0)
    old = transforms_fingerprint(out)
    _run_killed("dataset.commit", _simulate, out, overwrite=True, seed=1)
    assert transforms_fingerprint(out) == old  # the new one was not in place yet: the old is untouched
    _run_killed("dataset.swap", _simulate, out, overwrite=True, seed=1)
    backups = list(tmp_path.glob(".ds.*.old"))
    assert not out.exists() and len(backups) == 1
    with pytest.raises(DatasetError, match="interrupted overwrite"):
        load_dataset(out)  # the reader points at the backup
    with caplog.at_level(logging.WARNING, logger="softnerf"), pytest.raises(FileExistsError):
        _simulate(out, seed=1)  # no --overwrite: the previous dataset is restored, then kept
    assert "restored the previous dataset" in caplog.text and "interrupted run" in caplog.text
    assert transforms_fingerprint(out) == old
    _simulate(out, seed=1, overwrite=True)
    assert transforms_fingerprint(out) != old
    _validate(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def _hold(lock_path: Path) -> None:
    with hold_lock(lock_path, "test"):
        time.sleep(60)


def test_a_dataset_being_written_is_locked(tmp_path):
    out = tmp_path / "ds"
    proc = mp.get_context("fork").Process(target=_hold, args=(out.parent / ".ds.lock",))
    proc.start()
    try:
        deadline = time.monotonic() + 20
        lock = tmp_path / ".ds.lock"
        while time.monotonic() < deadline and not (
            lock.exists() and lock.read_text().strip() == str(proc.pid)
        ):
            time.sleep(0.02)
        with pytest.raises(LockedError, match=f"dataset {out}: in use by another process \\(PID {proc.pid}"):
            _simulate(out)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
    with dataset_lock(out):  # the kernel released it with its holder: the stale file is taken over
        pass


# ---------------------------------------------------------------- kill -9: train
def _train(data: Path, run: Path, iters: int = 12) -> None:
    train_run(data, run, _cfg(iters), device="cpu", progress=False)


@pytest.mark.parametrize(
    "fault, resumes_from",
    [
        ("train.step@6", 4),  # mid-step: after the 6th optimiser step, before its log row
        ("train.log@3", 4),  # mid-log: the row of iteration 6 being appended
        ("train.checkpoint@2", 4),  # mid-checkpoint: prev.pt rotated, the new last.pt not written
        ("write.last.pt@2", 4),  # mid-checkpoint: iteration 8's last.pt written, not yet renamed
    ],
)
def test_train_killed_at_a_step_resumes_to_the_uninterrupted_run(
    mini, reference, tmp_path, caplog, fault, resumes_from
):
    run = tmp_path / "run"
    _run_killed(fault, _train, mini, run)
    state = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    assert state["iteration"] == resumes_from  # the folder is consistent: its last checkpoint is whole
    assert all(i <= 8 for i in _log_iters(run))
    if fault == "train.log@3":  # and a power cut tore the log's last line
        with open(run / "log.csv", "a") as fh:
            fh.write("6,0.41,0.0")
    with caplog.at_level(logging.WARNING, logger="softnerf"):
        resumed = train_run(mini, run, _cfg(), device="cpu", resume=True, progress=False)
    if fault == "write.last.pt@2":
        assert "left unfinished by an interrupted run" in caplog.text
    if fault == "train.log@3":
        assert "torn row" in caplog.text
    assert _log_iters(run) == [2, 4, 6, 8, 10, 12]  # every row once, none torn, none lost
    dataset = load_dataset(mini)
    np.testing.assert_allclose(_sdf(resumed, dataset), _sdf(SelfModel.load(reference), dataset), atol=1e-4)
    assert not [p.name for p in (run / "checkpoints").iterdir() if p.name not in ("last.pt", "prev.pt")]
    assert not (run / ".lock").exists()


@pytest.mark.parametrize("damage", ["truncated", "missing"])
def test_a_damaged_or_missing_last_checkpoint_falls_back_to_the_previous(
    mini, reference, tmp_path, caplog, damage
):
    """--resume with last.pt truncated or gone: it continues from prev.pt, saying so (a truncated one is
    kept aside, so that no save can rotate it over prev.pt), and ends at the uninterrupted run's weights;
    with prev.pt unreadable too, one line naming both."""
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    last, prev = run / "checkpoints" / "last.pt", run / "checkpoints" / "prev.pt"
    if damage == "truncated":
        last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    else:
        last.unlink()
    with caplog.at_level(logging.WARNING, logger="softnerf"):
        resumed = train_run(mini, run, _cfg(), device="cpu", resume=True, progress=False)
    assert f"continuing from {prev} (iteration 8)" in caplog.text
    assert (run / "checkpoints" / "last.pt.unreadable").exists() == (damage == "truncated")
    assert resumed.meta["iterations"] == 12 and _log_iters(run) == [2, 4, 6, 8, 10, 12]
    dataset = load_dataset(mini)
    np.testing.assert_allclose(_sdf(resumed, dataset), _sdf(SelfModel.load(reference), dataset), atol=1e-4)


def test_both_checkpoints_unreadable_is_one_line_naming_both(mini, reference, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    for name in ("last.pt", "prev.pt"):
        path = run / "checkpoints" / name
        path.write_bytes(path.read_bytes()[:100])
    args = ["train", "--data", str(mini), "--out", str(run), "--config", str(run / "config.json")]
    code, err = _cli([*args, "--resume", "--no-progress"], capsys)
    line = _error_line(err, "train")
    assert code == 1 and "last.pt: cannot be read" in line and "prev.pt cannot be read either" in line


class _Planted:
    """A pickle payload: unpickling it calls os.system (here: touch a file)."""

    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


@pytest.mark.parametrize("which", ["last.pt", "prev.pt"])
def test_a_planted_pickle_in_a_checkpoint_is_refused_and_runs_nothing(
    mini, reference, tmp_path, capsys, which
):
    """--resume loads checkpoints weights-only: a checkpoint with a code-running object is one line naming
    the file, and the object never runs (nor in prev.pt, read only for its iteration)."""
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    pwned = tmp_path / "pwned"
    state = torch.load(run / "checkpoints" / which, weights_only=True)
    state["evil"] = _Planted(pwned)
    torch.save(state, run / "checkpoints" / which)
    if which == "prev.pt":  # only consulted when last.pt is unreadable
        last = run / "checkpoints" / "last.pt"
        last.write_bytes(last.read_bytes()[:100])
    args = ["train", "--data", str(mini), "--out", str(run), "--config", str(run / "config.json")]
    code, err = _cli([*args, "--resume", "--no-progress"], capsys)
    assert code == 1 and not pwned.exists()
    line = _error_line(err, "train")
    assert f"{run / 'checkpoints' / which}: holds Python objects" in line and "refused" in line


def test_resume_refuses_another_config_naming_its_first_difference(mini, reference, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    cfg = _cfg()
    cfg.train.lr_mlp, cfg.field.sdf_width = 2e-3, 40
    with pytest.raises(ValueError) as info:
        train_run(mini, run, cfg, device="cpu", resume=True, progress=False)
    message = str(info.value)
    assert message.startswith(f"{run / 'config.json'}: the run was made with another config")
    assert "(field.sdf_width: 32 in the run, 40 now)" in message  # the first in the config's order


def test_resume_refuses_another_dataset_naming_both(mini, reference, tmp_path, caplog):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    record = json.loads((run / "dataset.json").read_text())
    assert record["data"] == str(mini.resolve()) and record["transforms_sha256"] == transforms_fingerprint(
        mini
    )
    other = tmp_path / "other"
    shutil.copytree(mini, other)
    tf = json.loads((other / "transforms.json").read_text())
    tf["frames"] = tf["frames"][:-1]
    (other / "transforms.json").write_text(json.dumps(tf))
    with pytest.raises(ValueError, match="dataset.json") as info:
        train_run(other, run, _cfg(), device="cpu", resume=True, progress=False)
    assert str(other.resolve()) in str(info.value) and str(mini.resolve()) in str(info.value)
    same = tmp_path / "moved"
    shutil.copytree(mini, same)  # the same content elsewhere (a moved dataset): accepted, with a warning
    with caplog.at_level(logging.WARNING, logger="softnerf"):
        train_run(same, run, _cfg(), device="cpu", resume=True, progress=False)
    assert "same transforms.json" in caplog.text
    masks = {str(f.mask_path.relative_to(mini)) for f in load_dataset(mini).frames if f.split == "train"}
    assert masks and set(record["files_sha256"]) >= masks
    mask = next(f.mask_path for f in load_dataset(same).frames if f.split == "train")
    pixels = np.array(Image.open(mask))
    pixels[: pixels.shape[0] // 2] = 0  # a mask edited in place, transforms.json untouched
    Image.fromarray(pixels).save(mask)
    with pytest.raises(ValueError) as info:
        train_run(same, run, _cfg(), device="cpu", resume=True, progress=False)
    assert str(info.value).startswith(f"{run / 'dataset.json'}: {mask.resolve()} has changed since the run")


def test_two_trainings_into_one_folder_the_second_is_refused(mini, tmp_path, capsys):
    run = tmp_path / "run"
    proc = mp.get_context("fork").Process(target=_child, args=("", _train, (mini, run, 10**6), {}))
    proc.start()
    try:
        lock = run / ".lock"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
            lock.exists() and lock.read_text().strip() == str(proc.pid) and (run / "log.csv").exists()
        ):
            time.sleep(0.05)
        assert (run / "log.csv").exists(), "the first training did not start"
        with pytest.raises(LockedError, match=f"PID {proc.pid}"):
            _train(mini, run)
        code, err = _cli(
            [
                "train",
                "--data",
                str(mini),
                "--out",
                str(run),
                "--preset",
                "tiny",
                "--no-progress",
                "--resume",
            ],
            capsys,
        )
        assert code == 1 and f"run folder {run}: in use by another process (PID {proc.pid}" in err
    finally:
        os.kill(proc.pid, signal.SIGKILL)  # kill -9: the lock file stays, with a dead PID in it
        proc.join()
    assert lock.read_text().strip() == str(proc.pid)
    with hold_lock(lock, "run"):  # a stale lock: the kernel released it with its holder
        pass


# ---------------------------------------------------------------- file-system errors through the CLI
def test_train_and_simulate_outputs_that_cannot_be_written_are_one_line(mini, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    ro = tmp_path / "ro"
    ro.mkdir()
    train = ["train", "--data", str(mini), "--preset", "tiny", "--no-progress", "--out"]
    simulate = ["simulate", "--preset", "tiny", "--configs", "2", "--views", "1", "--out"]
    with _read_only(ro):
        cases = [
            (train, afile, "train", f"{afile}: --out exists and is not a folder"),
            (train, afile / "run", "train", f"{afile}: is a file, not a folder"),
            (train, ro / "run", "train", f"{ro / 'run'}: "),  # Permission denied (or EPERM: chattr)
            (train, ro, "train", f"{ro}: cannot write here"),
            (simulate, afile / "ds", "simulate", f"{afile}: is a file, not a folder"),
            (simulate, ro / "ds", "simulate", f"{ro}: cannot write here"),
        ]
        for args, out, command, want in cases:
            code, err = _cli([*args, str(out)], capsys)
            line = _error_line(err, command)
            assert code == 1 and want in line and not line.endswith(": "), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "ro"] and not list(ro.iterdir())


def test_a_truncated_image_stops_training_with_one_line_and_leaves_no_run(mini, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(mini, data)
    frame = next(f for f in load_dataset(data).frames if f.split == "train")
    frame.image_path.write_bytes(frame.image_path.read_bytes()[:60])
    run = tmp_path / "run"
    code, err = _cli(
        ["train", "--data", str(data), "--out", str(run), "--preset", "tiny", "--no-progress"], capsys
    )
    assert code == 1 and f"{frame.image_path}: file_path: cannot read the image" in _error_line(err, "train")
    assert not run.exists()


def test_plan_checks_its_outputs_before_planning(reference, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    with _read_only(ro):
        start = time.perf_counter()
        args = ["plan", "--run", str(reference), "--target-cables", "0.18", "0.19", "0.2", "0.19"]
        code, err = _cli([*args, "--json", str(ro / "plan.json")], capsys)
        assert code == 1 and f"{ro}: cannot write here" in _error_line(err, "plan")
        code, err = _cli([*args, "--json", str(tmp_path)], capsys)  # a folder given as the file
        assert code == 1 and f"{tmp_path}: is a folder" in _error_line(err, "plan")
        assert time.perf_counter() - start < 5  # refused at once, not after planning


def test_plan_and_damage_detect_never_replace_an_output_without_overwrite(mini, reference, tmp_path, capsys):
    """`plan --json FILE` onto an existing file (or with FILE.png, its default figure, existing) and
    `damage detect --out` onto an existing file or a symlink are refused in one line before any work,
    the files untouched; --overwrite replaces them."""
    mine = tmp_path / "mine.json"
    mine.write_text("not a plan")
    picture = tmp_path / "new.png"
    picture.write_text("not a figure")
    link = tmp_path / "link.json"
    link.symlink_to(mine)
    plan = ["plan", "--run", str(reference), "--target-cables", "0.18", "0.19", "0.2", "0.19"]
    detect = ["damage", "detect", "--run", str(reference), "--data", str(mini), "--reference", str(mini)]
    start = time.perf_counter()
    cases = [
        ([*plan, "--json", str(mine)], "plan", f"{mine}: --json exists; pass --overwrite"),
        ([*plan, "--json", str(tmp_path / "new.json")], "plan", f"{picture}: --figure exists; pass"),
        ([*plan, "--json", str(link), "--overwrite"], "plan", f"{link}: is a symbolic link"),
        ([*detect, "--out", str(mine)], "damage", f"{mine}: --out exists; pass --overwrite"),
        ([*detect, "--out", str(link), "--overwrite"], "damage", f"{link}: is a symbolic link"),
        ([*detect, "--out", str(tmp_path)], "damage", f"{tmp_path}: is a folder"),
    ]
    for args, command, want in cases:
        code, err = _cli(args, capsys)
        assert code == 1 and want in _error_line(err, command), err
    assert time.perf_counter() - start < 10  # refused at once, before planning or detection
    assert mine.read_text() == "not a plan" and picture.read_text() == "not a figure" and link.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.json", "mine.json", "new.png"]
    quick = ["--views", "1", "--max-configs", "1", "--downsample", "8", "--mesh-configs", "0"]
    main([*detect, "--out", str(mine), "--overwrite", *quick, "--no-progress", "--device", "cpu"])
    assert "frames" in json.loads(mine.read_text())


# ---------------------------------------------------------------- eval and mesh
@pytest.fixture(scope="module")
def no_meshes(mini, tmp_path_factory) -> Path:
    """The tiny dataset without its ground-truth meshes: evaluation does its 2D metrics only (seconds, not
    the minute the 3D metrics of an undertrained blob take)."""
    root = tmp_path_factory.mktemp("data") / "no_meshes"
    shutil.copytree(mini, root, ignore=shutil.ignore_patterns("meshes"))
    return root


def _eval(run: Path, data: Path, out: Path) -> None:
    main(
        [
            "eval",
            "--run",
            str(run),
            "--data",
            str(data),
            "--out",
            str(out),
            "--resolution",
            "24",
            "--views",
            "1",
        ]
    )


def test_eval_killed_midway_keeps_the_previous_output_and_the_next_tidies_up(
    no_meshes, reference, tmp_path, caplog
):
    out = tmp_path / "ev"
    _eval(reference, no_meshes, out)
    before = (out / "metrics.json").read_bytes()
    _run_killed("write.metrics.json", _eval, reference, no_meshes, out)  # at the end, before the rename
    assert (out / "metrics.json").read_bytes() == before  # the previous evaluation, whole
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".ev.") and p.name.endswith(".tmp")]
    with caplog.at_level(logging.WARNING, logger="softnerf"):
        _eval(reference, no_meshes, out)
    assert "left unfinished by an interrupted run" in caplog.text
    assert json.loads((out / "metrics.json").read_text())["per_config"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev"]


def test_eval_and_mesh_bad_outputs_and_inputs_are_one_line_before_any_work(mini, reference, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "mine.txt").write_text("not an evaluation")
    data = tmp_path / "data"
    shutil.copytree(mini, data)
    frame = next(f for f in load_dataset(data).frames if f.split == "test")
    frame.mask_path.write_bytes(frame.mask_path.read_bytes()[:50])
    ev = ["eval", "--run", str(reference), "--resolution", "24", "--views", "1", "--data"]
    mesh = ["mesh", "--run", str(reference), "--cables", "0.18", "0.19", "0.2", "0.19", "--out"]
    with _read_only(ro):
        cases = [
            ([*ev, str(mini), "--out", str(ro / "ev")], "eval", f"{ro}: cannot write here"),
            ([*ev, str(mini), "--out", str(tmp_path / "notes")], "eval", "is not a metrics folder"),
            (
                [*ev, str(data), "--out", str(tmp_path / "ev")],
                "eval",
                f"{frame.mask_path}: mask_path: cannot read",
            ),
            ([*mesh, str(tmp_path)], "mesh", f"{tmp_path}: --out is a folder"),
            ([*mesh, str(ro / "m.ply")], "mesh", f"{ro}: cannot write here"),
        ]
        for args, command, want in cases:
            code, err = _cli(args, capsys)
            assert code == 1 and want in _error_line(err, command), err
    assert not (tmp_path / "ev").exists() and not list(ro.iterdir())  # no partial evaluation folder
    assert [p.name for p in (tmp_path / "notes").iterdir()] == ["mine.txt"]
    # cable lengths outside the model's range: a mesh, with a warning that the model extrapolates
    main([*mesh[:-5], "0.10", "0.19", "0.2", "0.19", "--resolution", "24", "--out", str(tmp_path / "x.ply")])
    err = capsys.readouterr().err
    assert "softnerf: warning: --cables: cable 0 = 0.1000 m is outside the model's training range" in err
    assert "extrapolates" in err


def test_verbosity_flags_set_the_one_handler(capsys):
    log = logging.getLogger("softnerf.test")
    for flags, shown in [(["-q"], False), ([], True), (["-v"], True)]:
        main([*flags, "--version"])
        capsys.readouterr()
        log.warning("a warning")
        log.info("a note")
        err = capsys.readouterr().err
        assert ("softnerf: warning: a warning" in err) == shown and ("a note" in err) == (flags == ["-v"]), (
            err
        )
    handlers = logging.getLogger("softnerf").handlers
    assert len(handlers) == 1
    main(["--version"])  # back to the default level for the tests after this one


def test_threads_zero_takes_the_idle_cores(monkeypatch, tmp_path):
    from softnerf import utils

    stat = tmp_path / "stat"
    stat.write_text(
        "cpu  10 2 30 400 5 1 1 1 0 0\ncpu0 5 1 15 200 2 0 1 0 0 0\ncpu1 5 1 15 200 3 1 0 1 0 0\nintr 1\n"
    )
    assert utils._cpu_times(str(stat)) == (45, 450, 2)  # busy = total - idle - iowait, over cpu0 and cpu1
    assert utils._cpu_times(str(stat), cpus={1}) == (23, 226, 1)  # this process's CPUs only
    assert utils._cpu_times(str(tmp_path / "missing")) is None

    monkeypatch.setattr(utils.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    monkeypatch.setattr(utils.time, "sleep", lambda s: None)
    # /proc/stat sampled twice, 400 jiffies apart on 4 CPUs: `busy` / 100 cores kept busy
    for busy, want in ((0, 4), (120, 3), (260, 1), (400, 1)):
        samples = iter([(1000, 5000, 4), (1000 + busy, 5400, 4)])
        monkeypatch.setattr(utils, "_cpu_times", lambda cpus=None, samples=samples: next(samples))
        assert utils.idle_cores() == want
    # no /proc/stat: the 1-minute load average
    monkeypatch.setattr(utils, "_cpu_times", lambda cpus=None: None)
    for load, want in ((0.0, 4), (1.2, 3), (2.6, 1), (9.0, 1)):
        monkeypatch.setattr(utils.os, "getloadavg", lambda load=load: (load, load, load))
        assert utils.idle_cores() == want
    before = torch.get_num_threads()
    try:
        utils.setup_cpu(0)
        assert torch.get_num_threads() == 1  # load 9 on 4 cores
        utils.setup_cpu(2)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def _train_cli(data: Path, run: Path, resume: bool = False) -> None:
    cfg = run.parent / "cfg.json"
    _cfg().save(cfg)
    main(["train", "--data", str(data), "--out", str(run), "--config", str(cfg), "--device", "cpu",
          "--no-progress", *(["--resume"] if resume else [])])  # fmt: skip


@pytest.mark.parametrize("sig, code", [("TERM", 143), ("INT", 130)])
def test_sigterm_and_ctrl_c_during_train_save_say_how_to_resume_and_resume_exactly(
    mini, reference, tmp_path, sig, code
):
    """The signal arrives inside step 7 (not a checkpoint step): the step finishes, a checkpoint of
    iteration 7 is written, one line says how to go on, exit 143 / 130; --resume ends at the weights of
    the uninterrupted run. The training runs in a fresh interpreter, as a user's would: a forked child
    of this process, which has already used a thread pool, can hang in its first parallel region."""
    run, cfg = tmp_path / "run", tmp_path / "cfg.json"
    _cfg().save(cfg)
    env = {**os.environ, "SOFTNERF_FAULT": f"train.step@7:{sig}", "SOFTNERF_FAULT_ARMED": "test_reliability"}
    argv = ["train", "--data", str(mini), "--out", str(run), "--config", str(cfg), "--device", "cpu"]
    proc = subprocess.run(
        [sys.executable, "-m", "softnerf", *argv, "--no-progress"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == code, proc.stderr[-2000:]
    text = proc.stderr
    assert "Traceback" not in text
    line = [x for x in text.splitlines() if x.startswith("softnerf train:")]
    assert len(line) == 1 and "at iteration 7" in line[0] and "--resume" in line[0], text
    assert torch.load(run / "checkpoints" / "last.pt", weights_only=True)["iteration"] == 7
    assert not (run / ".lock").exists()
    _train_cli(mini, run, resume=True)
    dataset = load_dataset(mini)
    np.testing.assert_allclose(
        _sdf(SelfModel.load(run), dataset), _sdf(SelfModel.load(reference), dataset), atol=1e-4
    )


def test_the_fault_hook_is_dead_unless_a_test_arms_it(monkeypatch, capsys):
    """SOFTNERF_FAULT left exported does nothing without SOFTNERF_FAULT_ARMED; a malformed value, armed,
    is one clear error."""
    from softnerf.utils import fault_point

    monkeypatch.setenv("SOFTNERF_FAULT", "here")
    monkeypatch.delenv("SOFTNERF_FAULT_ARMED", raising=False)
    fault_point("here")  # would SIGKILL this very process if it were armed
    monkeypatch.setenv("SOFTNERF_FAULT", "here@x")
    monkeypatch.setenv("SOFTNERF_FAULT_ARMED", "test")
    with pytest.raises(ValueError, match="SOFTNERF_FAULT: expected NAME"):
        fault_point("here")


@pytest.mark.parametrize("damage", ["missing_key", "wrong_shape", "bare_tensor"])
def test_a_model_whose_weights_do_not_match_its_config_is_one_line(reference, tmp_path, capsys, damage):
    """A model.pt edited by hand, from another version, or a bare tensor: `mesh` says so in one line
    naming the file, with no traceback."""
    ckpt = torch.load(reference / "model.pt", weights_only=True)
    name = next(iter(ckpt["state_dict"]))
    if damage == "missing_key":
        del ckpt["state_dict"][name]
    elif damage == "wrong_shape":
        ckpt["state_dict"][name] = torch.zeros(3, 1, 7)
    else:
        ckpt = torch.zeros(4)
    path = tmp_path / "model.pt"
    torch.save(ckpt, path)
    code, err = _cli(["mesh", "--run", str(path), "--cables", "0.19", "0.19", "0.19", "0.19",
                      "--out", str(tmp_path / "m.ply")], capsys)  # fmt: skip
    assert code == 1
    assert str(path) in _error_line(err, "mesh")
    assert "Traceback" not in err
