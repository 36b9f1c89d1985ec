"""The fused CPU kernel of the hash grid: its JIT build, and the autograd Functions around it. The same
build holds the SDF decoder's fused softplus (`csrc/softplus.cpp`, used by softnerf.model.activations),
and SOFTNERF_HASH_KERNEL switches both.

`csrc/hash_grid.cpp` holds three operators (forward, backward, double backward) with the maths of the
pure-PyTorch `HashGrid.forward_torch`, threaded with OpenMP (at::parallel_for, over levels and points),
float32 and float64. It is built with torch.utils.cpp_extension on first use (scripts/setup.sh does it
during the install), for this CPU (-march=native, a generic build if that fails): 30-60 s on a 2-core
machine, once.

Where it is built, and why it cannot hang: each Python environment has a private build folder
(`kernel_dir()`: inside the venv, else ~/.cache/softnerf/kernels/<hash of sys.prefix>; SOFTNERF_KERNEL_DIR
overrides), one subfolder per source version, so two checkouts never rebuild each other's kernel. torch
guards a build with a `lock` file that stays behind when the builder is killed, and every later load then
waits on it forever. Here a build runs under an OS lock (`filelock`, released by the kernel when its
holder dies); whoever holds it knows that any torch `lock` left in the folder is stale, and removes it.
A process that has to wait for another's build says so in one line, and gives up after
SOFTNERF_KERNEL_WAIT seconds (default 600): "auto" then takes the pure-PyTorch path, "on" fails. A build
that fails in a folder a killed build left behind is retried once in an emptied folder.

Which path a CPU HashGrid takes is set by the environment variable SOFTNERF_HASH_KERNEL, or per module by
`HashGrid.kernel` (which wins when not None):
- "auto" (default): the kernel for CPU tensors when it builds; otherwise, with one logged warning, the
  pure-PyTorch path;
- "off": always the pure-PyTorch path (the reference);
- "on": the kernel for CPU tensors, and an error if it cannot be built.
CUDA (or other non-CPU) tensors always take the pure-PyTorch path.

Autograd: `HashGridFunction` (x, table) -> features; its backward is `HashGridBackward`, itself a Function
whose backward is the kernel's double backward, so `torch.autograd.grad(..., create_graph=True)` (the
Eikonal term: the loss on dSDF/dx reaching the table and x) works. Third derivatives are not supported.
Where x needs a gradient, the forward keeps each point's per-level Jacobian and mixed second derivatives
of the features for the backward passes: 24 * L * F bytes per point (18 MB for a `fast` step).
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import filelock
import torch
from torch.autograd.function import once_differentiable

log = logging.getLogger(__name__)

ENV_VAR = "SOFTNERF_HASH_KERNEL"
DIR_VAR = "SOFTNERF_KERNEL_DIR"  # the build folder (default: kernel_dir())
WAIT_VAR = "SOFTNERF_KERNEL_WAIT"  # seconds to wait for another process's build (default 600)
MODES = ("auto", "off", "on")
SOURCE = Path(__file__).parent / "csrc" / "hash_grid.cpp"
# built into the same library: the decoder's fused softplus (softnerf.model.activations)
SOURCES = (SOURCE, Path(__file__).parent / "csrc" / "softplus.cpp")
_EXT_NAME = "softnerf_hash_grid"
MAX_FEATURES = 16  # kMaxFeatures in the kernel (more features per level: the torch path)

_lock = threading.Lock()
_loaded = False
_error: BaseException | None = None


def kernel_mode(override: str | None = None) -> str:
    """The mode in force: `override` when given, else $SOFTNERF_HASH_KERNEL, else "auto"."""
    mode = override if override is not None else os.environ.get(ENV_VAR, "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise ValueError(f"{ENV_VAR} / HashGrid.kernel: expected one of {', '.join(MODES)}, got {mode!r}")
    return mode


def _ensure_ninja_on_path() -> None:
    """torch.utils.cpp_extension runs `ninja` from PATH: add the venv's bin (where the `ninja` package
    puts it) when a bare `.venv/bin/python` was started without the venv on PATH."""
    if shutil.which("ninja") is not None:
        return
    dirs = [os.path.dirname(sys.executable)]
    try:
        import ninja  # the PyPI package

        dirs.insert(0, ninja.BIN_DIR)
    except (ImportError, AttributeError):
        pass
    os.environ["PATH"] = os.pathsep.join([*dirs, os.environ.get("PATH", "")])


def _build_tag() -> str:
    """A short hash of the source, torch's version and this CPU's feature flags, for the build's name:
    the build is tuned for the CPU it runs on (-march=native), so a cache shared between machines must not
    hand it to another CPU; and checkouts of different versions sharing the cache must not rebuild over
    each other's builds (torch keeps one build per name)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        flags = ""
    key = hashlib.sha1(b"".join(path.read_bytes() for path in SOURCES))
    key.update(torch.__version__.encode())
    key.update((flags or f"{platform.machine()} {platform.processor()}").encode())
    return key.hexdigest()[:12]


def kernel_dir() -> Path:
    """This Python environment's private build folder: $SOFTNERF_KERNEL_DIR, else inside the venv
    (deleted with it), else, for a system or read-only environment, ~/.cache/softnerf/kernels/<hash of
    sys.prefix>."""
    if os.environ.get(DIR_VAR):
        return Path(os.environ[DIR_VAR]).expanduser()
    venv = Path(sys.prefix) / "var" / "softnerf-kernels"
    if sys.prefix != sys.base_prefix and os.access(sys.prefix, os.W_OK):
        return venv
    tag = hashlib.sha1(str(Path(sys.prefix).resolve()).encode()).hexdigest()[:10]
    return Path.home() / ".cache" / "softnerf" / "kernels" / tag


def _wait_limit() -> float:
    raw = os.environ.get(WAIT_VAR, "600").strip()
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{WAIT_VAR}: expected a number of seconds, got {raw!r}") from None
    if not value >= 0:
        raise ValueError(f"{WAIT_VAR}: expected a number of seconds >= 0, got {raw!r}")
    return value


def _load(name: str, cflags: list[str]) -> None:
    """cpp_extension.load into kernel_dir()/name, under the OS lock; a stale torch `lock` is removed, and
    a failed build in a folder a killed build left is retried once from an empty folder."""
    from torch.utils import cpp_extension

    folder = kernel_dir() / name
    folder.mkdir(parents=True, exist_ok=True)
    guard = filelock.FileLock(str(folder) + ".build-lock")
    limit = _wait_limit()
    try:
        guard.acquire(timeout=0)
    except filelock.Timeout:
        log.warning(
            "waiting for another process to build the fused CPU kernel in %s (up to %.0f s, %s; "
            "%s=off skips the kernel)",
            folder,
            limit,
            WAIT_VAR,
            ENV_VAR,
        )
        try:
            guard.acquire(timeout=limit)
        except filelock.Timeout:
            raise TimeoutError(
                f"another process held the kernel build lock {guard.lock_file} for {limit:.0f} s"
            ) from None
    try:
        left = folder / "lock"  # torch's baton: nobody builds here without our lock, so it is stale
        leftover = left.exists()
        if leftover:
            log.info("removing the lock a killed kernel build left in %s", folder)
            left.unlink(missing_ok=True)
        common = {
            "sources": [str(p) for p in SOURCES],
            "extra_ldflags": ["-fopenmp"],
            "is_python_module": False,
        }
        try:
            cpp_extension.load(name=name, extra_cflags=cflags, build_directory=str(folder), **common)
        except Exception:
            if not leftover:
                raise
            log.info("the build in %s failed after a killed build; rebuilding from scratch", folder)
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir(parents=True, exist_ok=True)
            cpp_extension.load(name=name, extra_cflags=cflags, build_directory=str(folder), **common)
    finally:
        guard.release()


def _build() -> None:
    _ensure_ninja_on_path()
    log.info("loading the fused CPU hash-grid kernel (built on first use, then cached in %s)", kernel_dir())
    try:  # tuned for this CPU (AVX2 / AVX-512 where present): about twice as fast as the generic build
        _load(f"{_EXT_NAME}_{_build_tag()}", ["-O3", "-fopenmp", "-march=native"])
    except TimeoutError:
        raise
    except Exception as exc:  # e.g. a compiler without -march=native
        log.info("native build failed (%s); building the generic one", type(exc).__name__)
        _load(f"{_EXT_NAME}_generic_{_build_tag()}", ["-O3", "-fopenmp"])
    torch.ops.softnerf_hash.double_backward  # noqa: B018 (raises if the operators did not register)
    torch.ops.softnerf_act.softplus_double_backward  # noqa: B018


def available(required: bool = False) -> bool:
    """Whether the kernel is built and loaded (building it on the first call). A failure is logged once
    and remembered; with `required` it raises instead."""
    global _loaded, _error
    if not _loaded and _error is None:
        with _lock:
            if not _loaded and _error is None:
                try:
                    _build()
                    _loaded = True
                except Exception as exc:  # no compiler, no ninja, no headers, a read-only cache...
                    _error = exc
                    lines = str(exc).strip().splitlines() or [""]
                    why = next((line for line in lines if "error" in line.lower()), lines[-1]).strip()
                    log.warning(
                        "the fused CPU hash-grid kernel could not be built (%s: %s); using the pure-PyTorch "
                        "hash grid (slower). Set %s=off to silence this.",
                        type(exc).__name__,
                        why[:300],
                        ENV_VAR,
                    )
    if required and not _loaded:
        raise RuntimeError(f"{ENV_VAR}=on but the fused CPU hash-grid kernel is unavailable: {_error!r}")
    return _loaded


@dataclass(frozen=True)
class GridLayout:
    """The per-level constants the kernel needs (the HashGrid's buffers as Python lists)."""

    resolutions: tuple[int, ...]
    sizes: tuple[int, ...]
    offsets: tuple[int, ...]
    dense: tuple[int, ...]


@dataclass(frozen=True)
class _Meta:
    layout: GridLayout
    mask: tuple[float, ...]
    active: int

    def args(self) -> tuple:
        lay = self.layout
        return (
            list(lay.resolutions),
            list(lay.sizes),
            list(lay.offsets),
            list(lay.dense),
            list(self.mask),
            self.active,
        )


def supports(x: torch.Tensor, table: torch.Tensor) -> bool:
    """Whether the kernel takes these tensors (else the caller uses the torch path)."""
    return (
        x.device.type == "cpu"
        and table.device.type == "cpu"
        and x.dim() == 2
        and x.shape[1] == 3
        and x.dtype == table.dtype
        and x.dtype in (torch.float32, torch.float64)
        and table.dim() == 2
        and 1 <= table.shape[1] <= MAX_FEATURES
    )


def supports_layout(layout: GridLayout) -> bool:
    """Whether the kernel handles these levels (resolutions below 2^20; dense levels of <= 2^30 rows)."""
    return all(1 <= r < 2**20 for r in layout.resolutions) and all(
        s <= 2**30 for s, d in zip(layout.sizes, layout.dense) if d
    )


def _grad_node(t: torch.Tensor):
    """The autograd node a gradient for `t` flows into (its grad_fn, or a leaf's AccumulateGrad)."""
    if not t.requires_grad:
        return None
    if t.grad_fn is not None:
        return t.grad_fn
    with torch.enable_grad():
        return t.view_as(t).grad_fn.next_functions[0][0]


def _will_run(node) -> bool:
    """Whether this backward pass will use a gradient sent to `node`: False e.g. for the table while
    `torch.autograd.grad(sdf, x, create_graph=True)` asks for dSDF/dx only, which spares the kernel a
    table-sized scatter. True where torch cannot tell."""
    if node is None:
        return False
    try:
        return bool(torch._C._will_engine_execute_node(node))
    except (RuntimeError, AttributeError):  # e.g. an input of autograd.grad itself
        return True


class HashGridFunction(torch.autograd.Function):
    """(x (N, 3), table (rows, F)) -> F_g(x) (N, L * F). Where x needs a gradient, the forward also keeps
    each point's per-level Jacobian (and mixed second derivatives) of the features, (N, A, 6, F): the
    backward and double backward then need no second gather of the table."""

    @staticmethod
    def forward(ctx, x, table, meta: _Meta):
        out, jac = torch.ops.softnerf_hash.forward(x, table, *meta.args(), bool(ctx.needs_input_grad[0]))
        ctx.save_for_backward(x, table, jac)
        ctx.meta = meta
        ctx.nodes = (_grad_node(x), _grad_node(table))
        return out

    @staticmethod
    def backward(ctx, g):
        need_x = ctx.needs_input_grad[0] and _will_run(ctx.nodes[0])
        need_table = ctx.needs_input_grad[1] and _will_run(ctx.nodes[1])
        if g is None or not (need_x or need_table):
            return None, None, None
        x, table, jac = ctx.saved_tensors
        grad_x, grad_table = HashGridBackward.apply(
            g.contiguous(), x, table, jac, ctx.meta, need_x, need_table
        )
        return grad_x, grad_table, None


class HashGridBackward(torch.autograd.Function):
    """(g, x, table) -> (dL/dx, dL/dtable) for dL/dF_g = g; differentiable once more (double backward).
    `jac` is the forward's cache (not differentiated: the kernel's double backward uses it analytically)."""

    @staticmethod
    def forward(ctx, g, x, table, jac, meta: _Meta, need_x: bool, need_table: bool):
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(g, x, table, jac)
        ctx.meta = meta
        ctx.nodes = (_grad_node(g), _grad_node(x), _grad_node(table))
        grad_x, grad_table = torch.ops.softnerf_hash.backward(
            g, x, table, jac, *meta.args(), need_x, need_table, torch.are_deterministic_algorithms_enabled()
        )
        return grad_x, grad_table

    @staticmethod
    @once_differentiable
    def backward(ctx, v_x, v_table):
        none = (None,) * 7
        if v_x is None and v_table is None:
            return none
        need_g, need_x, need_table = (ctx.needs_input_grad[i] and _will_run(ctx.nodes[i]) for i in range(3))
        need_table = need_table and v_x is not None  # grad_table does not depend on the table
        if not (need_g or need_x or need_table):
            return none
        g, x, table, jac = ctx.saved_tensors
        d_g, d_table, d_x = torch.ops.softnerf_hash.double_backward(
            None if v_x is None else v_x.contiguous(),
            None if v_table is None else v_table.contiguous(),
            g,
            x,
            table,
            jac,
            *ctx.meta.args(),
            need_g,
            need_table,
            need_x,
            torch.are_deterministic_algorithms_enabled(),
        )
        return d_g, d_x, d_table, None, None, None, None


def hash_grid(
    x: torch.Tensor, table: torch.Tensor, layout: GridLayout, mask: torch.Tensor, active: int
) -> torch.Tensor:
    """F_g(x) through the kernel (call `available()` and `supports()` first). x: (N, 3) in [0, 1]
    (clamped), table: (rows, F), mask: the (L,) level mask multiplying levels < `active`; levels from
    `active` on are zero."""
    meta = _Meta(layout, tuple(float(v) for v in mask.detach().cpu().tolist()), int(active))
    x, table = x.contiguous(), table.contiguous()
    if torch.is_grad_enabled() and (x.requires_grad or table.requires_grad):
        return HashGridFunction.apply(x, table, meta)
    return torch.ops.softnerf_hash.forward(x, table, *meta.args(), False)[0]
