"""The `softnerf` command.

Each subcommand is a typed function in the module of the stage it belongs to: its signature (through
tyro) is the command line, or, for commands over the whole config tree (`train`), it parses its own
arguments with tyro. Only the chosen command's module is imported, so `softnerf --help` and light
commands start fast.

Errors: bad input (a ValueError, the field named by the raiser) and every file-system error (OSError:
missing, read-only, a folder where a file goes, a file where a folder goes, a truncated file) is one
line naming the path on stderr and exit status 1, never a traceback. `-v` / `-q`, before or after the
command, set the logging level (INFO / ERROR; WARNING by default) of the one stderr handler of the
`softnerf` logger. Progress bars (tqdm) are drawn only on a terminal, and never with `-q` or `--no-progress`.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys

import tyro

from softnerf import __version__

# name -> ("module:function", one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("softnerf.data.commands:simulate", "simulate the trunk and write a multi-view dataset"),
    "export": ("softnerf.data.export:export", "one configuration of a dataset as a nerfstudio scene"),
    "train": ("softnerf.train.commands:train", "train a self-model (SoftNeRF or TRBST) on a dataset"),
    "eval": ("softnerf.eval.commands:evaluate", "3D and 2D metrics of a trained model on a split"),
    "mesh": ("softnerf.eval.commands:mesh", "export the predicted mesh for given cable lengths"),
    "render": ("softnerf.eval.commands:render", "render the model for given cable lengths and a camera"),
    "plan": (
        "softnerf.experiments.planning_benchmark:plan_command",
        "3D-aware motion planning: cable lengths for a target shape",
    ),
    "damage": ("softnerf.experiments.damage_scenario:damage_command", "damage detection and recovery"),
    "import-video": ("softnerf.data.real.commands:import_video", "videos/photos of a real robot -> dataset"),
    "capture": ("softnerf.data.real.commands:simulate_capture", "simulate a hand-held video capture"),
    "capture-plan": (
        "softnerf.data.commands:capture_plan",
        "the cable settings to film: corners, then a fill",
    ),
    "bench": ("softnerf.experiments.commands:bench", "reproduction benchmarks (Table II / Fig. 4)"),
    "view": ("softnerf.viewer.commands:view", "interactive 3D viewer of a self-model in the browser (viser)"),
    "demo": ("softnerf.experiments.demo:demo", "the quick-start job: small dataset, short training, report"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        "usage: softnerf [-v | -q] [--no-progress] COMMAND [options]",
        "       (softnerf COMMAND --help for its options)",
        "",
        "  -v, --verbose  also show progress notes (logging level INFO; -vv: DEBUG)",
        "  -q, --quiet    show errors only (no warnings, no progress bars)",
        "  --no-progress  no progress bars (they are drawn only on a terminal anyway)",
        "  (these three may also come after the command)",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {doc}" for name, (_, doc) in COMMANDS.items()]
    return "\n".join(lines)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time (as logging's last-resort handler does)."""

    def __init__(self) -> None:
        super().__init__()

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # the base class sets it; ignore
        pass


def setup_logging(verbosity: int) -> None:
    """One stderr handler on the `softnerf` logger ("softnerf: warning: ..."), its level from -v / -q."""
    level = {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO}.get(verbosity, logging.DEBUG)
    logger = logging.getLogger("softnerf")
    handler = next((h for h in logger.handlers if isinstance(h, _StderrHandler)), None)
    if handler is None:
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("softnerf: %(levelname)s: %(message)s"))
        logger.addHandler(handler)
    logging.addLevelName(logging.WARNING, "warning")
    logging.addLevelName(logging.INFO, "info")
    logging.addLevelName(logging.ERROR, "error")
    logging.addLevelName(logging.DEBUG, "debug")
    logger.setLevel(level)


def error_line(exc: BaseException) -> str:
    """One line for an error: an OSError as 'PATH: reason', anything else its own message."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        where = str(exc.filename) + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
        return f"{where}: {exc.strerror}"
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return "; ".join(lines) if lines else type(exc).__name__


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    verbosity, progress = 0, None
    rest = []
    for i, flag in enumerate(argv):  # -v / -q / --no-progress before or after the command
        if flag == "--":
            rest += argv[i:]
            break
        if flag in ("-v", "-vv", "--verbose"):
            verbosity = max(verbosity, 0) + (2 if flag == "-vv" else 1)
        elif flag in ("-q", "--quiet"):
            verbosity = -1
        elif flag == "--no-progress":
            progress = False
        else:
            rest.append(flag)
    argv = rest
    setup_logging(verbosity)
    if progress is False or verbosity < 0 or not sys.stderr.isatty():
        # tqdm reads its defaults from TQDM_* (here and in worker processes): bars only on a terminal
        os.environ["TQDM_DISABLE"] = "1"
    if progress is False and argv and argv[0] == "train":
        argv.append("--no-progress")  # train also skips its own per-log-row lines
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
    except (ValueError, OSError) as exc:
        # Bad input, or the file system said no: one line naming the file (and field), no traceback.
        print(f"softnerf {name}: error: {error_line(exc)}", file=sys.stderr)
        raise SystemExit(1) from exc
    except KeyboardInterrupt as exc:  # Ctrl-C, or a stop a command handled (utils.Interrupted: it saved)
        message = getattr(exc, "message", "interrupted; what was being written was not kept")
        print(f"softnerf {name}: {message}", file=sys.stderr)
        raise SystemExit(getattr(exc, "exit_code", 130)) from None


if __name__ == "__main__":
    main()
