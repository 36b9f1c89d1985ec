"""The simulated trunk: geometry, material, cables and mechanics settings (`robot.json`).

Modelled on SofaGym's Trunk (see docs/paper.md): a tapered silicone trunk of 11 discs joined by 10 thin
V-shaped necks, the first 20 mm clamped, 4 pull-only cables converging toward the tip.

World frame: metres, +Z up, base face at the origin, rest axis along +X, gravity along -Z. The local
material frame at rest is (d1, d2, t) = (+Y, +Z, +X); cable i sits at angle `cable_angles_deg[i]` in
the (d1, d2) plane, so cable0 is at +Y, cable1 at +Z (top), cable2 at -Y, cable3 at -Z (bottom).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnerf.utils import write_json

_DEFAULT_NECKS = tuple(round(0.024 + 0.0175 * i, 6) for i in range(10))
_DEFAULT_NECK_RADII = (0.0025,) * 4 + (0.002,) * 6


@dataclass(frozen=True)
class MechanicsSettings:
    """Discretisation and solver settings of the discrete elastic rod (stored in robot.json).

    Attributes:
        max_link_length: longest rigid link (m); links also end at every neck centre.
        tolerance: stationarity tolerance, max |K^-1 grad Pi| over the coordinates (rad or strain).
        max_iterations: SQP iterations before giving up (the shape is then flagged not converged).
    """

    max_link_length: float = 0.006
    tolerance: float = 1e-9
    max_iterations: int = 80

    def __post_init__(self) -> None:
        _check_positive(self, ("max_link_length", "tolerance"))
        if int(self.max_iterations) < 1:
            raise ValueError(f"MechanicsSettings.max_iterations must be >= 1, got {self.max_iterations}")


@dataclass(frozen=True)
class TrunkSpec:
    """Geometry, material and cables of the simulated trunk (SI units: m, Pa, kg/m^3).

    Attributes:
        length: current length of the trunk (base face to tip face); smaller after `damaged`.
        intact_length: length of the undamaged trunk; the taper and cable convergence are defined on it.
        radius_base: outer radius at the base face.
        radius_tip: outer radius at `intact_length` (linear taper in between).
        clamp_length: the first part of the trunk, rigidly fixed.
        neck_positions: arclength of the neck centres (11 discs are separated by 10 necks).
        neck_radii: core radius at each neck centre.
        neck_half_width: half the axial width of a V-shaped neck; the radius rises linearly from the
            neck radius at the centre to the outer taper at +-neck_half_width.
        youngs_modulus: E of the silicone: stiffer than SofaGym's 450 kPa, under which this rod model
            (which resolves the 2 mm neck cores) hangs almost vertically; chosen for a visible, not
            dominant, gravity sag.
        poisson_ratio: nu (shear modulus G = E / (2 (1 + nu))).
        density: mass density.
        cable_angles_deg: angular position of each cable around the axis, in the (d1, d2) plane.
        cable_radius_base: distance of the cables from the axis at the base face.
        cable_radius_tip: distance of the cables from the axis at `intact_length` (linear in between).
        max_contraction: cable length range below the rest length (m); enough for one cable to bend
            the trunk by about 100 degrees.
        max_extension: cable length range above the rest length (m); a cable longer than the trunk
            needs is slack. Bending by theta lengthens the opposite cable by about r theta, so this
            must be about max_contraction for a single cable to bend the trunk freely.
        cable_stiffness: axial stiffness of each cable (N/m); a taut cable is longer than its
            command by tension / cable_stiffness.
        gravity: gravity on/off.
        gravity_accel: magnitude of gravity (along -Z).
        removed_discs: how many terminal discs `damaged` has removed.
        mechanics: discretisation and solver settings.
    """

    length: float = 0.195
    intact_length: float = 0.195
    radius_base: float = 0.013
    radius_tip: float = 0.005
    clamp_length: float = 0.020
    neck_positions: tuple[float, ...] = _DEFAULT_NECKS
    neck_radii: tuple[float, ...] = _DEFAULT_NECK_RADII
    neck_half_width: float = 0.004
    youngs_modulus: float = 14.0e6
    poisson_ratio: float = 0.45
    density: float = 1070.0
    cable_angles_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    cable_radius_base: float = 0.010
    cable_radius_tip: float = 0.0035
    max_contraction: float = 0.012
    max_extension: float = 0.012
    cable_stiffness: float = 2.0e5
    gravity: bool = True
    gravity_accel: float = 9.81
    removed_discs: int = 0
    mechanics: MechanicsSettings = field(default_factory=MechanicsSettings)

    def __post_init__(self) -> None:
        for name in ("neck_positions", "neck_radii", "cable_angles_deg"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        _check_positive(
            self,
            ("length", "intact_length", "radius_base", "radius_tip", "clamp_length", "youngs_modulus"),
        )
        _check_positive(
            self, ("density", "cable_radius_base", "cable_radius_tip", "max_contraction", "cable_stiffness")
        )
        if self.neck_positions and self.neck_half_width <= 0:
            raise ValueError(f"TrunkSpec.neck_half_width must be > 0, got {self.neck_half_width}")
        if self.max_extension < 0 or self.gravity_accel < 0:
            raise ValueError("TrunkSpec.max_extension and TrunkSpec.gravity_accel must be >= 0")
        if not 0.0 <= self.poisson_ratio < 0.5:
            raise ValueError(f"TrunkSpec.poisson_ratio must be in [0, 0.5), got {self.poisson_ratio}")
        if self.length > self.intact_length + 1e-12:
            raise ValueError(
                f"TrunkSpec.length ({self.length}) must not exceed intact_length ({self.intact_length})"
            )
        if not self.clamp_length < self.length:
            raise ValueError(f"TrunkSpec.clamp_length ({self.clamp_length}) must be < length ({self.length})")
        if len(self.neck_radii) != len(self.neck_positions):
            raise ValueError(
                f"TrunkSpec.neck_radii has {len(self.neck_radii)} entries, "
                f"neck_positions has {len(self.neck_positions)}"
            )
        z = np.asarray(self.neck_positions)
        if z.size and (np.any(np.diff(z) <= 2 * self.neck_half_width) or z[0] - self.neck_half_width < 0):
            raise ValueError("TrunkSpec.neck_positions must increase by more than 2 * neck_half_width")
        if z.size and z[-1] + self.neck_half_width > self.intact_length:
            raise ValueError("TrunkSpec.neck_positions: the last neck must end before intact_length")
        for z_n, r_n in zip(self.neck_positions, self.neck_radii):
            if not 0 < r_n < self.outer_radius_taper(z_n):
                raise ValueError(f"TrunkSpec.neck_radii: neck at {z_n} m has radius {r_n}, not in (0, taper)")
        if len(self.cable_angles_deg) < 1:
            raise ValueError("TrunkSpec.cable_angles_deg must list at least one cable")
        if max(self.cable_radius_base, self.cable_radius_tip) >= max(self.radius_base, self.radius_tip):
            raise ValueError("TrunkSpec.cable_radius_base/tip must lie inside the trunk")
        if int(self.removed_discs) != self.removed_discs or self.removed_discs < 0:
            raise ValueError(f"TrunkSpec.removed_discs must be an integer >= 0, got {self.removed_discs}")
        if not isinstance(self.mechanics, MechanicsSettings):
            raise ValueError("TrunkSpec.mechanics must be a MechanicsSettings")

    # ----- constructors -------------------------------------------------------------------------
    @classmethod
    def uniform_rod(
        cls,
        length: float = 0.195,
        radius: float = 0.01,
        cable_radius: float = 0.006,
        **overrides: Any,
    ) -> TrunkSpec:
        """A uniform cylinder (no taper, no necks), cables parallel to the axis: for beam-theory checks."""
        kw: dict[str, Any] = dict(
            length=length,
            intact_length=length,
            radius_base=radius,
            radius_tip=radius,
            neck_positions=(),
            neck_radii=(),
            cable_radius_base=cable_radius,
            cable_radius_tip=cable_radius,
        )
        kw.update(overrides)
        return cls(**kw)

    def damaged(self, k: int) -> TrunkSpec:
        """The trunk without its last `k` discs.

        The cut is made at the base-side edge of the k-th neck from the tip (neck centre minus
        `neck_half_width`), so the new tip is a full disc face; the cables end at the new tip.
        """
        if int(k) != k or k < 0:
            raise ValueError(f"damaged(k): k must be a non-negative integer, got {k}")
        k = int(k)
        if k == 0:
            return self
        necks = self.active_necks()
        if k > len(necks):
            raise ValueError(f"damaged(k): k={k} exceeds the {len(necks)} necks of this trunk")
        cut = necks[-k][0] - self.neck_half_width
        if cut <= self.clamp_length:
            raise ValueError(f"damaged(k): the cut at {cut:.4f} m would remove the clamped base")
        return dataclasses.replace(self, length=cut, removed_discs=self.removed_discs + k)

    def intact(self) -> TrunkSpec:
        """The undamaged trunk this spec derives from."""
        return dataclasses.replace(self, length=self.intact_length, removed_discs=0)

    # ----- geometry -----------------------------------------------------------------------------
    @property
    def n_cables(self) -> int:
        return len(self.cable_angles_deg)

    @property
    def cable_names(self) -> list[str]:
        """Names of the cables, in the order of the cable-length vectors: cable0, cable1, ..."""
        return [f"cable{i}" for i in range(self.n_cables)]

    @property
    def shear_modulus(self) -> float:
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))

    def active_necks(self) -> list[tuple[float, float]]:
        """(centre, radius) of the necks inside the current trunk."""
        return [(z, r) for z, r in zip(self.neck_positions, self.neck_radii) if z < self.length]

    def outer_radius_taper(self, s: np.ndarray | float) -> np.ndarray:
        """Radius of the linear taper (without necks) at arclength s."""
        t = np.asarray(s, dtype=np.float64) / self.intact_length
        return self.radius_base + (self.radius_tip - self.radius_base) * t

    def profile_breakpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """The outer radius profile r(s) as a piecewise-linear function: (s_k, r_k), s from 0 to length."""
        s = [0.0]
        for z, _ in self.active_necks():
            s += [z - self.neck_half_width, z, z + self.neck_half_width]
        s.append(self.length)
        s_arr = np.asarray(s)
        r_arr = self.outer_radius_taper(s_arr)
        for i, (_, r_n) in enumerate(self.active_necks()):
            r_arr[3 * i + 2] = r_n
        keep = s_arr <= self.length + 1e-12
        return s_arr[keep], r_arr[keep]

    def outer_radius(self, s: np.ndarray | float) -> np.ndarray:
        """Outer radius (taper and V-shaped necks) at arclength s (clipped to [0, length])."""
        s_k, r_k = self.profile_breakpoints()
        return np.interp(np.clip(s, 0.0, self.length), s_k, r_k)

    def cable_radius(self, s: np.ndarray | float) -> np.ndarray:
        """Distance of the cables from the axis at arclength s (linear convergence toward the tip)."""
        t = np.asarray(s, dtype=np.float64) / self.intact_length
        return self.cable_radius_base + (self.cable_radius_tip - self.cable_radius_base) * t

    def mass(self) -> float:
        """Total mass of the trunk (kg)."""
        s_k, r_k = self.profile_breakpoints()
        # exact integral of pi r^2 over each linear piece
        a, b = r_k[:-1], r_k[1:]
        vol = np.pi * np.sum(np.diff(s_k) * (a * a + a * b + b * b) / 3.0)
        return float(self.density * vol)

    def rest_cable_lengths(self) -> np.ndarray:
        """Cable lengths (m) of the straight, unloaded trunk: base face to tip face.

        Each cable is straight at rest (its radius converges linearly), so this is exact.
        """
        dr = self.cable_radius(0.0) - self.cable_radius(self.length)
        return np.full(self.n_cables, math.hypot(self.length, float(dr)))

    @property
    def cable_length_range(self) -> np.ndarray:
        """[min, max] per cable (m), shape (n_cables, 2): rest - max_contraction .. rest + max_extension."""
        rest = self.rest_cable_lengths()
        return np.stack([rest - self.max_contraction, rest + self.max_extension], axis=1)

    # ----- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dictionary (tuples become lists)."""
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "robot.json") -> TrunkSpec:
        """Build from `to_dict` output; errors name `source` and the offending field."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a JSON object with the TrunkSpec fields")
        kw: dict[str, Any] = {}
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key, value in data.items():
            if key not in fields:
                raise ValueError(f"{source}: unknown field {key!r}")
            try:
                kw[key] = _coerce(key, value)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{source}: field {key!r}: {exc}") from exc
        try:
            return cls(**kw)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from exc

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write `robot.json` atomically (indented JSON; a crash leaves the old file or the new one)."""
        path = Path(path)
        write_json(path, self.to_dict(), nonfinite="raise")
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TrunkSpec:
        """Read a `robot.json` written by `save`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: robot spec file not found")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from exc
        return cls.from_dict(data, source=str(path))


_TUPLE_FIELDS = {"neck_positions", "neck_radii", "cable_angles_deg"}
_INT_FIELDS = {"removed_discs"}
_BOOL_FIELDS = {"gravity"}


def _coerce(key: str, value: Any) -> Any:
    if key == "mechanics":
        if not isinstance(value, dict):
            raise TypeError("expected an object")
        names = {f.name for f in dataclasses.fields(MechanicsSettings)}
        for k in value:
            if k not in names:
                raise ValueError(f"unknown sub-field {k!r}")
        out = {k: (int(v) if k == "max_iterations" else _as_float(v)) for k, v in value.items()}
        return MechanicsSettings(**out)
    if key in _TUPLE_FIELDS:
        if not isinstance(value, list | tuple):
            raise TypeError(f"expected a list of numbers, got {type(value).__name__}")
        return tuple(_as_float(v) for v in value)
    if key in _BOOL_FIELDS:
        if not isinstance(value, bool):
            raise TypeError(f"expected true/false, got {value!r}")
        return value
    if key in _INT_FIELDS:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"expected an integer, got {value!r}")
        return value
    return _as_float(value)


def _as_float(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise TypeError(f"expected a number, got {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"expected a finite number, got {v!r}")
    return float(v)


def _check_positive(obj: Any, names: tuple[str, ...]) -> None:
    for name in names:
        v = getattr(obj, name)
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise ValueError(f"{type(obj).__name__}.{name} must be a positive number, got {v!r}")
