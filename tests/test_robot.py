"""The simulated trunk against beam theory and geometry (not against itself)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from softnerf.robot import RobotShape, TrunkSpec, simulate_shape, simulate_shapes, workspace_box
from softnerf.robot.chain import Chain
from softnerf.robot.rod import build_rod
from softnerf.robot.torch_reference import gravity_and_lengths

R_ROD = 0.01  # uniform test rod: radius
R_CABLE = 0.006  # and cable distance from the axis


def _uniform(**kw) -> TrunkSpec:
    return TrunkSpec.uniform_rod(length=0.195, radius=R_ROD, cable_radius=R_CABLE, **kw)


def _slack(spec: TrunkSpec) -> np.ndarray:
    return spec.rest_cable_lengths() + 0.03


def _EI(spec: TrunkSpec) -> float:
    return spec.youngs_modulus * math.pi * R_ROD**4 / 4


# ----- beam theory ---------------------------------------------------------------------------------


def test_uniform_rod_gravity_sag_matches_cantilever_formula() -> None:
    spec = _uniform(density=20.0)  # light: small deflection
    shape = simulate_shape(spec, _slack(spec))
    assert shape.converged
    free = spec.length - spec.clamp_length
    q = spec.density * spec.gravity_accel * math.pi * R_ROD**2
    expected = q * free**4 / (8 * _EI(spec))
    sag = -shape.tip_position[2]
    assert sag == pytest.approx(expected, rel=0.05)
    assert abs(shape.tip_position[1]) < 1e-9
    np.testing.assert_array_equal(shape.tensions, 0.0)


def test_single_cable_gives_constant_curvature_T_r_over_EI() -> None:
    spec = _uniform(gravity=False)
    rest = spec.rest_cable_lengths()
    cmd = _slack(spec)
    cmd[1] = rest[1] - 0.006  # cable1 sits at +Z
    shape = simulate_shape(spec, cmd)
    assert shape.converged
    T = shape.tensions[1]
    assert T > 0 and np.all(shape.tensions[[0, 2, 3]] == 0.0)
    kappa = T * R_CABLE / _EI(spec)
    # circle through the free part of the backbone (in the x-z plane)
    pts = shape.centerline[shape.arclength >= spec.clamp_length]
    assert np.max(np.abs(pts[:, 1])) < 1e-9
    P = pts[:, [0, 2]]
    A = np.c_[2 * P, np.ones(len(P))]
    cx, cz, c0 = np.linalg.lstsq(A, (P**2).sum(1), rcond=None)[0]
    radius = math.sqrt(c0 + cx**2 + cz**2)
    assert 1.0 / radius == pytest.approx(kappa, rel=0.05)
    # near-constant curvature: the points lie on that circle
    assert np.max(np.abs(np.linalg.norm(P - [cx, cz], axis=1) - radius)) < 0.01 * radius
    # the bend is large (not a small-deflection check) and toward the pulled cable (+Z)
    assert math.degrees(shape.bending_angle()) > 25
    assert cz > 0 and shape.tip_position[2] > 0.02


def test_symmetric_pull_shortens_axially_without_lateral_motion() -> None:
    spec = _uniform(gravity=False)
    shape = simulate_shape(spec, spec.rest_cable_lengths() - 0.0005)
    assert shape.converged
    assert np.all(shape.tensions > 0)
    np.testing.assert_allclose(shape.tensions, shape.tensions.mean(), rtol=1e-6)
    assert np.max(np.abs(shape.tip_position[1:])) < 1e-9
    free = spec.length - spec.clamp_length
    expected = shape.tensions.sum() * free / (spec.youngs_modulus * math.pi * R_ROD**2)
    assert spec.length - shape.tip_position[0] == pytest.approx(expected, rel=0.05)


# ----- the trunk ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trunk() -> TrunkSpec:
    return TrunkSpec()


@pytest.fixture(scope="module")
def single_pulls(trunk: TrunkSpec) -> list[RobotShape]:
    """Each cable alone at its maximum contraction, the others at the top of their range."""
    lo, hi = trunk.cable_length_range.T
    cmds = []
    for i in range(4):
        c = hi.copy()
        c[i] = lo[i]
        cmds.append(c)
    return simulate_shapes(trunk, np.stack(cmds), workers=1)


def test_pulled_side_is_the_side_it_bends_to(trunk: TrunkSpec, single_pulls: list[RobotShape]) -> None:
    # cable i sits at angle 90 i degrees in the (d1, d2) = (+Y, +Z) plane at the base
    sides = [np.array([0, 1, 0]), np.array([0, 0, 1]), np.array([0, -1, 0]), np.array([0, 0, -1])]
    for i, (shape, side) in enumerate(zip(single_pulls, sides)):
        assert shape.converged
        assert shape.tip_position @ side > 0.08, i
        assert shape.tensions[i] > 0 and np.all(np.delete(shape.tensions, i) == 0.0)


def test_contraction_range_bends_90_degrees(single_pulls: list[RobotShape]) -> None:
    for shape in single_pulls:
        assert math.degrees(shape.bending_angle()) >= 90.0


def test_rest_sag_is_visible(trunk: TrunkSpec) -> None:
    shape = simulate_shape(trunk, trunk.cable_length_range[:, 1])
    assert np.all(shape.tensions == 0.0)
    assert 0.05 * trunk.length <= -shape.tip_position[2] <= 0.15 * trunk.length


def test_taut_cables_reach_their_length_and_slack_cables_carry_nothing(trunk: TrunkSpec) -> None:
    rest = trunk.rest_cable_lengths()
    cmd = rest + np.array([-0.010, -0.004, 0.012, 0.012])
    shape = simulate_shape(trunk, cmd)
    assert shape.converged
    taut = shape.tensions > 0
    assert taut[0] and taut[1] and not taut[2] and not taut[3]
    assert np.all(np.abs(shape.cable_lengths[taut] - cmd[taut]) < 1e-3)
    assert np.all(shape.cable_lengths[~taut] < cmd[~taut])
    np.testing.assert_array_equal(shape.tensions[~taut], 0.0)
    np.testing.assert_array_equal(shape.commanded, cmd)


def test_antagonistic_pulls_compress_the_trunk(trunk: TrunkSpec) -> None:
    rest = trunk.rest_cable_lengths()
    free = simulate_shape(trunk, trunk.cable_length_range[:, 1])
    pulled = simulate_shape(trunk, rest + np.array([-0.004, 0.012, -0.004, 0.012]))
    assert pulled.tensions[0] > 0 and pulled.tensions[2] > 0
    # cables 0 and 2 oppose each other: the trunk shortens, it does not bend sideways
    path = lambda s: np.sum(np.linalg.norm(np.diff(s.centerline, axis=0), axis=1))
    assert path(free) - path(pulled) > 0.002
    assert abs(pulled.tip_position[1]) < 1e-6


@pytest.mark.filterwarnings(
    "ignore:`torch.jit.script` is deprecated:DeprecationWarning"
)  # torch.func internals
def test_analytic_derivatives_match_autograd(trunk: TrunkSpec) -> None:
    rod = build_rod(trunk)
    chain = Chain(rod)
    f = gravity_and_lengths(rod)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(rod.n_links, 4)) * np.array([0.2, 0.2, 0.1, 0.02])
    lam = np.array([0.7, 1.3, 0.0, 2.0])
    x = torch.from_numpy(q.reshape(-1))
    J = torch.func.jacrev(f)(x).numpy()
    w = torch.from_numpy(np.concatenate([[1.0], lam]))
    H = torch.func.hessian(lambda z: (w * f(z)).sum())(x).numpy()
    st, g_grav, J_len, H_an = chain.derivatives(q, lam)
    np.testing.assert_allclose(st.lengths, f(x).detach().numpy()[1:], rtol=1e-12)
    np.testing.assert_allclose(g_grav, J[0], atol=1e-12 * np.abs(J[0]).max())
    np.testing.assert_allclose(J_len, J[1:], atol=1e-12)
    np.testing.assert_allclose(H_an, H, atol=1e-10 * np.abs(H).max())


# ----- surface ------------------------------------------------------------------------------------


def test_mesh_is_watertight_with_the_profile_volume(trunk: TrunkSpec, single_pulls) -> None:
    spec = TrunkSpec(gravity=False)
    shape = simulate_shape(spec, spec.cable_length_range[:, 1])
    mesh = shape.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent
    # exact integral of pi r(s)^2 over the piecewise-linear profile (taper and V necks)
    s_k, r_k = spec.profile_breakpoints()
    a, b = r_k[:-1], r_k[1:]
    volume = math.pi * np.sum(np.diff(s_k) * (a * a + a * b + b * b) / 3)
    assert mesh.volume == pytest.approx(volume, rel=0.01)
    # radius profile: 13 mm at the base, 5 mm at the tip, 2.5 / 2.0 mm neck cores
    assert shape.radii[0] == pytest.approx(0.013) and shape.radii[-1] == pytest.approx(0.005)
    at = lambda s: shape.radii[np.argmin(np.abs(shape.arclength - s))]
    assert at(0.024) == pytest.approx(0.0025) and at(0.1815) == pytest.approx(0.002)
    # the base face stays at the origin; the bent meshes are closed too
    assert np.allclose(shape.centerline[0], 0.0)
    for s in single_pulls:
        assert s.mesh.is_watertight and s.mesh.volume > 0.95 * volume


def test_frames_are_rotations_with_tangent_third(single_pulls) -> None:
    shape = single_pulls[0]
    F = shape.frames
    np.testing.assert_allclose(F.transpose(0, 2, 1) @ F, np.broadcast_to(np.eye(3), F.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-9)
    d = np.diff(shape.centerline, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.min(np.sum(d * F[1:, :, 2], axis=1)) > 0.95


# ----- damage, ranges, workspace, serialisation ---------------------------------------------------


def test_damaged_two_discs_is_shorter_by_two_discs(trunk: TrunkSpec) -> None:
    bad = trunk.damaged(2)
    # the cut is at the base-side edge of the 2nd neck from the tip (164 mm - 4 mm)
    assert trunk.length - bad.length == pytest.approx(0.195 - (0.164 - 0.004))
    assert len(bad.active_necks()) == 8 and bad.removed_discs == 2
    shape = simulate_shape(bad, bad.cable_length_range[:, 1])
    assert shape.arclength[-1] == pytest.approx(bad.length)
    path = np.sum(np.linalg.norm(np.diff(shape.centerline, axis=0), axis=1))
    assert path == pytest.approx(bad.length, rel=0.01)
    # cables end at the new tip: straight from 10 mm at the base to their radius at 160 mm
    r_tip = 0.010 + (0.0035 - 0.010) * bad.length / 0.195
    np.testing.assert_allclose(bad.rest_cable_lengths(), math.hypot(bad.length, 0.010 - r_tip))
    assert bad.intact() == trunk
    with pytest.raises(ValueError, match="damaged"):
        trunk.damaged(11)


def test_rest_lengths_and_range(trunk: TrunkSpec) -> None:
    rest = trunk.rest_cable_lengths()
    np.testing.assert_allclose(rest, math.hypot(0.195, 0.0065))
    rng = trunk.cable_length_range
    assert rng.shape == (4, 2)
    np.testing.assert_allclose(rng[:, 0], rest - trunk.max_contraction)
    assert np.all(rng[:, 1] >= rest)
    assert trunk.cable_names == ["cable0", "cable1", "cable2", "cable3"]
    # the straight, unloaded trunk has exactly the rest lengths
    st = Chain(build_rod(trunk)).forward(np.zeros((build_rod(trunk).n_links, 4)))
    np.testing.assert_allclose(st.lengths, rest, rtol=1e-12)


def test_workspace_box_contains_random_settings(trunk: TrunkSpec) -> None:
    box = workspace_box(trunk)
    assert box.shape == (2, 3) and np.all(box[1] > box[0])
    np.testing.assert_array_equal(workspace_box(trunk.damaged(2)), box)
    lo, hi = trunk.cable_length_range.T
    cmds = lo + np.random.default_rng(1).random((10, 4)) * (hi - lo)
    for shape in simulate_shapes(trunk, cmds, workers=2):
        pts = shape.surface_points()
        assert np.all(pts >= box[0]) and np.all(pts <= box[1])


def test_batch_matches_single_solves(trunk: TrunkSpec) -> None:
    lo, hi = trunk.cable_length_range.T
    cmds = lo + np.random.default_rng(2).random((3, 4)) * (hi - lo)
    batch = simulate_shapes(trunk, cmds, workers=1)
    for cmd, b in zip(cmds, batch):
        s = simulate_shape(trunk, cmd)
        np.testing.assert_allclose(b.centerline, s.centerline, atol=1e-7)
    with pytest.raises(ValueError, match="cable_lengths"):
        simulate_shapes(trunk, cmds[:, :3])
    with pytest.raises(ValueError, match="cable_lengths"):
        simulate_shape(trunk, [0.19, 0.19, np.nan, 0.19])


def test_robot_json_round_trip_and_errors(tmp_path) -> None:
    spec = TrunkSpec(youngs_modulus=9e6, gravity=False).damaged(1)
    path = spec.save(tmp_path / "robot.json")
    assert TrunkSpec.load(path) == spec
    assert [p.name for p in tmp_path.iterdir()] == ["robot.json"]
    with pytest.raises(FileNotFoundError, match="nope.json"):
        TrunkSpec.load(tmp_path / "nope.json")
    data = json.loads(path.read_text())
    data["youngs_modulus"] = "soft"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"robot\.json.*youngs_modulus"):
        TrunkSpec.load(path)
    data["youngs_modulus"] = 1e6
    data["colour"] = "red"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"robot\.json.*colour"):
        TrunkSpec.load(path)
    del data["colour"]
    data["mechanics"]["max_link_length"] = -1
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"robot\.json.*max_link_length"):
        TrunkSpec.load(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"robot\.json"):
        TrunkSpec.load(path)
