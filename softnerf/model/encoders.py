"""Spatial encoders: the multi-resolution hash grid (Instant-NGP) and the positional encoding (NeRF)."""

from __future__ import annotations

import math

import torch
from torch import nn

from softnerf.config import HashGridConfig
from softnerf.model import hash_kernel

# Instant-NGP's spatial hash: x * 1 xor y * 2654435761 xor z * 805459861 (mod T)
_PRIMES = (1, 2654435761, 805459861)


def level_growth(cfg: HashGridConfig) -> float:
    """b = exp((ln R_max - ln R_min) / (L - 1)), the resolution ratio of consecutive levels."""
    return math.exp((math.log(cfg.max_resolution) - math.log(cfg.base_resolution)) / max(cfg.n_levels - 1, 1))


class HashGrid(nn.Module):
    """Multi-resolution hash encoding of points in [0, 1]^3.

    Level l has resolution floor(R_min * b^l), b = exp((ln R_max - ln R_min) / (L - 1)). A level whose
    (res + 1)^3 corners fit the table is indexed densely (no collisions); finer levels are hashed. The 8
    corner features are blended trilinearly and the levels concatenated: F_g(x), of size L * F.
    `set_active_levels(k)` zeroes levels k.. for coarse-to-fine training.

    On CPU tensors the encoding runs through a fused C++ kernel (softnerf.model.hash_kernel: forward,
    backward and the Eikonal term's double backward), built on first use; `kernel` ("auto", "off", "on";
    None: $SOFTNERF_HASH_KERNEL, default "auto") chooses, and "off" or a failed build gives the
    pure-PyTorch path below, which is also what CUDA tensors take. Both compute the same maths.
    """

    def __init__(self, cfg: HashGridConfig, kernel: str | None = None):
        super().__init__()
        self.cfg = cfg
        self.kernel = kernel
        L = cfg.n_levels
        growth = level_growth(cfg)
        table = 2**cfg.log2_table_size
        resolutions, sizes, dense = [], [], []
        for level in range(L):
            res = int(math.floor(cfg.base_resolution * growth**level + 1e-6))
            n_dense = (res + 1) ** 3
            resolutions.append(res)
            dense.append(n_dense <= table)
            sizes.append(min(n_dense, table))
        offsets = [0]
        for s in sizes:
            offsets.append(offsets[-1] + s)
        self.register_buffer("resolutions", torch.tensor(resolutions, dtype=torch.float32), persistent=False)
        self.register_buffer("sizes", torch.tensor(sizes, dtype=torch.int64), persistent=False)
        self.register_buffer("offsets", torch.tensor(offsets[:-1], dtype=torch.int64), persistent=False)
        self.register_buffer("dense", torch.tensor(dense, dtype=torch.bool), persistent=False)
        self.register_buffer("level_mask", torch.ones(L), persistent=True)
        bits = [[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)]
        self.register_buffer("corner_bits", torch.tensor(bits, dtype=torch.int64), persistent=False)
        self.table = nn.Parameter(
            torch.empty(offsets[-1], cfg.features_per_level).uniform_(-cfg.init_scale, cfg.init_scale)
        )
        self.output_dim = L * cfg.features_per_level
        self.resolution_list = resolutions
        self.layout = hash_kernel.GridLayout(
            tuple(resolutions), tuple(sizes), tuple(offsets[:-1]), tuple(int(d) for d in dense)
        )
        self._kernel_layout_ok = hash_kernel.supports_layout(self.layout)

    @property
    def n_levels(self) -> int:
        return self.cfg.n_levels

    def set_active_levels(self, k: int) -> None:
        k = max(1, min(k, self.cfg.n_levels))
        self.level_mask.zero_()
        self.level_mask[:k] = 1.0

    @property
    def active_levels(self) -> int:
        return int(self.level_mask.sum().item())

    def uses_kernel(self, x: torch.Tensor) -> bool:
        """Whether `forward(x)` takes the fused CPU kernel."""
        mode = hash_kernel.kernel_mode(self.kernel)
        if mode == "off" or not hash_kernel.supports(x, self.table) or not self._kernel_layout_ok:
            return False
        return hash_kernel.available(required=mode == "on")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, 3) in [0, 1] -> F_g(x): (N, L * F)."""
        if self.uses_kernel(x):
            return hash_kernel.hash_grid(x, self.table, self.layout, self.level_mask, self.active_levels)
        return self.forward_torch(x)

    def forward_torch(self, x: torch.Tensor) -> torch.Tensor:
        """The pure-PyTorch encoding (any device; the kernel's reference)."""
        active = self.active_levels
        scaled = x[:, None, :].clamp(0.0, 1.0) * self.resolutions[None, :active, None]  # (N, L, 3)
        base = torch.floor(scaled).detach()
        frac = scaled - base
        base = base.long()
        res1 = (self.resolutions[:active].long() + 1)[None, :, None]
        corner = base[:, :, None, :] + self.corner_bits[None, None]  # (N, L, 8, 3)
        cx, cy, cz = corner.unbind(-1)
        dense_index = cx + (cy + cz * res1) * res1
        hashed = (cx * _PRIMES[0]) ^ (cy * _PRIMES[1]) ^ (cz * _PRIMES[2])
        index = torch.where(self.dense[None, :active, None], dense_index, hashed)
        index = torch.remainder(index, self.sizes[None, :active, None]) + self.offsets[None, :active, None]
        # trilinear weights as outer products of the per-axis factors (not .prod(-1): its backward is
        # slow); corner c = 4 z + 2 y + x, the order of corner_bits
        fx, fy, fz = frac.unbind(-1)
        wx = torch.stack([1.0 - fx, fx], dim=-1)
        wy = torch.stack([1.0 - fy, fy], dim=-1)
        wz = torch.stack([1.0 - fz, fz], dim=-1)
        weight = wz[..., :, None, None] * wy[..., None, :, None] * wx[..., None, None, :]
        weight = weight.reshape(*fx.shape, 8)
        out = torch.matmul(weight.unsqueeze(-2), self.table[index]).squeeze(-2)  # (N, L, F)
        out = out * self.level_mask[None, :active, None]
        if active < self.cfg.n_levels:
            pad = x.new_zeros(x.shape[0], self.cfg.n_levels - active, self.cfg.features_per_level)
            out = torch.cat([out, pad], dim=1)
        return out.reshape(x.shape[0], -1)


def _import_tcnn():
    """tinycudann, or a clear error (ValueError, as for any other bad setting): it is optional and
    needs CUDA (its import itself fails without a usable GPU)."""
    if not torch.cuda.is_available():
        raise ValueError("field.hash_grid.backend is 'tcnn', which needs CUDA; this machine has none")
    try:
        import tinycudann
    except (ImportError, OSError) as exc:
        raise ValueError(
            "field.hash_grid.backend is 'tcnn' but tinycudann cannot be imported "
            f"({type(exc).__name__}: {exc}); it is not on PyPI: pip install "
            "git+https://github.com/NVlabs/tiny-cuda-nn/#subdirectory=bindings/torch; or use backend "
            "'torch' (the default)"
        ) from exc
    return tinycudann


class TcnnHashGrid(nn.Module):
    """The same encoding through tinycudann's fused CUDA grid (`tcnn.Encoding`, otype HashGrid): same
    level count, feature count, table size, R_min and growth b. tinycudann places its levels' lattices
    a little differently (scale R_l - 1, half-cell offset), so its parameters are not interchangeable
    with `HashGrid`'s. Second derivatives through the grid (the Eikonal term) are supported by tcnn
    for grid encodings. The progressive mask multiplies the output per level."""

    device_type = "cuda"  # where tinycudann runs (tests' stand-in: cpu)

    def __init__(self, cfg: HashGridConfig):
        super().__init__()
        if cfg.features_per_level not in (1, 2, 4, 8):
            raise ValueError(
                f"field.hash_grid.features_per_level: tinycudann supports 1, 2, 4 or 8, got "
                f"{cfg.features_per_level}"
            )
        tcnn = _import_tcnn()
        self.cfg = cfg
        L = cfg.n_levels
        growth = level_growth(cfg)
        self.encoding_config = {
            "otype": "HashGrid",
            "n_levels": L,
            "n_features_per_level": cfg.features_per_level,
            "log2_hashmap_size": cfg.log2_table_size,
            "base_resolution": cfg.base_resolution,
            "per_level_scale": growth,
            "interpolation": "Linear",
        }
        try:  # float32 output where the bindings offer it (half precision is their default)
            self.encoding = tcnn.Encoding(3, self.encoding_config, dtype=torch.float32)
        except TypeError:
            self.encoding = tcnn.Encoding(3, self.encoding_config)
        with torch.no_grad():  # our init_scale, from torch's (seeded) generator
            self.encoding.params.uniform_(-cfg.init_scale, cfg.init_scale)
        self.register_buffer("level_mask", torch.ones(L), persistent=True)
        self.output_dim = L * cfg.features_per_level

    n_levels = HashGrid.n_levels
    active_levels = HashGrid.active_levels
    set_active_levels = HashGrid.set_active_levels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, 3) in [0, 1] -> F_g(x): (N, L * F) float32, levels beyond the active ones zero."""
        if x.device.type != self.device_type:
            raise ValueError(
                f"field.hash_grid.backend 'tcnn' runs on CUDA only; the points are on {x.device}"
            )
        out = self.encoding(x.clamp(0.0, 1.0).contiguous()).float()
        out = out.reshape(x.shape[0], self.cfg.n_levels, self.cfg.features_per_level)
        return (out * self.level_mask[None, :, None]).reshape(x.shape[0], -1)


def check_grid_device(module: nn.Module, device: torch.device) -> None:
    """A tinycudann grid must live on CUDA: a clear error instead of tinycudann's own."""
    for m in module.modules():
        if isinstance(m, TcnnHashGrid) and device.type != m.device_type:
            raise ValueError(
                f"field.hash_grid.backend 'tcnn' runs on CUDA only; device {device} was asked for"
            )


def make_hash_grid(cfg: HashGridConfig) -> nn.Module:
    """The hash grid of `cfg.backend`: `HashGrid` (torch) or `TcnnHashGrid` (tcnn)."""
    if cfg.backend == "torch":
        return HashGrid(cfg)
    if cfg.backend == "tcnn":
        return TcnnHashGrid(cfg)
    raise ValueError(f"field.hash_grid.backend: expected 'torch' or 'tcnn', got {cfg.backend!r}")


class PositionalEncoding(nn.Module):
    """gamma(p) = (p, sin(2^k pi p), cos(2^k pi p)), k = 0..K-1 (NeRF)."""

    def __init__(self, in_dim: int, n_frequencies: int, include_input: bool = True):
        super().__init__()
        self.register_buffer(
            "freqs", (2.0 ** torch.arange(n_frequencies, dtype=torch.float32)) * math.pi, persistent=False
        )
        self.include_input = include_input
        self.output_dim = in_dim * (2 * n_frequencies + int(include_input))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        angles = x[..., None] * self.freqs  # (..., D, K)
        parts = [torch.sin(angles).flatten(-2), torch.cos(angles).flatten(-2)]
        if self.include_input:
            parts.insert(0, x)
        return torch.cat(parts, dim=-1)
