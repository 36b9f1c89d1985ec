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


def git_version(root: Path) -> str | None:
    """`<commit>` (+ " with local changes") of the source tree at `root`, or None outside a git checkout."""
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
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    dirty = " with local changes" if status.returncode == 0 and status.stdout.strip() else ""
    return commit.stdout.strip() + dirty


def machine_info(device: str = "cpu") -> dict[str, Any]:
    """CPU model and cores, torch threads, library versions, GPU, OS, this code's version, load."""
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
        "code_version": git_version(Path(__file__).resolve().parents[2]),
    }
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


__all__ = ["command_line", "format_value", "git_version", "machine_info", "markdown_table"]
