"""Which cable settings to film (softnerf.data.settings), the splits a simulated dataset gets from them,
and `softnerf capture-plan`."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from softnerf.cli import main
from softnerf.data.real import read_cables_csv
from softnerf.data.settings import (
    extreme_settings,
    halton_settings,
    in_hull_share,
    training_settings,
    uniform_settings,
)
from softnerf.data.simulate import SimulateConfig, choose_test_configs, dataset_settings
from softnerf.robot import TrunkSpec

BOX3 = np.array([[0.20, 0.22], [0.21, 0.25], [0.19, 0.20]])


def _unit(box, x):
    return (x - box[:, 0]) / (box[:, 1] - box[:, 0])


def test_extremes_film_every_corner_first_then_fill_the_box():
    x = extreme_settings(BOX3, 20, seed=1)
    u = _unit(BOX3, x)
    corners = {tuple(c) for c in itertools.product((0.0, 1.0), repeat=3)}
    assert {tuple(np.round(r, 12)) for r in u[:8]} == corners
    assert np.allclose(u[0], 1.0)  # the relaxed pose (all cables longest) comes first
    fill = u[8:]
    assert np.all((fill > 0) & (fill < 1))  # the fill is inside, not more corners
    assert len({tuple(r) for r in np.round(u, 9)}) == 20

    # space-filling: the fill keeps its points farther apart than a Halton draw of the same size
    def min_gap(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        return d[np.triu_indices(len(p), 1)].min()

    assert min_gap(u) > min_gap(_unit(BOX3, halton_settings(BOX3, 20, seed=1)))


def test_with_all_corners_filmed_every_new_command_is_an_interpolation():
    queries = _unit(BOX3, uniform_settings(BOX3, 400, seed=3))
    assert in_hull_share(_unit(BOX3, extreme_settings(BOX3, 20)), queries) == 1.0
    assert in_hull_share(_unit(BOX3, halton_settings(BOX3, 20)), queries) < 0.9


def test_many_cables_take_at_most_half_the_budget_in_corners():
    box = np.tile([[0.1, 0.2]], (6, 1))
    u = _unit(box, extreme_settings(box, 20))
    is_corner = np.all((np.abs(u) < 1e-12) | (np.abs(u - 1) < 1e-12), axis=1)
    assert is_corner.sum() == 10 and is_corner[:10].all()
    assert np.allclose(u[0], 1.0)


@pytest.mark.parametrize("bad", [np.array([[0.2, 0.1]]), np.array([0.1, 0.2]), np.array([[0.1, np.nan]])])
def test_a_bad_range_is_refused_naming_the_field(bad):
    with pytest.raises(ValueError, match="cable_length_range"):
        training_settings(bad, 5)


def test_pool_design_keeps_the_original_draw_and_adds_a_validation_subset():
    lengths, splits = dataset_settings(BOX3, 30, 5, 0, "pool", seed=2)
    assert np.array_equal(lengths, halton_settings(BOX3, 30, seed=2))
    assert [c for c, s in enumerate(splits) if s == "test"] == choose_test_configs(30, 5, seed=2).tolist()
    _, with_val = dataset_settings(BOX3, 30, 5, 3, "pool", seed=2)
    assert with_val.count("val") == 3 and with_val.count("test") == 5
    assert all(a == b for a, b in zip(splits, with_val) if b != "val")  # the test ids do not move


def test_designs_are_scored_on_the_same_uniform_held_out_settings():
    a, sa = dataset_settings(BOX3, 26, 4, 2, "halton", seed=5)
    b, sb = dataset_settings(BOX3, 26, 4, 2, "extremes", seed=5)
    assert sa == sb == ["train"] * 20 + ["test"] * 4 + ["val"] * 2
    assert np.array_equal(a[20:], b[20:]) and not np.array_equal(a[:20], b[:20])
    assert np.array_equal(a[20:], uniform_settings(BOX3, 6, seed=5))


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
    assert np.allclose(table.lengths[:12], extreme_settings(box, 12), atol=1e-6)
    before = out.read_text()
    with pytest.raises(SystemExit):
        main(["capture-plan", "--settings", "5", "--out", str(out)])
    assert "exists" in capsys.readouterr().err and out.read_text() == before  # nothing lost
