"""The optional TensorBoard log of a run (`softnerf train --tensorboard`): every row of RUN/log.csv is
also written, field by field, as scalars to RUN/tensorboard/ (tag = the log.csv column, step = its
`iter`): the trainer's `last_log_row`, the dict it has just appended to log.csv.

The `tensorboard` package is an extra, not a dependency (`pip install tensorboard`, or the package's
`tensorboard` extra): it is imported only when the option is on, and its absence is one error line
naming the option, before any work.
"""

from __future__ import annotations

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


class TensorBoardLog:
    """A trainer callback (`Trainer.callbacks`, called after each log.csv row): that row as scalars in
    RUN/tensorboard/. On a resume from iteration `start`, the events of steps after it (done again)
    are dropped, as log.csv drops its rows after the checkpoint."""

    def __init__(self, run: Path, start: int = 0):
        writer_class = summary_writer_class()
        self.writer = writer_class(log_dir=str(Path(run) / FOLDER), purge_step=start + 1 if start else None)

    def __call__(self, trainer: Any) -> None:
        row = trainer.last_log_row
        step = int(row["iter"])
        for key, value in row.items():
            if key != "iter":
                self.writer.add_scalar(key, value, step)
        self.writer.flush()  # a killed run keeps its rows up to the last one, as log.csv does

    def close(self) -> None:
        self.writer.close()
