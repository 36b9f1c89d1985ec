"""The `softnerf` command's global flags: -v / -q / --no-progress before or after the command, and
progress bars drawn only on a terminal."""

from __future__ import annotations

import logging
import os

import pytest

from softnerf.cli import main


@pytest.mark.parametrize("where", ["before", "after"])
def test_quiet_works_before_and_after_the_command(where, capsys, monkeypatch):
    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    args = ["capture-plan", "--settings", "3"]
    main(["-q", *args] if where == "before" else [*args, "-q"])
    assert capsys.readouterr().out.count("\n") == 4  # header + 3 settings: -q reached no option parser
    assert logging.getLogger("softnerf").level == logging.ERROR
    assert os.environ["TQDM_DISABLE"] == "1"
    main(["capture-plan", "--settings", "2", "-v"])
    assert logging.getLogger("softnerf").level == logging.INFO


def test_no_progress_bars_off_a_terminal(capsys, monkeypatch):
    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    main(["capture-plan", "--settings", "2", "--no-progress"])
    assert os.environ["TQDM_DISABLE"] == "1"
    monkeypatch.delenv("TQDM_DISABLE")
    main(["capture-plan", "--settings", "2"])  # pytest's captured stderr is not a terminal
    assert os.environ["TQDM_DISABLE"] == "1"
