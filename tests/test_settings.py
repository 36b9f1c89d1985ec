"""Which cable settings to film (softnerf.data.settings), the splits a simulated dataset gets from them,
and `softnerf capture-plan`."""

from __future__ import annotations

import numpy as np
import pytest

from softnerf.cli import main
from softnerf.data.real import read_cables_csv
from softnerf.data.settings import halton_settings, uniform_settings
from softnerf.data.simulate import SimulateConfig, choose_test_configs, dataset_settings
from softnerf.robot import TrunkSpec

BOX3 = np.array([[0.20, 0.22], [0.21, 0.25], [0.19, 0.20]])


def _unit(box, x):
    return (x - box[:, 0]) / (box[:, 1] - box[:, 0])


def test_settings_lie_in_the_range_and_held_out_ones_are_uniform_and_independent():
    train = halton_settings(BOX3, 20, seed=1)
    assert np.all((train >= BOX3[:, 0]) & (train <= BOX3[:, 1]))
    held = _unit(BOX3, uniform_settings(BOX3, 4000, seed=1))
    # uniform: each cable's tenths of the range get a tenth of the draws
    for c in range(3):
        share = np.bincount((held[:, c] * 10).astype(int), minlength=10) / len(held)
        assert np.abs(share - 0.1).max() < 0.02
    assert not np.allclose(uniform_settings(BOX3, 20, seed=1), train)


@pytest.mark.parametrize("bad", [np.array([[0.2, 0.1]]), np.array([0.1, 0.2]), np.array([[0.1, np.nan]])])
def test_a_bad_range_is_refused_naming_the_field(bad):
    with pytest.raises(ValueError, match="cable_length_range"):
        halton_settings(bad, 5)


def test_pool_design_keeps_the_original_draw_and_adds_a_validation_subset():
    lengths, splits = dataset_settings(BOX3, 30, 5, 0, "pool", seed=2)
    assert np.array_equal(lengths, halton_settings(BOX3, 30, seed=2))
    assert [c for c, s in enumerate(splits) if s == "test"] == choose_test_configs(30, 5, seed=2).tolist()
    _, with_val = dataset_settings(BOX3, 30, 5, 3, "pool", seed=2)
    assert with_val.count("val") == 3 and with_val.count("test") == 5
    assert all(a == b for a, b in zip(splits, with_val) if b != "val")  # the test ids do not move


def test_halton_design_holds_out_uniform_settings_drawn_apart_from_the_training_ones():
    lengths, splits = dataset_settings(BOX3, 26, 4, 2, "halton", seed=5)
    assert splits == ["train"] * 20 + ["test"] * 4 + ["val"] * 2
    assert np.array_equal(lengths[:20], halton_settings(BOX3, 20, seed=5))
    assert np.array_equal(lengths[20:], uniform_settings(BOX3, 6, seed=5))


def test_simulate_config_checks_the_splits():
    with pytest.raises(ValueError, match="val_configs"):
        SimulateConfig(out="x", preset="tiny", configs=6, test_configs=2, val_configs=4)
    with pytest.raises(ValueError, match="settings"):
        SimulateConfig(out="x", preset="tiny", settings="corners")


def test_capture_plan_writes_a_cables_csv_the_importer_reads(tmp_path, capsys):
    out = tmp_path / "cables.csv"
    main(["capture-plan", "--settings", "12", "--test", "3", "--out", str(out)])
    table = read_cables_csv(out)
    spec = TrunkSpec()
    assert table.cable_names == spec.cable_names and len(table.names) == 15
    assert table.splits == ["train"] * 12 + ["test"] * 3
    box = np.asarray(spec.cable_length_range)
    assert np.allclose(table.lengths[:12], halton_settings(box, 12), atol=1e-6)
    assert np.allclose(table.lengths[12:], uniform_settings(box, 3), atol=1e-6)
    before = out.read_text()
    with pytest.raises(SystemExit):
        main(["capture-plan", "--settings", "5", "--out", str(out)])
    assert "exists" in capsys.readouterr().err and out.read_text() == before  # nothing lost
