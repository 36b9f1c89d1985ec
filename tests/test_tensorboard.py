"""`softnerf train --tensorboard`: log.csv's rows also as TensorBoard scalars in RUN/tensorboard/, the
same numbers (a resume included); without the tensorboard package, one error line naming the option."""

from __future__ import annotations

import csv
import shutil
import sys

import pytest

from softnerf.cli import main
from softnerf.config import tiny
from softnerf.data import simulate_dataset
from softnerf.train.trainer import LOG_FIELDS, train_run

pytest.importorskip("tensorboard")  # the `tensorboard` extra (in `dev`: CI has it)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    simulate_dataset(root, preset="tiny", seed=3, progress=False)
    return root


def _csv_rows(run) -> list[dict[str, float]]:
    with open(run / "log.csv") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _board(run) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tensorboard"))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _assert_same(run) -> None:
    rows, board = _csv_rows(run), _board(run)
    assert set(board) == set(LOG_FIELDS) - {"iter"}
    for field in board:
        want = [(int(r["iter"]), r[field]) for r in rows]
        assert [s for s, _ in board[field]] == [s for s, _ in want], field
        assert [v for _, v in board[field]] == pytest.approx([v for _, v in want], rel=1e-6, abs=1e-12)


def test_three_iterations_write_the_rows_of_log_csv(tiny_data, tmp_path, capsys):
    run = tmp_path / "run"
    main(["train", "--data", str(tiny_data), "--out", str(run), "--preset", "tiny", "--train.iters", "3",
          "--train.log-every", "1", "--tensorboard", "--no-progress"])  # fmt: skip
    assert "trained softnerf for 3 iterations" in capsys.readouterr().out
    assert [int(r["iter"]) for r in _csv_rows(run)] == [1, 2, 3]
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    _assert_same(run)
    assert "tensorboard" not in (run / "config.json").read_text()  # a run option, not the model's config


def test_a_resume_drops_the_events_after_its_checkpoint(tiny_data, tmp_path):
    cfg = tiny()
    cfg.train.iters, cfg.train.log_every, cfg.train.checkpoint_every = 3, 1, 2
    run = tmp_path / "run"
    train_run(tiny_data, run, cfg, device="cpu", progress=False, tensorboard=True)
    # killed after logging iteration 3 but before its checkpoint: the last checkpoint is iteration 2's
    shutil.copy(run / "checkpoints" / "prev.pt", run / "checkpoints" / "last.pt")
    (run / "model.pt").unlink()
    cfg.train.iters = 4
    cfg.save(run / "config.json")
    train_run(tiny_data, run, cfg, device="cpu", progress=False, resume=True, tensorboard=True)
    assert [int(r["iter"]) for r in _csv_rows(run)] == [1, 2, 3, 4]
    _assert_same(run)  # iteration 3 once, from the resumed run, as in log.csv


def test_without_the_package_the_error_names_the_option_before_any_work(
    tiny_data, tmp_path, capsys, monkeypatch
):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # `import` of it now fails
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["train", "--data", str(tiny_data), "--out", str(run), "--preset", "tiny", "--train.iters", "3",
              "--tensorboard", "--no-progress"])  # fmt: skip
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("softnerf train: error: --tensorboard: needs the tensorboard package")
    assert "pip install tensorboard" in err
    assert not run.exists()
