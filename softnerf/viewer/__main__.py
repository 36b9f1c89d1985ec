"""`python -m softnerf.viewer --run RUN`: the same as `softnerf view`."""

from __future__ import annotations

import sys

import tyro

from softnerf.viewer.commands import view


def main(argv: list[str] | None = None) -> None:
    try:
        tyro.cli(view, args=sys.argv[1:] if argv is None else argv, prog="softnerf view")
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"softnerf view: error: {exc}", file=sys.stderr)
        raise SystemExit(1) from exc


if __name__ == "__main__":
    main()
