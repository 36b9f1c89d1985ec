"""`softnerf train`: every field of `Config` is an option, nested as in the config tree."""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from softnerf.config import PRESETS, Config, preset, scale_schedule
from softnerf.train.trainer import train_run


@dataclass
class TrainCommand:
    """Train a self-model on a dataset written by `softnerf simulate` or `softnerf import-video`.

    The config starts from `--preset` (paper: the paper's numbers, for a GPU; fast: a 2-core CPU; tiny:
    tests) or from a saved `--config` file, and any field of it can be set below, e.g.
    `--train.w-mask 0.2 --field.hash-grid.n-levels 12 --method trbst --train.no-error-guide`."""

    data: Path
    """dataset folder (transforms.json, images/, masks/)."""
    out: Path
    """run folder: config.json, log.csv, checkpoints/last.pt, model.pt, summary.json (and tensorboard/)."""
    config_file: Annotated[Path | None, tyro.conf.arg(name="config")] = None
    """start from this saved config (e.g. RUN/config.json) instead of the preset; options still apply."""
    config: Annotated[Config, tyro.conf.arg(name="")] = dataclasses.field(default_factory=Config)
    iters: int | None = None
    """train this many iterations with the whole schedule (warm-up, coarse phase, cos-annealing, level
    activation, error-map refreshes) scaled from the config's; --train.iters changes only the total."""
    device: str = "auto"
    """auto (CUDA when available), cpu or cuda."""
    resume: bool = False
    """continue the run in --out from its last checkpoint (the same config required)."""
    progress: bool = True
    """show a progress bar."""
    tensorboard: bool = False
    """also write log.csv's rows as TensorBoard scalars to OUT/tensorboard/ (needs the tensorboard
    package: pip install tensorboard)."""


def base_config(args: list[str]) -> tuple[Config, Path | None]:
    """The config the options apply to: `--config FILE` if given, else `--preset NAME` (default fast)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", choices=sorted(PRESETS), default="fast")
    pre.add_argument("--config", type=Path, default=None)
    known, _ = pre.parse_known_args(args)
    if known.config is not None:
        return Config.load(known.config), known.config
    return preset(known.preset), None


def parse(args: list[str], prog: str = "softnerf train") -> TrainCommand:
    cfg, config_file = base_config(args)
    default = TrainCommand(data=tyro.MISSING, out=tyro.MISSING, config_file=config_file, config=cfg)  # type: ignore[arg-type]
    return tyro.cli(TrainCommand, args=args, default=default, prog=prog)


def train(args: list[str], prog: str = "softnerf train") -> None:
    cmd = parse(args, prog)
    cfg = cmd.config if cmd.iters is None else scale_schedule(cmd.config, cmd.iters)
    model = train_run(
        cmd.data,
        cmd.out,
        cfg,
        device=cmd.device,
        resume=cmd.resume,
        progress=cmd.progress,
        tensorboard=cmd.tensorboard,
    )
    err = model.meta.get("train_error", {})
    summary_path = Path(cmd.out) / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    val = (
        f", on the {summary['val_settings']} validation settings {summary['val_mask_mse_down']:.4f}"
        if "val_mask_mse_down" in summary
        else ""
    )
    print(
        f"trained {model.method} for {model.meta.get('iterations')} iterations in "
        f"{model.meta.get('train_seconds', 0):.0f} s; mask MSE on training views (1/N res): "
        f"{err.get('mask_mse_down', float('nan')):.4f}{val}; model: {Path(cmd.out) / 'model.pt'}"
    )


train.parses_own_args = True  # type: ignore[attr-defined]
