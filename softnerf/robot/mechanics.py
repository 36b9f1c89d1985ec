"""Static equilibrium of the cable-driven trunk: a discrete elastic rod, solved by minimising the
total potential energy of rod and cables.

Unknowns q: per joint two bending angles and one twist angle (the rotation vector phi_j between
consecutive link frames, R_j = R_{j-1} exp(phi_j)) and per link one axial strain (`rod.py` gives
the stiffnesses of the local cross-section, `chain.py` the kinematics and exact derivatives):

    Pi(q) = sum_j 1/2 k_bend,j (phi_j1^2 + phi_j2^2) + 1/2 k_twist,j phi_j3^2      (bending, twist)
          + sum_j U_axial,j(strain_j)                                               (compression)
          + g sum_j m_j z(com_j)                                                    (gravity)

Each cable is a polyline through eyelets on every link (fixed at the clamp end, one at each link's
midpoint at the local cable radius, the anchor on the tip face). Cables only pull, and stretch a
little (stiffness k, `TrunkSpec.cable_stiffness`):

    minimise  Pi(q) + sum_i k/2 max(0, length_i(q) - commanded_i)^2,
    tension_i = k max(0, length_i - commanded_i) >= 0,

so a slack cable carries exactly nothing and a taut one ends tension/k (a fraction of a mm) past
its command. This is the KKT problem "length_i <= commanded_i, tension_i >= 0" with the cable
compliance as regulariser: it keeps the tensions unique when the cables' constraints are
dependent (symmetric pulls). Newton steps on the exact piecewise-quadratic model (which cables are
taut is found by enumeration), exact Hessians, Armijo line search, and negative-curvature steps
where an equilibrium is unstable (compressed by all cables, the trunk can buckle).

The axial law is the uniaxial neo-Hookean one applied to a bar of the link's thinnest section with
the link's compliance (length L_e): U = k_a L_e^2 / 3 (lam^2 / 2 + 1 / lam - 3 / 2), lam = 1 + dl / L_e:
linear (k_a = 1 / int ds / EA) for small strains and stiffening as a neck is squashed.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import multiprocessing as mp
import os
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike
from tqdm import tqdm

from softnerf.robot.chain import BASE_FRAME, MAX_JOINT_ANGLE, Chain, exp_so3
from softnerf.robot.rod import RodModel, build_rod
from softnerf.robot.shape import RobotShape
from softnerf.robot.spec import TrunkSpec
from softnerf.utils import die_with_parent

try:
    from threadpoolctl import ThreadpoolController

    _BLAS: ThreadpoolController | None = ThreadpoolController()
except ImportError:  # optional: without it BLAS may oversubscribe the cores
    _BLAS = None


@dataclass
class SolveResult:
    """Raw solver output."""

    q: np.ndarray  # (N, 4)
    tensions: np.ndarray  # (C,)
    lengths: np.ndarray  # (C,)
    converged: bool
    residual: float  # max |K^-1 grad| of the total potential (rad or strain)
    violation: float  # max(length - commanded, 0) (m): the stretch of the most loaded cable
    iterations: int


class _Problem:
    """Potential, constraints and their exact derivatives for one RodModel."""

    def __init__(self, rod: RodModel) -> None:
        self.rod = rod
        self.chain = Chain(rod)
        self.n = rod.n_dof
        self.n_cables = rod.cable_dirs.shape[0]
        self.k_ang = np.stack([rod.k_bend, rod.k_bend, rod.k_twist], axis=1)  # (N, 3)
        self.k_ax = rod.axial_stiffness
        self.L_e = rod.axial_ref_length
        self.h = rod.h
        self.kdiag = rod.stiffness_diag

    def elastic(self, q: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Elastic energy, gradient and (diagonal) Hessian."""
        q = q.reshape(-1, 4)
        ang = q[:, :3]
        lam = 1.0 + self.h * q[:, 3] / self.L_e
        if np.any(lam <= 0.0):
            return math.inf, np.zeros(self.n), np.ones(self.n)
        kL = self.k_ax * self.L_e
        e = 0.5 * np.sum(self.k_ang * ang**2) + np.sum(kL * self.L_e / 3.0 * (0.5 * lam**2 + 1.0 / lam - 1.5))
        g_ax = kL / 3.0 * (lam - lam**-2) * self.h
        h_ax = self.k_ax / 3.0 * (1.0 + 2.0 * lam**-3) * self.h**2
        grad = np.concatenate([self.k_ang * ang, g_ax[:, None]], axis=1).reshape(-1)
        hdiag = np.concatenate([self.k_ang, h_ax[:, None]], axis=1).reshape(-1)
        return float(e), grad, hdiag

    def values(self, q: np.ndarray) -> tuple[float, np.ndarray]:
        """(total potential, cable lengths)."""
        e_el = self.elastic(q)[0]
        if not math.isfinite(e_el):
            return math.inf, np.full(self.n_cables, math.inf)
        st = self.chain.forward(q)
        return e_el + st.gravity_energy, st.lengths

    def derivatives(self, q: np.ndarray, lam: np.ndarray):
        """Pi, grad Pi, cable lengths, their Jacobian, Hessian of Pi + lam . lengths."""
        st, g_grav, J, W = self.chain.derivatives(q, lam)
        e_el, g_el, h_el = self.elastic(q)
        H = W + np.diag(h_el)
        return e_el + st.gravity_energy, g_el + g_grav, st.lengths, J, H


_BUCKLING_SIDE = np.array([0.0, 1.0, 1.0]) / math.sqrt(2.0)  # preferred tip motion at a pitchfork
_STEP_TOLERANCE = 1e-10  # rad or strain: Newton steps this small are converged
_LOCAL_STEP = 1e-6  # Newton steps this small are taken in full (energy changes are at round-off)


def _newton_step(
    H: np.ndarray,
    g: np.ndarray,
    c: np.ndarray,
    A: np.ndarray,
    k: float,
    kdiag: np.ndarray,
    tip_motion: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Newton step of the piecewise-quadratic model with pull-only elastic cables:

        min_d  m(d) = g'd + 1/2 d'Hd + sum_i k/2 max(0, c_i + A_i d)^2,

    (c_i = length_i - commanded_i). For a guess S of the cables taut after the step, the model is
    the quadratic with Hessian M_S = H + k A_S' A_S; the guess is right when the step leaves every
    cable of S stretched and every other one slack. The few cables allow trying all guesses, nearest
    to the cables taut now first. Returns (step, the tensions the model predicts, whether the model
    had negative curvature): then the step is damped and follows the most negative curvature
    direction (a buckling mode) downhill; `tip_motion(v)` (the tip's displacement along a step v)
    breaks the tie at a symmetric saddle.
    """
    m = len(c)
    now = {i for i in range(m) if c[i] > 0.0}
    subsets = [set(s) for r in range(m + 1) for s in itertools.combinations(range(m), r)]
    subsets.sort(key=lambda s: len(s ^ now))
    tol = 1e-12 * (1.0 + float(np.max(np.abs(c))))
    for S in subsets:
        idx = sorted(S)
        AS = A[idx]
        M = H + k * AS.T @ AS
        try:
            L = scipy.linalg.cho_factor(M, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            continue
        d = scipy.linalg.cho_solve(L, -(g + k * AS.T @ c[idx]), check_finite=False)
        s = c + A @ d
        inside = np.zeros(m, dtype=bool)
        inside[idx] = True
        if np.all(s[inside] >= -tol) and np.all(s[~inside] <= tol):
            return d, k * np.maximum(s, 0.0) * inside, False
    # no convex, consistent model: damped step on the cables taut now, plus negative curvature
    idx = sorted(now)
    AS = A[idx]
    ks = 1.0 / np.sqrt(kdiag)
    Ms = ks[:, None] * (H + k * AS.T @ AS) * ks[None, :]
    w, V = np.linalg.eigh(Ms)
    rhs = -ks * (g + k * AS.T @ c[idx])
    tau = max(0.0, -w[0]) * 1.5 + 1e-9 * max(1.0, abs(w[-1]))
    d = ks * (V @ ((V.T @ rhs) / (w + tau)))
    lam = np.zeros(m)
    lam[idx] = k * np.maximum(c[idx] + A[idx] @ d, 0.0)
    if w[0] >= 0.0:
        return d, lam, False
    v = ks * V[:, 0]
    downhill = float(rhs @ V[:, 0])
    if abs(downhill) > 1e-9 * float(np.linalg.norm(rhs)):
        v = v if downhill > 0.0 else -v  # go downhill
    else:
        # an exactly symmetric saddle (a pitchfork: the trunk buckles to one of two mirror shapes):
        # pick the side by a fixed rule, so that nearby settings buckle the same way
        side = float(tip_motion(v) @ _BUCKLING_SIDE) if tip_motion is not None else 0.0
        if side < 0.0 or (side == 0.0 and v[np.argmax(np.abs(v))] < 0.0):
            v = -v
    v *= 0.05 / float(np.max(np.abs(v.reshape(-1, 4)[:, :3])) + 1e-300)
    return d + v, lam, True


def solve_equilibrium(
    rod: RodModel | _Problem,
    commanded: np.ndarray,
    cable_stiffness: float,
    q0: np.ndarray | None = None,
    tolerance: float = 1e-9,
    max_iterations: int = 80,
) -> SolveResult:
    """Static equilibrium of `rod` for the commanded cable lengths, from q0 (default: the rest shape).

    Minimises the total potential Pi(q) + sum_i k/2 max(0, length_i(q) - commanded_i)^2 (rod plus
    pull-only cables of stiffness k) by Newton steps on the piecewise-quadratic model (`_newton_step`)
    with the exact Hessian and an Armijo line search. Tension_i = k max(0, length_i - commanded_i).
    """
    prob = _Problem(rod) if not isinstance(rod, _Problem) else rod
    n = prob.n
    k = float(cable_stiffness)
    commanded = np.asarray(commanded, dtype=np.float64)
    q = np.zeros(n) if q0 is None else np.asarray(q0, dtype=np.float64).reshape(-1).copy()
    kdiag = prob.kdiag

    def total(e_pi: float, lens: np.ndarray) -> float:
        return e_pi + 0.5 * k * float(np.sum(np.maximum(lens - commanded, 0.0) ** 2))

    def tip_motion(q_now: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        def motion(v: np.ndarray) -> np.ndarray:
            eps = 1e-6 / float(np.max(np.abs(v)))
            plus = prob.chain.forward(q_now + eps * v).nodes[-1]
            return plus - prob.chain.forward(q_now - eps * v).nodes[-1]

        return motion

    e_pi, lens = prob.values(q)
    if not math.isfinite(e_pi):
        raise ValueError("solve_equilibrium: the start configuration is infeasible (a link is crushed)")
    converged = False
    residual = math.inf
    it = 0
    # tensions for the geometric stiffness in the Hessian: those the last Newton model predicted
    # (the penalty's own k * overstretch is far off while a command is still far from reached)
    lam_model = np.zeros(prob.n_cables)
    while it < max_iterations:
        it += 1
        T = k * np.maximum(lens - commanded, 0.0)
        if it > 1 and float(np.max(np.abs(lam_model - T))) < 1e-3 * (1.0 + float(np.max(T))):
            lam_model = T  # near the solution: the exact Hessian
        e_pi, g, lens, A, H = prob.derivatives(q, lam_model)
        grad = g + A.T @ T
        residual = float(np.max(np.abs(grad / kdiag)))
        d, lam_model, unstable = _newton_step(H, g, lens - commanded, A, k, kdiag, tip_motion(q))
        if not unstable and (residual < tolerance or float(np.max(np.abs(d))) < _STEP_TOLERANCE):
            converged = True  # a stable equilibrium (the Newton step is below round-off)
            break
        # limit the largest joint rotation per step
        step = float(np.max(np.abs(d.reshape(-1, 4)[:, :3])))
        alpha = min(1.0, 0.5 / step) if step > 0 else 1.0
        f0 = total(e_pi, lens)
        slope = float(grad @ d)
        if unstable:  # moving along negative curvature lowers the energy at second order
            slope = min(slope, 0.0)
        elif slope >= 0.0:  # not a descent direction (numerically): fall back to a scaled gradient step
            d = -grad / kdiag
            slope = float(grad @ d)
        if not unstable and float(np.max(np.abs(d))) < _LOCAL_STEP:
            q = q + d
            lens = prob.values(q)[1]
            continue
        for _ in range(40):
            q_try = q + alpha * d
            if np.max(np.abs(q_try.reshape(-1, 4)[:, :3])) < MAX_JOINT_ANGLE:
                e_t, lens_t = prob.values(q_try)
                f_t = total(e_t, lens_t)
                if f_t <= f0 + 1e-4 * alpha * slope + 1e-15 * abs(f0) and (not unstable or f_t < f0):
                    break
            alpha *= 0.5
        else:
            break  # no progress possible: report as not converged
        q, lens = q_try, lens_t
    T = k * np.maximum(lens - commanded, 0.0)
    return SolveResult(
        q=q.reshape(-1, 4),
        tensions=T,
        lengths=lens,
        converged=converged,
        residual=residual,
        violation=float(np.max(np.maximum(lens - commanded, 0.0))),
        iterations=it,
    )


# ----- public API ---------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _problem(spec: TrunkSpec) -> _Problem:
    return _Problem(build_rod(spec))


def _check_lengths(spec: TrunkSpec, cable_lengths: ArrayLike) -> np.ndarray:
    arr = np.asarray(cable_lengths, dtype=np.float64)
    if arr.shape != (spec.n_cables,):
        raise ValueError(f"cable_lengths: expected shape ({spec.n_cables},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= spec.clamp_length):
        raise ValueError(f"cable_lengths: must be finite and longer than the clamp, got {arr.tolist()}")
    return arr


def _solve(spec: TrunkSpec, commanded: np.ndarray, q0: np.ndarray | None) -> SolveResult:
    prob = _problem(spec)
    ms = spec.mechanics
    kw = dict(cable_stiffness=spec.cable_stiffness, tolerance=ms.tolerance, max_iterations=ms.max_iterations)
    res = solve_equilibrium(prob, commanded, q0=q0, **kw)
    if res.converged:
        return res
    # continuation from the rest shape: approach the command in stages
    q = None
    slack = spec.rest_cable_lengths() + spec.max_extension
    for t in (0.25, 0.5, 0.75, 1.0):
        res = solve_equilibrium(prob, slack + t * (commanded - slack), q0=q, **kw)
        q = res.q
    return res


def _shape_from_solution(spec: TrunkSpec, res: SolveResult, commanded: np.ndarray) -> RobotShape:
    prob = _problem(spec)
    rod = prob.rod
    st = prob.chain.forward(res.q)
    R, nodes, vec = st.R, st.nodes, st.vec
    half = exp_so3(0.5 * res.q[:, :3])
    prev = np.concatenate([BASE_FRAME[None], R[:-1]])
    joint_frames = prev @ half  # (N, 3, 3) halfway frames at the joints
    s_nodes = rod.s_nodes
    s_prof, _ = spec.profile_breakpoints()
    step = 0.001
    s = np.concatenate([np.linspace(0.0, spec.length, int(np.ceil(spec.length / step)) + 1), s_prof, s_nodes])
    s = np.unique(np.round(s, 10))
    s = s[(s >= 0.0) & (s <= spec.length)]
    K = len(s)
    pts = np.zeros((K, 3))
    frames = np.repeat(BASE_FRAME[None], K, axis=0)
    in_clamp = s < s_nodes[0] - 1e-12
    pts[in_clamp, 0] = s[in_clamp]
    j = np.clip(np.searchsorted(s_nodes, s, side="right") - 1, 0, rod.n_links - 1)
    free = ~in_clamp
    f = (s[free] - s_nodes[j[free]]) / rod.h[j[free]]
    pts[free] = nodes[j[free]] + f[:, None] * vec[j[free]]
    frames[free] = R[j[free]]
    at_joint = free & (np.abs(s - s_nodes[j]) < 1e-9)
    frames[at_joint] = joint_frames[j[at_joint]]
    return RobotShape(
        centerline=pts,
        frames=frames,
        arclength=s,
        radii=spec.outer_radius(s),
        cable_lengths=np.asarray(res.lengths, dtype=np.float64),
        commanded=np.asarray(commanded, dtype=np.float64).copy(),
        tensions=np.maximum(np.asarray(res.tensions, dtype=np.float64), 0.0),
        converged=bool(res.converged),
        residual=float(res.residual),
        violation=float(res.violation),
        iterations=int(res.iterations),
        coordinates=res.q.copy(),
        nodes=nodes,
    )


@contextlib.contextmanager
def _single_thread_blas():
    """The matrices are small: BLAS threads only cost time (a lot when the cores are busy)."""
    if _BLAS is None:
        yield
        return
    with _BLAS.limit(limits=1, user_api="blas"):
        yield


def simulate_shape(
    spec: TrunkSpec, cable_lengths: ArrayLike, warm_start: RobotShape | None = None
) -> RobotShape:
    """Static equilibrium shape of the trunk for the commanded cable lengths (m), one per cable.

    Cables only pull: a cable whose command is longer than the shape needs stays slack (zero tension);
    a taut one ends at its commanded length. `warm_start` (a nearby solution) speeds the solver up.
    """
    commanded = _check_lengths(spec, cable_lengths)
    q0 = None
    if warm_start is not None and warm_start.coordinates.shape == (_problem(spec).rod.n_links, 4):
        q0 = warm_start.coordinates
    with _single_thread_blas():
        return _shape_from_solution(spec, _solve(spec, commanded, q0), commanded)


def _simulate_chunk(
    spec: TrunkSpec, lengths: np.ndarray, warm_start: bool, bar: tqdm | None = None
) -> list[RobotShape]:
    """Shapes of consecutive settings, each warm-started from the previous one if `warm_start`."""
    out: list[RobotShape] = []
    prev: RobotShape | None = None
    for row in lengths:
        prev = simulate_shape(spec, row, warm_start=prev if warm_start else None)
        out.append(prev)
        if bar is not None:
            bar.update(1)
    return out


def simulate_shapes(
    spec: TrunkSpec,
    cable_lengths: ArrayLike,
    workers: int | None = None,
    progress: bool = False,
    warm_start: bool = False,
) -> list[RobotShape]:
    """Equilibrium shapes for a batch of cable settings (B, C), in order.

    Args:
        spec: the trunk.
        cable_lengths: (B, C) commanded cable lengths (m).
        workers: processes; None picks min(2, cores) for batches of 64 or more (a solve takes ~0.05 s
            of CPU, so smaller batches are not worth the processes), 1 runs in this process.
        progress: show a progress bar.
        warm_start: start each solve from the previous solution of the batch (faster for a smooth
            sequence of settings, slower for scattered ones). Off: every shape is solved from the rest
            shape, so it does not depend on its neighbours in the batch.
    """
    arr = np.asarray(cable_lengths, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != spec.n_cables:
        raise ValueError(f"cable_lengths: expected shape (B, {spec.n_cables}), got {arr.shape}")
    for row in arr:
        _check_lengths(spec, row)
    B = len(arr)
    if workers is None:
        workers = min(2, os.cpu_count() or 1) if B >= 64 else 1
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    workers = min(workers, max(B, 1))
    bar = tqdm(total=B, desc="mechanics", unit="config") if progress else None
    try:
        if workers == 1:
            return _simulate_chunk(spec, arr, warm_start, bar)
        # contiguous chunks (for warm starts), small enough to show progress
        n_chunks = min(B, workers * 4)
        chunks = np.array_split(arr, n_chunks)
        ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        results: list[list[RobotShape]] = []
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=die_with_parent, initargs=(os.getpid(),)
        ) as pool:
            for chunk_out in pool.map(_simulate_chunk, [spec] * n_chunks, chunks, [warm_start] * n_chunks):
                results.append(chunk_out)
                if bar is not None:
                    bar.update(len(chunk_out))
        return [s for r in results for s in r]
    finally:
        if bar is not None:
            bar.close()
