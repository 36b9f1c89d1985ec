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


def test_the_package_imports_without_fcntl_and_locking_says_posix_only(tmp_path):
    """Windows has no fcntl: `import softnerf` and the read-only API still work; taking a run or
    dataset lock is one clear error naming the platform requirement."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['fcntl'] = None\n"
        "from softnerf import SelfModel\n"
        "from softnerf.utils import hold_lock\n"
        f"try:\n    hold_lock(__import__('pathlib').Path({str(tmp_path)!r}) / '.lock', 'run')"
        ".__enter__()\n"
        "except OSError as e:\n    print('refused:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-1500:]
    assert "refused:" in out.stdout and "POSIX" in out.stdout
