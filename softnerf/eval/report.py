"""What a measurement was made on (machine, code version, command line) and how reports print numbers.

Shared by every report that states a result: a number is only worth as much as its record of the
machine, the code and the command that produced it.
"""

from __future__ import annotations

import math
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

SOURCE_ROOT = Path(__file__).resolve().parents[2]  # the checkout this package runs from


def format_value(value: float | None, decimals: int = 3) -> str:
    """A metric as a report prints it: fixed decimals; None / NaN "–" (not measured); inf "inf"."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    v = float(value)
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:.{decimals}f}"


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    """A Markdown table of string cells."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


DIRTY_SUFFIX = "+dirty"


def git_state(root: Path) -> dict[str, Any] | None:
    """The commit checked out at `root` and whether the tree differs from it, or None outside a checkout.

    Returns {"commit": short hash, "dirty": bool, "changes": `git status --porcelain` lines (at most
    20; modified, staged, deleted and untracked files, those of .gitignore excepted), "version":
    "<commit>" or "<commit>+dirty"}. An untracked file counts: it can be imported. When `git status`
    itself fails, the tree is taken as dirty (nothing says it is not)."""
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if commit.returncode != 0:
            return None
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=normal"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    head = commit.stdout.strip()
    if status.returncode != 0:
        changes = [f"git status failed: {status.stderr.strip() or status.returncode}"]
    else:
        changes = [line for line in status.stdout.splitlines() if line.strip()]
    dirty = bool(changes)
    return {
        "commit": head,
        "dirty": dirty,
        "changes": changes[:20],
        "version": head + (DIRTY_SUFFIX if dirty else ""),
    }


def git_version(root: Path) -> str | None:
    """`<commit>`, or `<commit>+dirty` when the tree at `root` has uncommitted changes or untracked
    files (`git_state`); None outside a git checkout."""
    state = git_state(root)
    return None if state is None else state["version"]


def machine_info(device: str = "cpu") -> dict[str, Any]:
    """CPU model and cores, torch threads, library versions, GPU, OS, load, and this code's version:
    "code_version" (`git_version`) and "code" (`git_state`, None outside a checkout)."""
    info: dict[str, Any] = {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "device": str(device),
        "gpu": None,
    }
    code = git_state(SOURCE_ROOT)
    info["code_version"] = None if code is None else code["version"]
    info["code"] = code
    if str(device).startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def command_line() -> str:
    """The command that is running, as typed (best effort)."""
    argv = list(sys.argv)
    if not argv:
        return ""
    head = argv[0]
    if head.endswith("__main__.py"):
        head = "python -m " + Path(head).parent.name
    elif Path(head).name == "softnerf":
        head = "softnerf"
    else:
        try:
            head = "python " + str(Path(head).resolve().relative_to(Path.cwd()))
        except ValueError:
            head = "python " + head
    return " ".join([head, shlex.join(argv[1:])]).strip()


__all__ = [
    "DIRTY_SUFFIX",
    "SOURCE_ROOT",
    "command_line",
    "format_value",
    "git_state",
    "git_version",
    "machine_info",
    "markdown_table",
]
