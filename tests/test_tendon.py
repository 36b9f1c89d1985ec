"""The tendon map (model.tendon) against closed forms and a brute-force oracle: one taut cable, a
slack cable, two opposed cables, the QP's solution against all 2^C active sets, and its gradient."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from softnerf.config import FieldConfig
from softnerf.model.backbone import BackboneWarp
from softnerf.model.tendon import CABLE_COMPLIANCE, TendonMap, nonnegative_qp, solve_active


def _brute_force(Q: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The KKT point of min 1/2 l^T Q l - q^T l, l >= 0, by trying every active set."""
    C = len(q)
    for k in range(C + 1):
        for S in itertools.combinations(range(C), k):
            lam = np.zeros(C)
            if S:
                idx = list(S)
                lam[idx] = np.linalg.solve(Q[np.ix_(idx, idx)], q[idx])
            if (lam >= -1e-10).all() and (Q @ lam - q >= -1e-9).all():
                return lam
    raise AssertionError("no KKT point")


@pytest.mark.parametrize("C", [1, 2, 3, 5, 6])
def test_the_qp_solution_is_the_unique_kkt_point(C):
    rng = np.random.default_rng(C)
    for _ in range(20):
        G = rng.normal(size=(C, C + 2))
        Q = G @ G.T + 0.05 * np.eye(C)
        q = rng.normal(size=(4, C))
        Qt, qt = torch.as_tensor(Q), torch.as_tensor(q)
        lam = solve_active(Qt, qt, nonnegative_qp(Qt, qt)).numpy()
        for row in range(4):
            np.testing.assert_allclose(lam[row], _brute_force(Q, q[row]), atol=1e-8)


def _single_arc(C: int) -> TendonMap:
    m = TendonMap(C, 1).double()
    with torch.no_grad():
        m.unloaded.zero_()
    return m


def test_one_taut_cable_bends_the_arc_towards_itself_by_the_closed_form():
    """One cable, one arc: a . z = d with z = D a lambda gives lambda = d / (a^T D a + tau) and
    kappa = b w lambda u, e = -h w lambda."""
    m = _single_arc(1)
    with torch.no_grad():
        m.lever.copy_(torch.tensor([[0.3, -0.4]]))
    x = torch.tensor([[-0.5]], dtype=torch.float64)
    z = m(x)[0, 0]
    u, w = m.lever[0], torch.nn.functional.softplus(m.raw_reach[0, 0])
    b, h, g = m.log_bend.exp()[0], m.log_axial.exp()[0], m.log_gain.exp()[0]
    d = g * (m.taut_at[0] - x[0, 0])
    lam = d / (w * w * (b * (u @ u) + h) + CABLE_COMPLIANCE)
    torch.testing.assert_close(z[:2], b * w * lam * u)
    torch.testing.assert_close(z[2], -h * w * lam)
    assert float(z[:2].detach() @ u.detach()) > 0  # towards the cable's side


def test_a_slack_cable_leaves_the_unloaded_shape():
    m = _single_arc(2)
    with torch.no_grad():
        m.unloaded.copy_(torch.tensor([[0.1, 0.2, -0.05]]))
    x = torch.tensor([[0.9, 0.8]], dtype=torch.float64)  # both longer than where they become taut
    assert float(m.tensions(x).detach().abs().max()) == 0.0
    torch.testing.assert_close(m(x)[0, 0], m.unloaded[0])


def test_two_opposed_cables_pulled_alike_squash_and_an_antagonist_slackens_only_when_paid_out():
    m = TendonMap(2, 3).double()  # levers at 0 and 180 degrees
    both = m(torch.tensor([[-0.6, -0.6]], dtype=torch.float64))[0]
    torch.testing.assert_close(both[:, :2], torch.zeros(3, 2, dtype=torch.float64), atol=1e-6, rtol=0)
    assert bool((both[:, 2] < 0).all())
    paid_out = torch.tensor([[-0.6, 1.0]], dtype=torch.float64)  # cable 1 given more than the bend needs
    held = torch.tensor([[-0.6, 0.0]], dtype=torch.float64)  # cable 1 at the length where it is just taut
    lam = m.tensions(paid_out)[0]
    assert lam[0] > 0 and lam[1] == 0  # it goes slack
    lam = m.tensions(held)[0]
    assert lam[0] > 0 and lam[1] > 0  # bending towards cable 0 lengthens cable 1's path: it resists
    bend = [float(m(x)[0, :, 0].sum().detach()) for x in (paid_out, held)]
    assert bend[0] > bend[1] > 0  # towards cable 0 (at angle 0), less when the antagonist holds


def test_the_gradient_is_the_qp_solutions_own():
    torch.manual_seed(0)
    m = TendonMap(3, 2).double()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    x = torch.tensor([[-0.7, 0.2, -0.1], [0.3, -0.9, 0.5]], dtype=torch.float64, requires_grad=True)
    assert bool((m.tensions(x) > 0).any())
    names = [n for n, _ in m.named_parameters()]
    values = [p.detach().clone().requires_grad_() for p in m.parameters()]

    def shape(x, *ps):
        return torch.func.functional_call(m, dict(zip(names, ps, strict=True)), (x,))

    assert torch.autograd.gradcheck(shape, (x, *values))


def test_the_warp_takes_the_tendons_or_the_mlp():
    with pytest.raises(ValueError, match="field.backbone_map"):
        FieldConfig(backbone=True, backbone_map="both")
    with pytest.raises(ValueError, match="by an MLP or by tendons"):
        BackboneWarp(None, 4)
    warp = BackboneWarp(None, 4, TendonMap(3, 4))
    rows = warp.kinematics(torch.tensor([[-1.0, 0.0, 1.0]]))
    assert rows.shape == (1, 4 * BackboneWarp.ROW) and bool(torch.isfinite(rows).all())
    assert float(rows.detach().view(4, BackboneWarp.ROW)[:, 12:14].abs().max()) > 0  # it bends


def _placed_warp(seed: int) -> BackboneWarp:
    torch.manual_seed(seed)
    warp = BackboneWarp(None, 4, TendonMap(3, 4))
    warp.place(np.array([-0.8, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 1.6)
    return warp


def test_fitting_to_visual_hulls_finds_the_levers_from_any_start():
    """Hulls made around a known rod's centre lines (its levers rotated 100 degrees and mirrored from
    the start's, so no start is already right): the fitted map puts the tips of settings it never saw
    within a few per cent of the trunk's length, where the unfitted start is far off."""
    from softnerf.model.backbone import fit_tendons_to_hulls

    truth = _placed_warp(0)
    with torch.no_grad():
        phi = np.radians(100.0)
        rot = torch.tensor([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]], dtype=torch.float32)
        truth.tendons.lever.copy_((truth.tendons.lever * torch.tensor([1.0, -1.0])) @ rot.t())
        truth.tendons.log_gain.add_(1.2)  # bends of about a radian
    gen = torch.Generator().manual_seed(1)
    train = torch.rand(12, 3, generator=gen) * 2 - 1
    test = torch.rand(6, 3, generator=gen) * 2 - 1
    with torch.no_grad():
        lines = truth.centerline(train, per_arc=16)
        hulls = [l.repeat(8, 1) + 0.04 * torch.randn(l.shape[0] * 8, 3, generator=gen) for l in lines]
        true_tips = truth.centerline(test)[:, -1]
    fitted = _placed_warp(0)
    with torch.no_grad():
        before = (fitted.centerline(test)[:, -1] - true_tips).norm(dim=1).max()
    fit_tendons_to_hulls(fitted, train, hulls)
    with torch.no_grad():
        after = (fitted.centerline(test)[:, -1] - true_tips).norm(dim=1)
    assert float(before) > 0.3
    assert float(after.max()) < 0.08, after  # 5 % of the length


def test_the_tendon_preset_bends_the_backbone_by_the_rod_alone():
    from softnerf.config import preset
    from softnerf.model.fields import KinematicSDFField

    cfg = preset("tendon")
    assert cfg.preset == "tendon" and cfg.field.backbone and cfg.field.backbone_map == "tendons"
    field = KinematicSDFField(cfg.field, 5)
    assert field.backbone.mlp is None and isinstance(field.backbone.tendons, TendonMap)


def test_a_fresh_training_starts_the_rod_on_the_visual_hulls_near_the_true_tips(tmp_path, monkeypatch):
    """Trainer.init_backbone with the tendon map: one carving of the training masks places the base and
    starts the rod on the hulls; the centre line's tips then lie near the simulator's, much nearer than
    the unfitted rod's (the hull fit skipped)."""
    import softnerf.train.trainer as trainer_module
    from softnerf.config import tiny
    from softnerf.data import load_dataset, simulate_dataset

    root = tmp_path / "tiny"
    simulate_dataset(root, preset="tiny", seed=3, progress=False)
    dataset = load_dataset(root)
    cfg = tiny()
    cfg.field.backbone, cfg.field.backbone_map = True, "tendons"
    frames = {f.config: f for f in dataset.split("train")}
    cables = torch.as_tensor(np.stack([f.cable_lengths for f in frames.values()]), dtype=torch.float32)
    true_tips = np.stack([np.asarray(dataset.config_info(c)["centerline"])[-1] for c in frames])
    length = float(np.linalg.norm(np.diff(dataset.config_info(0)["centerline"], axis=0), axis=1).sum())

    def tip_errors() -> np.ndarray:
        trainer = trainer_module.Trainer(cfg, dataset, out=None, device="cpu", progress=False)
        warp, norm = trainer.net.field.backbone, trainer.net.norm
        with torch.no_grad():
            tips = warp.centerline(norm.cables(cables))[:, -1] * norm.scale + norm.center
        return np.linalg.norm(tips.numpy() - true_tips, axis=1)

    carved = []
    carve = trainer_module.carve_hulls
    monkeypatch.setattr(trainer_module, "carve_hulls", lambda *a, **k: carved.append(1) or carve(*a, **k))
    fitted = tip_errors()
    assert len(carved) == 1
    monkeypatch.setattr(trainer_module, "fit_tendons_to_hulls", lambda *a, **k: 0.0)
    unfitted = tip_errors()
    assert np.median(fitted) < 0.1 * length, (fitted, length)
    assert np.median(fitted) < 0.5 * np.median(unfitted), (fitted, unfitted)


def test_a_tendon_map_saved_with_gravity_off_loads_without_its_unused_weights():
    """Models trained while gravity was an option hold a `sag` parameter, all zeros and unused with
    gravity off: they load, and map the cables as before."""
    fresh = TendonMap(3, 4)
    state = {**fresh.state_dict(), "sag": torch.zeros(4)}
    loaded = TendonMap(3, 4)
    loaded.load_state_dict(state)
    x = torch.tensor([[-0.5, 0.2, 0.9]])
    with torch.no_grad():
        assert torch.equal(loaded(x), fresh(x))
