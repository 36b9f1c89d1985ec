"""The `softnerf` command's global flags: -v / -q / --no-progress before or after the command, and
progress bars drawn only on a terminal."""

from __future__ import annotations

import logging
import os
import stat

import pytest

from softnerf.cli import main
from softnerf.utils import NotRegularFileError, atomic_write_text, check_output_file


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


# ---------------------------------------------------------------- output files
def _special_outputs(tmp_path):
    """An output path of each kind that must never be written through or replaced, and the word the
    refusal uses: a symlink to a file, a dangling symlink, a FIFO and a character device."""
    target = tmp_path / "precious.txt"
    target.write_text("keep")
    link, dangling, fifo = tmp_path / "link.png", tmp_path / "dangling.png", tmp_path / "fifo.png"
    link.symlink_to(target)
    dangling.symlink_to(tmp_path / "nowhere.png")
    os.mkfifo(fifo)
    cases = [(link, "is a symbolic link"), (dangling, "is a symbolic link"), (fifo, "is a FIFO")]
    device = tmp_path / "null.png"  # a device node of our own (never /dev/null: root could replace it)
    try:
        os.mknod(device, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        cases.append((device, "is a character device"))
    except (OSError, AttributeError):  # not root, or no mknod here: the other kinds still run
        pass
    return target, cases


def test_symlink_fifo_or_device_as_an_output_file_is_refused_in_one_line(tmp_path, capsys):
    """The shared checks (`check_writable`, `check_output_file`, and `atomic_write` under them all)
    refuse an output that exists as anything but a regular file, naming it, before any work: a
    symlink was replaced by a file (or, with --overwrite, written through), a FIFO blocked or was
    replaced, and as root `--json /dev/full` would have replaced the device node."""
    target, cases = _special_outputs(tmp_path)
    run = tmp_path / "run"
    run.mkdir()  # render checks --out before it loads the model: no model needed to be refused
    for out, why in cases:
        for args, command in [
            (["render", "--run", str(run), "--cables", "0.19", "--out", str(out)], "render"),
            (["capture-plan", "--settings", "2", "--overwrite", "--out", str(out)], "capture-plan"),
        ]:
            capsys.readouterr()
            with pytest.raises(SystemExit) as info:
                main(args)
            err = capsys.readouterr().err
            lines = [line for line in err.splitlines() if line.startswith(f"softnerf {command}: error:")]
            assert info.value.code == 1 and "Traceback" not in err and len(lines) == 1, err
            assert f"{out}: {why}" in lines[0] and "not a regular file" in lines[0], lines[0]
        with pytest.raises(NotRegularFileError, match=why):
            atomic_write_text(out, "x")
        assert out.is_symlink() or not out.is_file()  # nothing replaced
    assert target.read_text() == "keep"  # nothing written through the link
    made = {"dangling.png", "fifo.png", "link.png", "precious.txt", "run"} | {c[0].name for c in cases}
    assert {p.name for p in tmp_path.iterdir()} == made  # no file left beside them


def test_check_output_file_refuses_an_existing_file_without_overwrite(tmp_path):
    out = tmp_path / "plan.json"
    check_output_file(out)  # a new file: fine
    out.write_text("mine")
    with pytest.raises(FileExistsError, match="--json exists; pass --overwrite"):
        check_output_file(out, flag="--json")
    check_output_file(out, overwrite=True)
    with pytest.raises(IsADirectoryError, match="is a folder; give a file name"):
        check_output_file(tmp_path, overwrite=True, flag="--json")
    assert out.read_text() == "mine"
