"""`softnerf bench`: reproduction benchmarks; the options are the fields of `Budget`."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from softnerf.experiments.reproduce import BUDGETS, METHODS, Budget, RowName, reproduce
from softnerf.experiments.table2_report import print_summary


@dataclass
class BenchCommand:
    """Reproduction benchmarks. `reproduce`: Table II and Fig. 4: trains TRBST, SoftNeRF without
    error-guided sampling and SoftNeRF on one dataset with one budget, evaluates them on its test
    split and writes OUT/report.md (tables, figures, command, commit, machine, times); `--seeds N` trains
    every row with N seeds and reports mean ± std and the significance of each difference.

    `--budget` (tiny: seconds, for tests; fast: about 30 min on a 2-core CPU; paper: the paper's 100k
    iterations, for a GPU) sets the defaults of every budget option below, e.g.
    `--budget fast --iters 90 --final-views 1`."""

    name: tyro.conf.Positional[Literal["reproduce"]]
    """the benchmark: reproduce."""
    data: Path
    """a simulated dataset folder (`softnerf simulate`), with a test split."""
    out: Path
    """the output folder (new or empty, unless --resume)."""
    budget: Annotated[Budget, tyro.conf.arg(name="")] = BUDGETS["fast"]
    methods: tuple[RowName, ...] = METHODS
    """the rows of Table II to run."""
    seed: int = 0
    """the first seed (train.seed: every row's initialisation and ray sampling)."""
    seeds: int = 1
    """how many seeds every row trains with (seed, seed + 1, ..): the table is the mean ± sample std over
    them, with Welch's t-test of SoftNeRF against each other row; with 2 or more the runs are
    OUT/runs/<row>/seed<k> (one seed: OUT/runs/<row>)."""
    require_clean: bool = False
    """refuse to start when the source tree has uncommitted changes (the report names the commit
    either way, and says so when the tree was not committed)."""
    device: str = "auto"
    """auto (CUDA when available), cpu or cuda."""
    resume: bool = False
    """keep the rows already finished in OUT (same options required), redo the rest."""
    progress: bool = True
    """show progress bars."""


def parse(args: list[str], prog: str = "softnerf bench") -> BenchCommand:
    """The command from its arguments; the budget's options default to those of `--budget NAME`."""
    pre = argparse.ArgumentParser(prog=prog, add_help=False)
    pre.add_argument("--budget", choices=sorted(BUDGETS), default="fast")
    known, _ = pre.parse_known_args(args)
    missing: Any = tyro.MISSING  # data and out stay required
    default = BenchCommand(name="reproduce", data=missing, out=missing, budget=BUDGETS[known.budget])
    return tyro.cli(BenchCommand, args=args, default=default, prog=prog)


def bench(args: list[str], prog: str = "softnerf bench") -> None:
    cmd = parse(args, prog)
    results = reproduce(
        cmd.data,
        cmd.out,
        budget=cmd.budget,
        methods=cmd.methods,
        device=cmd.device,
        seed=cmd.seed,
        seeds=cmd.seeds,
        resume=cmd.resume,
        progress=cmd.progress,
        require_clean=cmd.require_clean,
    )
    print_summary(results)
    print(f"wrote {Path(cmd.out) / 'report.md'} ({results['total_seconds']:.0f} s)")


bench.parses_own_args = True  # type: ignore[attr-defined]
