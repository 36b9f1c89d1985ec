"""Discretisation of the trunk into a discrete elastic rod: rigid links joined by elastic joints.

Node 0 is the end of the clamp, node N the tip; link j (1..N) joins nodes j-1 and j and carries a
material frame R_j = R_{j-1} exp(phi_j). Joint j (at node j-1) has 2 bending angles and 1 twist
angle phi_j, link j one axial strain. Every neck centre is a node, so the thin cores bend where they
are. Stiffness from the local cross-section (circular, radius r(s)):

    joint j:  k_bend = 1 / int ds / (E I(s)),  k_twist = 1 / int ds / (G J(s))
              over [mid of link j-1, mid of link j] (the first from the clamp, the last to the tip),
    link j:   axial compliance C = int ds / (E A(s)) over the link,
    I = pi r^4 / 4,  J = pi r^4 / 2,  A = pi r^2.

The harmonic means are exact for bending and axial loads that are constant over the region.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softnerf.robot.spec import TrunkSpec

_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)


@dataclass(frozen=True)
class RodModel:
    """The numbers of one discretised trunk (numpy, SI units). N links, C cables."""

    s_nodes: np.ndarray  # (N+1,) arclength of the nodes; s_nodes[0] = clamp end, s_nodes[-1] = length
    h: np.ndarray  # (N,) rest length of each link
    k_bend: np.ndarray  # (N,) joint bending stiffness (N m / rad)
    k_twist: np.ndarray  # (N,) joint twist stiffness (N m / rad)
    axial_stiffness: np.ndarray  # (N,) 1 / C of each link (N / m)
    axial_ref_length: np.ndarray  # (N,) length L_e of a bar of the link's thinnest section with compliance C
    mass: np.ndarray  # (N,) link mass (kg)
    com_frac: np.ndarray  # (N,) centre of mass along the link, as a fraction of its length
    eyelet_radius: np.ndarray  # (N,) cable distance from the axis at each link's midpoint
    clamp_cable_radius: float  # cable radius at the clamp end (fixed eyelet)
    tip_cable_radius: float  # cable radius at the tip (cable anchor)
    cable_dirs: np.ndarray  # (C, 2) cos/sin of the cable angles in the (d1, d2) plane
    clamp_cable_length: float  # the straight, fixed part of each cable inside the clamp
    gravity: float  # g (m/s^2), 0 when gravity is off

    @property
    def n_links(self) -> int:
        return int(self.h.shape[0])

    @property
    def n_dof(self) -> int:
        return 4 * self.n_links

    @property
    def stiffness_diag(self) -> np.ndarray:
        """Diagonal of the elastic Hessian at rest; coordinates (phi1, phi2, phi3, strain) per link."""
        k_ax = self.axial_stiffness * self.h**2
        return np.stack([self.k_bend, self.k_bend, self.k_twist, k_ax], axis=1).reshape(-1)


def _integrate(spec: TrunkSpec, a: np.ndarray, b: np.ndarray, fn) -> np.ndarray:
    """int_a^b fn(s, r(s)) ds for each interval, Gauss-Legendre on each linear piece of r(s)."""
    s_k, _ = spec.profile_breakpoints()
    out = np.zeros(len(a))
    for i, (lo, hi) in enumerate(zip(a, b)):
        cuts = np.concatenate([[lo], s_k[(s_k > lo) & (s_k < hi)], [hi]])
        for u, v in zip(cuts[:-1], cuts[1:]):
            s = 0.5 * (v - u) * _GL_X + 0.5 * (u + v)
            out[i] += 0.5 * (v - u) * np.sum(_GL_W * fn(s, spec.outer_radius(s)))
    return out


def link_nodes(spec: TrunkSpec) -> np.ndarray:
    """Node arclengths: the clamp end, every neck centre, the tip, links no longer than max_link_length."""
    breaks = [spec.clamp_length]
    breaks += [z for z, _ in spec.active_necks() if spec.clamp_length < z < spec.length]
    breaks.append(spec.length)
    nodes = [breaks[0]]
    for lo, hi in zip(breaks[:-1], breaks[1:]):
        n = max(1, int(np.ceil((hi - lo) / spec.mechanics.max_link_length - 1e-9)))
        nodes += list(np.linspace(lo, hi, n + 1)[1:])
    return np.asarray(nodes)


def build_rod(spec: TrunkSpec) -> RodModel:
    """Discretise `spec` into a RodModel."""
    s = link_nodes(spec)
    h = np.diff(s)
    mid = 0.5 * (s[:-1] + s[1:])
    E, G, rho = spec.youngs_modulus, spec.shear_modulus, spec.density
    # joint j (0-based) sits at node j, the start of link j: region [mid_{j-1}, mid_j], where the first
    # starts at the clamp end and the last runs on to the tip
    ja = np.concatenate([[s[0]], mid[:-1]])
    jb = np.concatenate([mid[:-1], [s[-1]]])
    bend_c = _integrate(spec, ja, jb, lambda _s, r: 4.0 / (np.pi * r**4)) / E
    twist_c = _integrate(spec, ja, jb, lambda _s, r: 2.0 / (np.pi * r**4)) / G
    axial_c = _integrate(spec, s[:-1], s[1:], lambda _s, r: 1.0 / (np.pi * r**2)) / E
    r_min = [np.min(spec.outer_radius(np.linspace(a, b, 65))) for a, b in zip(s[:-1], s[1:])]
    area_min = np.pi * np.asarray(r_min) ** 2
    vol = _integrate(spec, s[:-1], s[1:], lambda _s, r: np.pi * r**2)
    first = _integrate(spec, s[:-1], s[1:], lambda _s, r: np.pi * r**2 * _s)
    com_frac = (first / vol - s[:-1]) / h
    ang = np.deg2rad(np.asarray(spec.cable_angles_deg))
    r0, rc = float(spec.cable_radius(0.0)), float(spec.cable_radius(spec.clamp_length))
    return RodModel(
        s_nodes=s,
        h=h,
        k_bend=1.0 / bend_c,
        k_twist=1.0 / twist_c,
        axial_stiffness=1.0 / axial_c,
        axial_ref_length=axial_c * E * area_min,
        mass=rho * vol,
        com_frac=com_frac,
        eyelet_radius=spec.cable_radius(mid),
        clamp_cable_radius=rc,
        tip_cable_radius=float(spec.cable_radius(spec.length)),
        cable_dirs=np.stack([np.cos(ang), np.sin(ang)], axis=1),
        clamp_cable_length=float(np.hypot(spec.clamp_length, r0 - rc)),
        gravity=spec.gravity_accel if spec.gravity else 0.0,
    )
