"""Small shared helpers, one owner each: atomic writes, JSON, devices, threads and denormals."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call `write(tmp)` on a temporary file next to `path`, then rename it onto `path`.

    A crash leaves either the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text))


def json_ready(value: Any, nonfinite: Literal["null", "raise"] = "null") -> Any:
    """`value` with numpy arrays and scalars turned into Python ones, paths into strings and dict keys
    into strings, recursively. Non-finite floats become None (strict JSON) or raise a ValueError."""
    if isinstance(value, dict):
        return {str(k): json_ready(v, nonfinite) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v, nonfinite) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist(), nonfinite)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        if math.isfinite(value):
            return float(value)
        if nonfinite == "raise":
            raise ValueError(f"cannot write a non-finite number ({value}) to JSON")
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: Path, data: Any, nonfinite: Literal["null", "raise"] = "null") -> None:
    """Write `data` as indented strict JSON, atomically (see `json_ready` for the conversions)."""
    atomic_write_text(Path(path), json.dumps(json_ready(data, nonfinite), indent=2) + "\n")


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """`auto` picks CUDA when it is available, else the CPU."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but CUDA is not available here")
    return torch.device(device)


def setup_cpu(threads: int = 0) -> None:
    """Flush denormals (measured: up to 2.5x faster steps on this CPU) and use all cores."""
    torch.set_flush_denormal(True)
    if threads > 0:
        torch.set_num_threads(threads)


def denormals_flushed() -> bool:
    """Whether the CPU flushes denormals (torch.set_flush_denormal(True), which training sets)."""
    return float(np.array([5e-324])[0] * np.float64(1.0)) == 0.0


@contextmanager
def denormal_mode(flush: bool) -> Iterator[None]:
    """Denormals flushed to zero (`flush`) or kept as IEEE numbers inside the block, the previous mode
    after."""
    before = denormals_flushed()
    if before != flush:
        torch.set_flush_denormal(flush)
    try:
        yield
    finally:
        if before != flush:
            torch.set_flush_denormal(before)


def keep_denormals() -> contextlib.AbstractContextManager[None]:
    """IEEE denormals inside the block: scipy's cKDTree (the 3D metrics) segfaults on the meshes'
    point samples while denormals are flushed."""
    return denormal_mode(False)


def flush_denormals() -> contextlib.AbstractContextManager[None]:
    """Denormals flushed inside the block: a field's forward pass on the CPU is up to 2.5x faster."""
    return denormal_mode(True)


def pick_evenly(items: Iterable[int], n: int) -> list[int]:
    """`n` items evenly spaced over the sorted `items` (all of them if there are fewer)."""
    items = sorted(int(i) for i in items)
    if n >= len(items):
        return items
    idx = np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))
    return [items[i] for i in idx]
