"""Kinematics of the rod's link chain and the exact derivatives of gravity and cable lengths (numpy).

Coordinates q (N, 4) per link j: the rotation vector phi_j of joint j (at node j, the start of link j;
R_j = R_{j-1} exp(phi_j)) and the axial strain of link j. Points attached to link j (centres of
mass, cable eyelets) move with it. With the serial-chain structure the first and second
derivatives are closed-form:

    d p / d phi_{k,a}  = w_{k,a} x (p - x_k),           w_{k,a} = R_k Jr(phi_k) e_a  (world axis)
    d p / d eps_j      = h_j t_j       (points beyond link j; a fraction of it on link j itself)
    d2 p / d phi_{k,a} d phi_{l,b} = w_{k,a} x (w_{l,b} x (p - x_l))        (k < l)
                                   + [k = l] (R_k dJr/dphi_a e_b) x (p - x_k)
    d2 p / d phi_{k,a} d eps_j     = w_{k,a} x (h_j t_j)                     (k <= j)

Jr is the right Jacobian of SO(3): exp(phi + d) = exp(phi) exp(Jr(phi) d) + O(d^2). Summed against
the forces on the points these give the gradient and the Hessian of any function of the points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from softnerf.robot.rod import RodModel

# columns (d1, d2, t) of the base frame: t along +X, d1 along +Y, d2 along +Z
BASE_FRAME = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
MAX_JOINT_ANGLE = 1.4  # rad; the series below are exact to ~1e-10 up to here

_NT = 8  # series terms
# coefficients in x = theta^2, highest power first (np.polyval)
_A = np.array([(-1) ** k / math.factorial(2 * k + 1) for k in range(_NT)])[::-1]  # sin t / t
_B = np.array([(-1) ** k / math.factorial(2 * k + 2) for k in range(_NT)])[::-1]  # (1 - cos t) / t^2
_C = np.array([(-1) ** k / math.factorial(2 * k + 3) for k in range(_NT)])[::-1]  # (t - sin t) / t^3
_dB = np.polyder(_B)
_dC = np.polyder(_C)


def hat(v: np.ndarray) -> np.ndarray:
    """Skew matrices (..., 3, 3) of vectors (..., 3)."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], axis=-1).reshape(*v.shape[:-1], 3, 3)


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """exp(hat(phi)) for phi (..., 3)."""
    x = np.sum(phi * phi, axis=-1)[..., None, None]
    K = hat(phi)
    return np.eye(3) + np.polyval(_A, x) * K + np.polyval(_B, x) * (K @ K)


def right_jacobian(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jr(phi) (N, 3, 3) and its derivative dJr[n, a] = d Jr / d phi_a (N, 3, 3, 3)."""
    x = np.sum(phi * phi, axis=-1)
    K = hat(phi)
    K2 = K @ K
    B, C = np.polyval(_B, x), np.polyval(_C, x)
    dB, dC = np.polyval(_dB, x), np.polyval(_dC, x)
    Jr = np.eye(3) - B[:, None, None] * K + C[:, None, None] * K2
    E = hat(np.eye(3))  # (3, 3, 3): hat(e_a)
    EK = np.einsum("aij,njk->naik", E, K) + np.einsum("nij,ajk->naik", K, E)
    two_phi = 2.0 * phi  # d x / d phi_a
    dJr = (
        -(dB[:, None] * two_phi)[:, :, None, None] * K[:, None]
        - B[:, None, None, None] * E[None]
        + (dC[:, None] * two_phi)[:, :, None, None] * K2[:, None]
        + C[:, None, None, None] * EK
    )
    return Jr, dJr


@dataclass
class ChainState:
    """Forward kinematics of one configuration."""

    R: np.ndarray  # (N, 3, 3) link frames
    nodes: np.ndarray  # (N+1, 3)
    vec: np.ndarray  # (N, 3) link vectors
    coms: np.ndarray  # (N, 3)
    path: np.ndarray  # (C, N+2, 3) cable polylines: clamp eyelet, link midpoints, tip anchor
    seg_len: np.ndarray  # (C, N+1)
    lengths: np.ndarray  # (C,)
    gravity_energy: float


class Chain:
    """Forward kinematics, gravity potential and cable lengths of a RodModel, with exact derivatives."""

    def __init__(self, rod: RodModel) -> None:
        self.rod = rod
        self.N = rod.n_links
        self.C = rod.cable_dirs.shape[0]
        self.x0 = np.array([rod.s_nodes[0], 0.0, 0.0])
        cd = rod.cable_dirs
        self.clamp_eyelet = self.x0 + rod.clamp_cable_radius * (
            cd[:, :1] * BASE_FRAME[:, 0] + cd[:, 1:] * BASE_FRAME[:, 1]
        )
        self.g_force = np.array([0.0, 0.0, rod.gravity])  # d(potential)/d(com) per unit mass
        # eyelet fraction along its link: 0.5 for the midpoints, 1 for the tip anchor
        self.eyelet_link = np.concatenate([np.arange(self.N), [self.N - 1]])
        self.eyelet_frac = np.concatenate([np.full(self.N, 0.5), [1.0]])

    def forward(self, q: np.ndarray) -> ChainState:
        rod = self.rod
        q = q.reshape(self.N, 4)
        rel = exp_so3(q[:, :3])
        R = np.empty((self.N, 3, 3))
        cur = BASE_FRAME
        for j in range(self.N):
            cur = cur @ rel[j]
            R[j] = cur
        vec = R[:, :, 2] * (rod.h * (1.0 + q[:, 3]))[:, None]
        nodes = np.concatenate([self.x0[None], self.x0[None] + np.cumsum(vec, axis=0)])
        coms = nodes[:-1] + rod.com_frac[:, None] * vec
        cd = rod.cable_dirs
        radial = cd[:, None, :1] * R[None, :, :, 0] + cd[:, None, 1:] * R[None, :, :, 1]  # (C, N, 3)
        mids = (nodes[:-1] + 0.5 * vec)[None] + rod.eyelet_radius[None, :, None] * radial
        tip = nodes[-1][None] + rod.tip_cable_radius * radial[:, -1]
        path = np.concatenate([self.clamp_eyelet[:, None], mids, tip[:, None]], axis=1)
        seg_len = np.linalg.norm(np.diff(path, axis=1), axis=-1)
        lengths = rod.clamp_cable_length + seg_len.sum(axis=1)
        e_g = float(rod.gravity * np.sum(rod.mass * coms[:, 2]))
        return ChainState(R, nodes, vec, coms, path, seg_len, lengths, e_g)

    def derivatives(
        self, q: np.ndarray, lam: np.ndarray
    ) -> tuple[ChainState, np.ndarray, np.ndarray, np.ndarray]:
        """State, gradient of gravity (n,), Jacobian of lengths (C, n), Hessian of gravity + lam . lengths."""
        rod, N, C = self.rod, self.N, self.C
        q = q.reshape(N, 4)
        st = self.forward(q)
        Jr, dJr = right_jacobian(q[:, :3])
        Om = st.R @ Jr  # (N, 3, 3) world axes of the joint coordinates
        t = st.R[:, :, 2]
        ht = rod.h[:, None] * t  # (N, 3) d(link vector)/d(strain)
        x = st.nodes

        # --- cable segments, Jacobians of the movable eyelets (C, N+1, 3, N, 4)
        seg = np.diff(st.path, axis=1)
        u = seg / st.seg_len[..., None]
        eye_p = st.path[:, 1:]  # (C, N+1, 3)
        link = self.eyelet_link
        frac = self.eyelet_frac
        mask = (np.arange(N)[None, :] <= link[:, None]).astype(float)  # (N+1, N): joint k moves eyelet
        r = eye_p[:, :, None, :] - x[None, None, :N, :]  # (C, N+1, N, 3)
        Jrot = np.cross(Om.transpose(0, 2, 1)[None, None], r[:, :, :, None, :])  # (C, N+1, N, 3a, 3)
        Jrot *= mask[None, :, :, None, None]
        axial_w = (np.arange(N)[None, :] < link[:, None]).astype(float)
        axial_w[np.arange(N + 1), link] = frac  # (N+1, N)
        Jax = np.broadcast_to(axial_w[None, :, :, None] * ht[None, None], (C, N + 1, N, 3))
        Jeye = np.concatenate([Jrot.transpose(0, 1, 4, 2, 3), Jax.transpose(0, 1, 3, 2)[..., None]], axis=-1)
        Jeye = Jeye.reshape(C, N + 1, 3, 4 * N)
        D = np.concatenate([Jeye[:, :1], np.diff(Jeye, axis=1)], axis=1)  # (C, N+1 segs, 3, n)
        J_len = np.einsum("csx,csxn->cn", u, D)

        # Gauss-Newton part of sum_i lam_i length_i: projected segment Jacobians
        PD = D - u[..., None] * np.einsum("csx,csxn->csn", u, D)[:, :, None, :]
        wts = np.sqrt(np.maximum(lam, 0.0)[:, None] / st.seg_len)  # (C, N+1)
        Z = (wts[..., None, None] * PD).reshape(-1, 4 * N)
        H = Z.T @ Z

        # --- forces on all points: gravity at the coms, lam_i dlength_i/dp at the eyelets
        f_eye = u - np.concatenate([u[:, 1:], np.zeros((C, 1, 3))], axis=1)  # (C, N+1, 3)
        f_eye = np.maximum(lam, 0.0)[:, None, None] * f_eye
        f_com = rod.mass[:, None] * self.g_force[None]  # (N, 3)
        pts = np.concatenate([st.coms, eye_p.reshape(-1, 3)])
        frc = np.concatenate([f_com, f_eye.reshape(-1, 3)])
        plink = np.concatenate([np.arange(N), np.tile(link, C)])
        pfrac = np.concatenate([rod.com_frac, np.tile(frac, C)])
        grad_g = self._gradient(st, Om, ht, st.coms, f_com, np.arange(N), rod.com_frac)

        # --- second-order (geometric) part of the Hessian
        Fl = np.zeros((N, 3))
        np.add.at(Fl, plink, frc)
        Ffr = np.zeros((N, 3))
        np.add.at(Ffr, plink, pfrac[:, None] * frc)
        Ml = np.zeros((N, 3, 3))
        np.add.at(Ml, plink, pts[:, :, None] * frc[:, None, :])
        Fd = np.cumsum(Fl[::-1], axis=0)[::-1]  # forces on links >= l
        Md = np.cumsum(Ml[::-1], axis=0)[::-1]
        xl = x[:N]
        M = Md - xl[:, :, None] * Fd[:, None, :]  # sum (p - x_l) f^T
        Mskew = M - M.transpose(0, 2, 1)  # tau = vee of the skew part: sum r x f
        tau = np.stack([Mskew[:, 1, 2], Mskew[:, 2, 0], Mskew[:, 0, 1]], axis=-1)
        G = M - np.trace(M, axis1=1, axis2=2)[:, None, None] * np.eye(3)
        A = np.concatenate([Fd[1:], np.zeros((1, 3))]) + Ffr  # axial loads
        # rot-rot blocks k <= l: Om_k^T G_l Om_l
        blk = np.einsum("kia,lij,ljb->kalb", Om, G, Om)
        upper = np.triu(np.ones((N, N)), k=1)[:, None, :, None]
        diag = np.einsum("kia,kij,kjb->kab", Om, G, Om)
        diag += np.einsum("ki,kij,kajb->kab", tau, st.R, dJr)
        Hrr = blk * upper
        Hrr = Hrr + Hrr.transpose(2, 3, 0, 1)
        Hrr[np.arange(N), :, np.arange(N), :] = diag
        # rot-axial k <= j: Om_k[:, a] . (h_j t_j x A_j)
        cr = np.cross(ht, A)  # (N, 3)
        Hra = np.einsum("kia,ji->kaj", Om, cr) * np.triu(np.ones((N, N)))[:, None, :]
        H2 = np.zeros((N, 4, N, 4))
        H2[:, :3, :, :3] = Hrr
        H2[:, :3, :, 3] = Hra
        H2[:, 3, :, :3] = Hra.transpose(2, 0, 1)
        H += H2.reshape(4 * N, 4 * N)
        H = 0.5 * (H + H.T)
        return st, grad_g, J_len, H

    def _gradient(self, st, Om, ht, pts, frc, plink, pfrac) -> np.ndarray:
        """sum over points of J_p^T f_p (n,)."""
        N = self.N
        Fl = np.zeros((N, 3))
        np.add.at(Fl, plink, frc)
        Tl = np.zeros((N, 3))
        np.add.at(Tl, plink, np.cross(pts, frc))
        Ffr = np.zeros((N, 3))
        np.add.at(Ffr, plink, pfrac[:, None] * frc)
        Fd = np.cumsum(Fl[::-1], axis=0)[::-1]
        Td = np.cumsum(Tl[::-1], axis=0)[::-1]
        tau = Td - np.cross(st.nodes[:N], Fd)
        A = np.concatenate([Fd[1:], np.zeros((1, 3))]) + Ffr
        g = np.zeros((N, 4))
        g[:, :3] = np.einsum("kia,ki->ka", Om, tau)
        g[:, 3] = np.sum(ht * A, axis=1)
        return g.reshape(-1)
