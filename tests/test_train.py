"""A tiny training end to end on a dataset the test simulates: it learns, it resumes, it refuses bad input."""

import csv
import json
import math

import numpy as np
import pytest
import torch

from softnerf.config import Config, tiny
from softnerf.data import load_dataset, simulate_dataset
from softnerf.model import SelfModel
from softnerf.train.trainer import Trainer, train_run


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    simulate_dataset(root, preset="tiny", seed=3, progress=False)
    return root


def _cfg(iters=400):
    cfg = tiny()
    cfg.train.iters = iters
    return cfg


def _mask_iou(model, dataset, frame):
    pred = model.render(frame.camera, frame.cable_lengths)["mask"] > 0.5
    gt = dataset.load_mask(frame)
    return (pred & gt).sum() / max((pred | gt).sum(), 1)


def _mask_mse(model, dataset, frame):
    pred = model.render(frame.camera, frame.cable_lengths)["mask"]
    return float(((pred - dataset.load_mask(frame)) ** 2).mean())


def test_tiny_training_learns_the_silhouettes(tiny_data, tmp_path):
    dataset = load_dataset(tiny_data)
    frame = dataset.split("train")[0]
    cfg = _cfg()
    torch.manual_seed(0)
    before = SelfModel.create(cfg, dataset.scene_box, dataset.cable_length_range, device="cpu")
    iou_before = _mask_iou(before, dataset, frame)
    model = train_run(tiny_data, tmp_path / "run", cfg, device="cpu", progress=False)
    with open(tmp_path / "run" / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert int(rows[-1]["iter"]) == cfg.train.iters
    mse_before = _mask_mse(before, dataset, frame)
    mse_after = _mask_mse(model, dataset, frame)
    assert mse_after < 0.6 * mse_before, (mse_before, mse_after)
    iou_after = _mask_iou(model, dataset, frame)
    assert iou_after > max(0.3, iou_before + 0.1), (iou_before, iou_after)
    # its mesh overlaps the ground truth: most predicted vertices lie near the true surface
    import trimesh

    gt = trimesh.load(dataset.mesh_path(frame.config))
    mesh = model.mesh(frame.cable_lengths, resolution=64)
    assert len(mesh.faces) > 0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(gt.sample(5000, seed=0) if hasattr(gt, "sample") else gt.vertices).query(mesh.vertices)
    assert np.median(d) < 0.02
    for name in ("config.json", "log.csv", "model.pt", "summary.json", "checkpoints/last.pt"):
        assert (tmp_path / "run" / name).exists(), name


def test_resume_matches_an_uninterrupted_run(tiny_data, tmp_path):
    cfg = _cfg(iters=40)
    full = train_run(tiny_data, tmp_path / "full", cfg, device="cpu", progress=False)
    # the same run killed at 20 iterations (its last checkpoint), then resumed
    dataset = load_dataset(tiny_data)
    cfg_half = _cfg(iters=40)
    cfg_half.train.checkpoint_every = 20
    part = tmp_path / "part"
    part.mkdir()
    cfg_half.save(part / "config.json")
    trainer = Trainer(cfg_half, dataset, out=part, device="cpu", progress=False)
    trainer.train(iters=20)
    (part / "model.pt").unlink()
    resumed = train_run(tiny_data, part, cfg_half, device="cpu", resume=True, progress=False)
    pts = np.random.default_rng(0).uniform(dataset.scene_box[0], dataset.scene_box[1], size=(200, 3))
    c = dataset.frames[0].cable_lengths
    np.testing.assert_allclose(full.sdf(pts, c), resumed.sdf(pts, c), atol=1e-4)
    with open(part / "log.csv") as fh:
        iters = [int(r["iter"]) for r in csv.DictReader(fh)]
    assert iters == sorted(set(iters)) and iters[-1] == 40


def test_bad_input_is_refused_and_nothing_is_overwritten(tiny_data, tmp_path):
    cfg = _cfg(iters=5)
    run = tmp_path / "run"
    train_run(tiny_data, run, cfg, device="cpu", progress=False)
    stamp = (run / "model.pt").stat().st_mtime_ns
    with pytest.raises(FileExistsError, match="--resume"):
        train_run(tiny_data, run, cfg, device="cpu", progress=False)
    other = _cfg(iters=5)
    other.train.lr = 0.5
    with pytest.raises(ValueError, match="train.lr"):
        train_run(tiny_data, run, other, device="cpu", resume=True, progress=False)
    assert (run / "model.pt").stat().st_mtime_ns == stamp
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train_run(tiny_data, tmp_path / "new", cfg, device="cpu", resume=True, progress=False)
    # a model with another cable count cannot continue on this dataset
    dataset = load_dataset(tiny_data)
    three = SelfModel.create(cfg, dataset.scene_box, dataset.cable_length_range[:3], device="cpu")
    with pytest.raises(ValueError, match="cables"):
        Trainer(cfg, dataset, model=three, device="cpu", progress=False)


def test_silhouette_bce_gradients_act_where_they_must():
    from softnerf.model.methods.trbst import silhouette_loss

    pixel = torch.tensor([0.0, 0.5, 1.7, 0.0, 0.5, 1.7], requires_grad=True)
    mask = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    silhouette_loss(pixel, mask, "bce").backward()
    g = pixel.grad
    assert g[0] < 0 and g[1] < 0  # robot rays below 1 are pushed up, even from zero
    assert g[2] == 0  # a robot ray above 1 is left alone
    assert g[3] >= 0 and g[4] > 0 and g[5] > 0  # background rays are pushed down, even above 1
    mse = silhouette_loss(pixel.detach(), mask, "mse")
    assert mse == pytest.approx(float(((pixel.detach() - mask) ** 2).mean()))
    with pytest.raises(ValueError, match="mask_loss"):
        silhouette_loss(pixel, mask, "l1")


def test_cli_exposes_the_config_tree_and_a_saved_config_reproduces_the_run(tiny_data, tmp_path, capsys):
    from softnerf.cli import main
    from softnerf.train.commands import parse

    main(["train", "--data", str(tiny_data), "--out", str(tmp_path / "a"), "--preset", "tiny",
          "--train.iters", "3", "--train.w-mask", "0.2", "--field.hash-grid.n-levels", "3",
          "--train.no-error-guide", "--no-progress"])  # fmt: skip
    saved = Config.load(tmp_path / "a" / "config.json")
    assert saved.train.w_mask == 0.2 and saved.field.hash_grid.n_levels == 3 and saved.preset == "tiny"
    assert not saved.train.error_guide and saved.train.iters == 3
    want = tiny()
    want.train.iters, want.train.w_mask, want.train.error_guide = 3, 0.2, False
    want.field.hash_grid.n_levels = 3
    assert saved.to_dict() == want.to_dict()  # nothing else changed
    # --config starts from the saved file: the same config exactly, and options still apply on top
    again = parse(
        [
            "--data",
            str(tiny_data),
            "--out",
            str(tmp_path / "b"),
            "--config",
            str(tmp_path / "a" / "config.json"),
        ]
    )
    assert again.config.to_dict() == saved.to_dict()
    more = parse(
        ["--data", "d", "--out", "o", "--config", str(tmp_path / "a" / "config.json"), "--train.lr", "0.5"]
    )
    assert more.config.train.lr == 0.5 and more.config.field.hash_grid.n_levels == 3
    with pytest.raises(SystemExit):
        parse(["--help"])
    text = capsys.readouterr().out
    options = ["--train.w-mask", "--field.hash-grid.n-levels", "--render.n-importance", "--trbst.mask-loss"]
    for option in [*options, "--config", "--preset", "--method"]:
        assert option in text
    # a value out of range: a usage error naming the field (exit 2), nothing written
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--data", str(tiny_data), "--out", str(tmp_path / "c"), "--preset", "tiny",
              "--train.iters", "0"])  # fmt: skip
    assert exit_info.value.code == 2
    assert "train.iters: expected an integer >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_silhouette_box_sampler_draws_inside_the_grown_box_only():
    from softnerf.train.samplers import SilhouetteBoxSampler

    masks = torch.zeros(3, 40, 60, dtype=torch.uint8)
    masks[0, 10:20, 30:40] = 1  # a 10 x 10 silhouette: grown by 0.5 * 10 = 5 px on each side
    masks[1, 0:4, 54:60] = 1  # 4 x 6 at the corner (grown by 3): the grown box is clipped to the image
    sampler = SilhouetteBoxSampler(masks, margin=0.5)  # image 2 is empty: the whole frame
    assert sampler.boxes.tolist() == [[25, 5, 45, 25], [51, 0, 60, 7], [0, 0, 60, 40]]
    gen = torch.Generator().manual_seed(0)
    ids = torch.tensor([0, 1, 2, 0])
    idx = sampler.sample(ids, 4000, gen).reshape(4, 4000, 3)
    for k, i in enumerate(ids.tolist()):
        c0, r0, c1, r1 = sampler.boxes[i].tolist()
        cols, rows = idx[k, :, 1], idx[k, :, 2]
        assert (idx[k, :, 0] == i).all()
        assert cols.min() == c0 and cols.max() == c1 - 1 and rows.min() == r0 and rows.max() == r1 - 1
    # uniform inside the box: each of image 0's 20 columns gets about 1/20 of the draws
    counts = torch.bincount(idx[[0, 3], :, 1].reshape(-1) - 25, minlength=20).float()
    assert (counts / counts.sum() - 1 / 20).abs().max() < 0.015


def test_box_rays_leave_uniform_rays_over_the_whole_frame(tiny_data):
    cfg = _cfg(iters=1)
    cfg.train.box_rays = 16
    trainer = Trainer(cfg, load_dataset(tiny_data), device="cpu", progress=False)
    batch_idx = []
    orig = trainer.uniform.sample
    trainer.uniform.sample = lambda ids, n, g, **kw: batch_idx.append(n) or orig(ids, n, g, **kw)
    trainer.sample_batch(0)
    assert batch_idx == [cfg.train.rays_per_image - 16]
    with pytest.raises(ValueError, match="train.box_rays"):
        cfg.train.box_rays = cfg.train.rays_per_image
        cfg.train.__post_init__()


def test_plateau_schedule_cuts_the_rate_as_pytorchs_reduce_on_plateau():
    """PlateauSchedule against torch.optim.lr_scheduler.ReduceLROnPlateau (mode "min", its defaults) on a
    loss sequence with improvements, stalls, sub-threshold gains and repeats."""
    from softnerf.train.trainer import PlateauSchedule

    rng = np.random.default_rng(0)
    tiny_gains = 0.5 * (1 - 1e-5) ** np.arange(8)  # below the 1e-4 relative threshold: no improvement
    steady, noisy = np.full(8, 0.5), 0.5 + rng.uniform(0, 0.1, 20)
    losses = np.concatenate([np.linspace(1.0, 0.5, 10), steady, tiny_gains, noisy, np.linspace(0.49, 0.2, 5),
                             np.full(12, 0.2)])  # fmt: skip
    for factor, patience in ((0.1, 3), (0.5, 0), (0.1, 50)):
        ours = PlateauSchedule(factor, patience)
        param = torch.nn.Parameter(torch.zeros(1))
        opt = torch.optim.SGD([param], lr=1.0)
        ref = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=factor, patience=patience)
        for i, loss in enumerate(losses):
            ours.update(i, float(loss))
            ref.step(float(loss))
            lr = opt.param_groups[0]["lr"]
            if lr > 1e-7:  # below, PyTorch skips changes under its eps (1e-8)
                assert ours.scale == pytest.approx(lr, rel=1e-12), (factor, patience, i)
    assert PlateauSchedule(0.1, 3).update(0, 1.0) is False


def test_a_render_that_is_not_finite_stops_the_step_with_a_named_error(tiny_data, tmp_path):
    """A non-finite render (an overflowed field) is a one-line error naming the iteration and the
    checkpoint that predates it, before any loss or optimiser step sees it."""
    dataset = load_dataset(tiny_data)
    trainer = Trainer(_cfg(iters=4), dataset, out=tmp_path / "run", device="cpu", progress=False)
    render = trainer.net.render_rays

    def broken(*args, **kwargs):
        out = render(*args, **kwargs)
        out.mask = out.mask.clone()
        out.mask[0] = float("nan")
        return out

    before = [p.detach().clone() for p in trainer.net.parameters()]
    trainer.net.render_rays = broken
    with pytest.raises(
        FloatingPointError, match=r"iteration 0: the rendered masks are not finite .*last\.pt"
    ):
        trainer.step()
    assert all(torch.equal(p, q) for p, q in zip(before, trainer.net.parameters()))


def test_early_stop_follows_the_released_rule():
    """EarlyStop against the released trainer's loop, written out: a validation PSNR above the best so far
    resets the count, any other adds one, and the run ends once the count exceeds the patience. A lower
    mask MSE is a higher PSNR, with no threshold: a gain of 1e-9 is a new best."""
    from softnerf.train.trainer import EarlyStop

    rng = np.random.default_rng(1)
    losses = np.concatenate([np.linspace(0.5, 0.1, 6), 0.1 + rng.uniform(0, 0.05, 9), [0.1 - 1e-9],
                             np.full(30, 0.2)])  # fmt: skip
    for patience in (0, 2, 5, 10):
        best_psnr, count, released_end = -math.inf, 0, None
        for i, loss in enumerate(losses):
            psnr = -10 * math.log10(loss)
            if psnr > best_psnr:
                best_psnr, count = psnr, 0
            else:
                count += 1
            if count > patience:
                released_end = i
                break
        ours = EarlyStop(patience)
        ends = [i for i, loss in enumerate(losses) if ours.update(i, float(loss))]
        assert released_end is not None and ends[0] == released_end == ours.stopped_at, patience
    assert EarlyStop(3).update(0, 1.0) is False


def test_early_stop_ends_the_run_and_a_resume_keeps_it_ended(tiny_data, tmp_path):
    """train.early_stop_patience without a plateau schedule: the loss is validated, the run ends at the
    validation that exceeds the patience (logged, checkpointed, saved with the record), and a resume of
    the stopped run trains no further."""
    dataset = load_dataset(tiny_data)
    cfg = _cfg(iters=12)
    t = cfg.train
    t.early_stop_patience, t.validate_every, t.log_every = 1, 2, 3
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    trainer = Trainer(cfg, dataset, out=run, device="cpu", progress=False)
    assert trainer.plateau is None
    trainer.early_stop.best = 0.0  # no loss can beat it: the second validation ends the run
    model = trainer.train()
    assert trainer.iteration == 4 and trainer.stopped() and model.meta["iterations"] == 4
    assert model.meta["validation"]["stopped_at"] == 4 and model.meta["validation"]["lr_cut_at"] == []
    assert [i for i, _ in model.meta["validation"]["loss"]] == [2, 4]
    with (run / "log.csv").open() as fh:  # the last row is the stop's
        assert [int(r["iter"]) for r in csv.DictReader(fh)] == [3, 4]
    again = Trainer(cfg, dataset, out=run, device="cpu", progress=False)
    again.load_checkpoint(run / "checkpoints" / "last.pt")
    assert again.early_stop.state_dict() == trainer.early_stop.state_dict()
    again.train()
    assert again.iteration == 4
    # off by default, and checked
    assert Trainer(_cfg(iters=1), dataset, device="cpu", progress=False).early_stop is None
    with pytest.raises(ValueError, match="train.early_stop_patience"):
        cfg.train.early_stop_patience = -1
        cfg.train.__post_init__()


def test_plateau_schedule_in_training_validates_cuts_and_resumes(tiny_data, tmp_path):
    """train.lr_schedule "plateau": the validation loss is the mask MSE of `validation_pixels` (checked
    against a direct render), the rates are the base rates times the schedule's scale, and a checkpoint
    carries the schedule's state."""
    dataset = load_dataset(tiny_data)
    cfg = _cfg(iters=6)
    t = cfg.train
    t.lr_schedule, t.validate_every, t.plateau_patience, t.warmup_iters = "plateau", 2, 0, 0
    t.validation_images, t.validation_resolution = 2, 16
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    trainer = Trainer(cfg, dataset, out=tmp_path / "run", device="cpu", progress=False)
    pix = trainer.validation_pixels()
    w, h = trainer.data.width, trainer.data.height
    stride = -(-max(w, h) // 16)
    assert pix.shape == (2 * len(range(stride // 2, w, stride)) * len(range(stride // 2, h, stride)), 3)
    assert sorted(set(pix[:, 0].tolist())) == [0, len(trainer.data) - 1]
    # the loss against a direct render of the first image's pixels
    first = pix[pix[:, 0] == 0]
    frame = trainer.data.frames[0]
    mask = trainer.model.render(frame.camera, frame.cable_lengths)["mask"]
    direct = (mask[first[:, 2], first[:, 1]] - trainer.data.mask[0, first[:, 2], first[:, 1]].numpy()) ** 2
    second = pix[pix[:, 0] != 0]
    trainer._validation_pixels = first
    assert trainer.validation_loss() == pytest.approx(float(direct.mean()), abs=2e-3)
    trainer._validation_pixels = torch.cat([first, second])
    # a schedule that has stalled once more than its patience cuts at the next validation
    trainer.plateau.best = 0.0  # no loss can beat it
    trainer.train(iters=2)
    assert trainer.plateau.reductions == [2] and trainer.plateau.scale == pytest.approx(0.1)
    trainer.step()
    assert [g["lr"] for g in trainer.optimizer.param_groups] == pytest.approx(
        [0.1 * g["base_lr"] for g in trainer.optimizer.param_groups]
    )
    trainer.iteration = 2
    trainer.save_checkpoint()
    again = Trainer(cfg, dataset, device="cpu", progress=False)
    again.load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert again.plateau.state_dict() == trainer.plateau.state_dict()
    model = again.train()
    assert model.meta["validation"]["lr_cut_at"][0] == 2
    assert [i for i, _ in model.meta["validation"]["loss"]] == [2, 4, 6]
    with pytest.raises(ValueError, match="train.plateau_factor"):
        cfg.train.plateau_factor = 1.0
        cfg.train.__post_init__()


def test_training_reports_its_error_on_the_validation_settings(tmp_path, capsys):
    """A dataset with a val split (settings held out from training): the training never sees them, and
    the run reports the model's mask error on them beside the training one."""
    from softnerf.cli import main

    data = tmp_path / "d"
    simulate_dataset(data, preset="tiny", seed=3, val_configs=1, settings="halton", progress=False)
    ds = load_dataset(data)
    assert len(ds.configs("val")) == 1 and len(ds.configs("train")) == 3
    run = tmp_path / "r"
    main(
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(run),
            "--preset",
            "tiny",
            "--iters",
            "30",
            "--no-progress",
        ]
    )
    out = capsys.readouterr().out
    summary = json.loads((run / "summary.json").read_text())
    assert "on the 1 validation settings" in out
    assert 0.0 <= summary["val_mask_mse_down"] <= 1.0 and summary["val_images"] == len(ds.split("val"))
    trained_on = {
        tuple(c) for c in Trainer(_cfg(1), ds, device="cpu", progress=False).data.cable_lengths.tolist()
    }
    assert not trained_on & {tuple(np.float32(ds.configs("val")[c]).tolist()) for c in ds.configs("val")}
