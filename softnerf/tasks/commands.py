"""What the task commands (`softnerf plan`, `softnerf damage`) read of a run folder: that it exists,
the dataset it was trained on (RUN/dataset.json) and that dataset's simulated robot."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from softnerf.robot import TrunkSpec


def check_run(run: Path) -> None:
    """Raises FileNotFoundError when the run folder (or model file) does not exist."""
    if not Path(run).exists():
        raise FileNotFoundError(f"{run}: run folder not found")


def robot_spec(run: Path, robot: Path | None = None) -> Any:
    """The simulated robot a run was trained on: `robot` (a robot.json), else a robot.json in the run
    folder (or beside the model file: a shipped model such as models/trunk_fast), else the robot.json
    of the dataset named in RUN/dataset.json; None if none exists."""
    if robot is not None:
        return TrunkSpec.load(robot)
    here = Path(run) if Path(run).is_dir() else Path(run).parent
    if (here / "robot.json").is_file():
        return TrunkSpec.load(here / "robot.json")
    data = run_dataset(run)
    if data is not None and (data / "robot.json").is_file():
        return TrunkSpec.load(data / "robot.json")
    return None


def run_dataset(run: Path) -> Path | None:
    """The dataset a run was trained on (RUN/dataset.json), if it still exists."""
    record = Path(run) / "dataset.json"
    if not record.is_file():
        return None
    try:
        data = Path(json.loads(record.read_text())["data"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{record}: field 'data': unreadable ({exc})") from None
    return data if (data / "transforms.json").is_file() else None
