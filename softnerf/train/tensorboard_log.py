"""The optional TensorBoard log of a run (`softnerf train --tensorboard`): every row of RUN/log.csv is
also written, field by field, as scalars to RUN/tensorboard/ (tag = the log.csv column, step = its
`iter`), read back from log.csv itself so that the two always agree.

The `tensorboard` package is an extra, not a dependency (`pip install tensorboard`, or the package's
`tensorboard` extra): it is imported only when the option is on, and its absence is one error line
naming the option, before any work.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

OPTION = "--tensorboard"
FOLDER = "tensorboard"  # inside the run folder


def summary_writer_class() -> Any:
    """torch's `SummaryWriter`, or a ValueError naming the option and the pip command to install it."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(
            f"{OPTION}: needs the tensorboard package, which is not installed "
            f"(pip install tensorboard, or pip install 'softnerf[tensorboard]'; {reason})"
        ) from None
    return SummaryWriter


def last_row(path: Path, fields: list[str]) -> dict[str, float] | None:
    """The last whole row of a log.csv with columns `fields` (None if it has none): read from its end."""
    with path.open("rb") as fh:
        size = fh.seek(0, io.SEEK_END)
        window = 4096
        while True:
            start = max(0, size - window)
            fh.seek(start)
            lines = fh.read().decode("utf-8", errors="replace").split("\n")
            # whole lines only: the text after the last line end is torn, the first one cut by the window
            lines = lines[1 if start else 0 : -1]
            if lines or not start:
                break
            window *= 4
    for line in reversed(lines):
        values = next(csv.reader([line]), [])
        if len(values) != len(fields) or values == fields:
            continue
        try:
            return {k: float(v) for k, v in zip(fields, values)}
        except ValueError:  # a foreign line
            continue
    return None


class TensorBoardLog:
    """A trainer callback (`Trainer.callbacks`, called after each log.csv row): that row as scalars in
    RUN/tensorboard/. On a resume from iteration `start`, the events of steps after it (done again)
    are dropped, as log.csv drops its rows after the checkpoint."""

    def __init__(self, run: Path, fields: list[str], start: int = 0):
        writer_class = summary_writer_class()
        self.log_csv = Path(run) / "log.csv"
        self.fields = list(fields)
        self.writer = writer_class(log_dir=str(Path(run) / FOLDER), purge_step=start + 1 if start else None)

    def __call__(self, trainer: Any) -> None:
        row = last_row(self.log_csv, self.fields) if self.log_csv.exists() else None
        if row is None or int(row["iter"]) != int(trainer.iteration):
            return
        step = int(row["iter"])
        for key, value in row.items():
            if key != "iter":
                self.writer.add_scalar(key, value, step)
        self.writer.flush()  # a killed run keeps its rows up to the last one, as log.csv does

    def close(self) -> None:
        self.writer.close()
