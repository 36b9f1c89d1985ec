"""The `softnerf` command.

Each subcommand is a typed function in the module of the stage it belongs to: its signature (through
tyro) is the command line, or, for commands over the whole config tree (`train`), it parses its own
arguments with tyro. Only the chosen command's module is imported, so `softnerf --help` and light
commands start fast.
"""

from __future__ import annotations

import importlib
import sys

import tyro

from softnerf import __version__

# name -> ("module:function", one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("softnerf.data.commands:simulate", "simulate the trunk and write a multi-view dataset"),
    "train": ("softnerf.train.commands:train", "train a self-model (SoftNeRF or TRBST) on a dataset"),
    "eval": ("softnerf.eval.commands:evaluate", "3D and 2D metrics of a trained model on a split"),
    "mesh": ("softnerf.eval.commands:mesh", "export the predicted mesh for given cable lengths"),
    "render": ("softnerf.eval.commands:render", "render the model for given cable lengths and a camera"),
    "plan": ("softnerf.experiments.planning_benchmark:plan_command", "3D-aware motion planning: cable lengths for a target shape"),
    "damage": ("softnerf.experiments.damage_scenario:damage_command", "damage detection and recovery"),
    "import-video": ("softnerf.data.real.commands:import_video", "videos/photos of a real robot -> dataset"),
    "capture": ("softnerf.data.real.commands:simulate_capture", "simulate a hand-held video capture"),
    "bench": ("softnerf.experiments.commands:bench", "reproduction benchmarks (Table II / Fig. 4)"),
    "demo": ("softnerf.experiments.demo:demo", "the quick-start job: small dataset, short training, report"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: softnerf COMMAND [options]   (softnerf COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<{width}}  {doc}" for name, (_, doc) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return
    if argv[0] == "--version":
        print(f"softnerf {__version__}")
        return
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"softnerf: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        raise SystemExit(2)
    target, _ = COMMANDS[name]
    module_name, func_name = target.split(":")
    try:
        func = getattr(importlib.import_module(module_name), func_name)
    except (ImportError, AttributeError) as exc:
        print(f"softnerf {name}: not available in this installation ({exc})", file=sys.stderr)
        raise SystemExit(2) from exc
    try:
        if getattr(func, "parses_own_args", False):
            func(rest, prog=f"softnerf {name}")
        else:
            tyro.cli(func, args=rest, prog=f"softnerf {name}")
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        # Bad input: a clear one-line message (file and field named by the raiser), no traceback.
        print(f"softnerf {name}: error: {exc}", file=sys.stderr)
        raise SystemExit(1) from exc


if __name__ == "__main__":
    main()
