"""The fused CPU hash-grid kernel (softnerf.model.hash_kernel) against the pure-PyTorch reference:
values, gradients, the Eikonal term's double backward, gradcheck / gradgradcheck in float64, threads,
the fallback when it cannot be built, and a short training run with either path."""

import dataclasses
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import filelock
import pytest
import torch

from softnerf.config import HashGridConfig, fast, tiny
from softnerf.model import hash_kernel
from softnerf.model.encoders import HashGrid

RTOL = 1e-5  # float32: max |kernel - torch| <= RTOL * max |torch|


@pytest.fixture(scope="module")
def kernel():
    if not hash_kernel.available():
        pytest.skip("the fused CPU hash-grid kernel could not be built here (the fallback is tested below)")
    return True


def _grid(dtype=torch.float32, scale=1.0, **kw):
    torch.manual_seed(0)
    fields = dict(n_levels=4, features_per_level=2, log2_table_size=10, base_resolution=4, max_resolution=64)
    fields.update(kw)
    g = HashGrid(HashGridConfig(**fields)).to(dtype)
    with torch.no_grad():
        g.table.uniform_(-scale, scale)
    return g


def _points(n, dtype=torch.float32, seed=1):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=gen, dtype=dtype)
    # the edges: exactly 0 and 1 (corners R + 1 wrap around), and outside [0, 1] (clamped)
    x[:4] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.5, 0.0], [0.25, 1.0, 0.75]], dtype=dtype)
    x[4:8] = torch.tensor(
        [[-0.2, 0.3, 0.4], [1.3, 0.2, 0.9], [0.5, -1.0, 2.0], [0.1, 0.2, 1.0001]], dtype=dtype
    )
    return x


def _close(a, b, rtol=RTOL):
    a, b = a.detach(), b.detach()
    scale = b.abs().max().clamp_min(1e-30)
    assert float((a - b).abs().max() / scale) <= rtol, float((a - b).abs().max() / scale)


def _both(g, fn):
    """fn(g) with the torch path, then with the kernel."""
    g.kernel = "off"
    ref = fn(g)
    g.kernel = "on"
    out = fn(g)
    return ref, out


def _eikonal_grads(g, x0, head):
    x = x0.clone().requires_grad_(True)
    f = g(x)
    sdf = f @ head
    (gx,) = torch.autograd.grad(sdf.sum(), x, create_graph=True)
    loss = (sdf**2).mean() + ((gx.norm(dim=-1) - 1.0) ** 2).mean() + (f**2).sum() * 1e-3
    g_table, g_head, g_x = torch.autograd.grad(loss, [g.table, head, x])
    return [f.detach(), gx.detach(), g_table, g_head, g_x]


GRIDS = {
    "tiny": {},  # dense and hashed levels, F = 2
    "fast": dataclasses.asdict(fast().field.hash_grid),  # F = 4, the preset that is timed
    "F3": {"features_per_level": 3, "n_levels": 3},  # a feature count without its own instantiation
    "F8": {"features_per_level": 8, "n_levels": 3, "log2_table_size": 9},
}


@pytest.mark.parametrize("name", list(GRIDS))
def test_forward_backward_and_double_backward_match_torch(kernel, name):
    kw = {k: v for k, v in GRIDS[name].items() if k != "backend"}
    g = _grid(scale=0.5, **kw)
    x = _points(3000)
    assert g.uses_kernel(x) or g.kernel == "off"
    ref, out = _both(g, lambda m: m(x))
    _close(out, ref)
    G = torch.randn_like(ref)

    def first(m):
        xx = x.clone().requires_grad_(True)
        return torch.autograd.grad((m(xx) * G).sum(), [m.table, xx])

    for a, b in zip(*_both(g, first)):
        _close(b, a)
    head = torch.randn(g.output_dim, requires_grad=True)
    for a, b in zip(*_both(g, lambda m: _eikonal_grads(m, x, head))):
        _close(b, a)


def test_active_levels_and_a_fractional_mask(kernel):
    g = _grid(scale=0.5)
    x = _points(500)
    head = torch.randn(g.output_dim, requires_grad=True)
    g.set_active_levels(2)
    for a, b in zip(*_both(g, lambda m: _eikonal_grads(m, x, head))):
        _close(b, a)
    assert g.kernel == "on" and torch.count_nonzero(g(x)[:, 4:]) == 0
    with torch.no_grad():
        g.level_mask.copy_(torch.tensor([1.0, 0.5, 1.0, 0.0]))  # active_levels = int(2.5) = 2
    for a, b in zip(*_both(g, lambda m: _eikonal_grads(m, x, head))):
        _close(b, a)


def test_a_hashed_level_whose_size_is_not_a_power_of_two(kernel):
    """Not made by HashGridConfig (tables are 2^k), but the kernel's general remainder path matches."""
    g = _grid(scale=0.5)
    assert not bool(g.dense[-1])
    g.sizes[-1] = 1000
    g.layout = dataclasses.replace(g.layout, sizes=(*g.layout.sizes[:-1], 1000))
    x = _points(2000)
    head = torch.randn(g.output_dim, requires_grad=True)
    for a, b in zip(*_both(g, lambda m: _eikonal_grads(m, x, head))):
        _close(b, a)


def test_gradcheck_and_gradgradcheck_in_float64(kernel):
    g = _grid(torch.float64, scale=1.0, n_levels=2, base_resolution=2, max_resolution=6, log2_table_size=5)
    assert bool(g.dense[0]) and not bool(g.dense[-1])
    gen = torch.Generator().manual_seed(5)
    x = (0.05 + 0.9 * torch.rand(6, 3, generator=gen, dtype=torch.float64)).requires_grad_(True)
    table = g.table.detach().clone().requires_grad_(True)
    mask = torch.tensor([1.0, 0.7], dtype=torch.float64)

    def f(x, table):
        return hash_kernel.hash_grid(x, table, g.layout, mask, 2)

    assert torch.autograd.gradcheck(f, (x, table), eps=1e-6, atol=1e-7)
    assert torch.autograd.gradgradcheck(f, (x, table), eps=1e-6, atol=1e-7)
    # and the float64 kernel equals the float64 torch path
    g.kernel = "off"
    ref = g(x.detach())
    g.kernel = "on"
    _close(g(x.detach()), ref, 1e-12)


def test_threads_level_parallel_is_deterministic_and_atomics_agree(kernel):
    g = _grid(scale=0.5)
    x = _points(8000)
    head = torch.randn(g.output_dim, requires_grad=True)
    G = torch.randn(x.shape[0], g.output_dim)
    V = torch.randn(x.shape[0], 3)
    lay, mask = g.layout, [1.0] * g.n_levels
    args = (list(lay.resolutions), list(lay.sizes), list(lay.offsets), list(lay.dense), mask, g.n_levels)
    table = g.table.detach()

    def table_grads():  # the kernel's scatters, from fixed inputs
        det = torch.are_deterministic_algorithms_enabled()
        _, jac = torch.ops.softnerf_hash.forward(x, table, *args, True)
        _, gt = torch.ops.softnerf_hash.backward(G, x, table, None, *args, False, True, det)
        _, dt, _ = torch.ops.softnerf_hash.double_backward(
            V, None, G, x, table, jac, *args, False, True, False, det
        )
        return gt, dt

    g.kernel = "on"
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one, one_t = _eikonal_grads(g, x, head), table_grads()
        torch.set_num_threads(2)  # <= 4 levels: whole levels per thread, no atomics
        two, two_t = _eikonal_grads(g, x, head), table_grads()
        torch.set_num_threads(8)  # more threads than levels: levels split between threads, atomic adds
        eight, eight_t = _eikonal_grads(g, x, head), table_grads()
        torch.use_deterministic_algorithms(True)
        try:
            det_t = table_grads()
        finally:
            torch.use_deterministic_algorithms(False)
    finally:
        torch.set_num_threads(before)
    for a, b, c in zip(one, two, eight):
        _close(b, a)
        _close(c, a)
    for a, b, c, d in zip(one_t, two_t, eight_t, det_t):
        assert torch.equal(a, b) and torch.equal(a, d)  # each level's rows summed in point order
        _close(c, a)  # atomic adds: another order


def test_selection_state_dict_and_other_devices(kernel, monkeypatch):
    g = _grid()
    x = torch.rand(10, 3)
    assert set(g.state_dict()) == {"table", "level_mask"}  # unchanged: old checkpoints load
    monkeypatch.setenv(hash_kernel.ENV_VAR, "off")
    assert not g.uses_kernel(x)
    monkeypatch.setenv(hash_kernel.ENV_VAR, "auto")
    assert g.uses_kernel(x)
    g.kernel = "off"  # the module's own choice wins
    assert not g.uses_kernel(x)
    g.kernel = None
    assert not g.uses_kernel(x.double())  # a dtype the table does not have: torch promotes, the kernel not
    assert not g.uses_kernel(torch.rand(10, 3, device="meta"))  # not CPU: the torch path
    assert not _grid(features_per_level=17, n_levels=2).uses_kernel(x)  # > 16 features: the torch path
    monkeypatch.setenv(hash_kernel.ENV_VAR, "fast")
    with pytest.raises(ValueError, match="SOFTNERF_HASH_KERNEL"):
        g.uses_kernel(x)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_tensors_take_the_torch_path():
    g = _grid().cuda()
    x = torch.rand(100, 3, device="cuda")
    assert not g.uses_kernel(x)
    assert g(x).shape == (100, g.output_dim)


def test_fallback_when_the_build_fails(monkeypatch, caplog):
    """No compiler: the torch path, one logged warning, no crash; "on" raises."""

    def no_compiler():
        raise RuntimeError("Error building extension: c++: command not found")

    monkeypatch.setattr(hash_kernel, "_loaded", False)
    monkeypatch.setattr(hash_kernel, "_error", None)
    monkeypatch.setattr(hash_kernel, "_build", no_compiler)
    monkeypatch.setenv(hash_kernel.ENV_VAR, "auto")
    g = _grid()
    x = torch.rand(50, 3, requires_grad=True)
    with caplog.at_level(logging.WARNING, logger="softnerf.model.hash_kernel"):
        out = g(x)
        out.sum().backward()
        g(x)
    warnings = [r for r in caplog.records if r.name == "softnerf.model.hash_kernel"]
    assert len(warnings) == 1 and "pure-PyTorch" in warnings[0].getMessage()
    assert torch.equal(out, g.forward_torch(x))
    g.kernel = "on"
    with pytest.raises(RuntimeError, match="unavailable"):
        g(x)


def test_twenty_tiny_training_steps_kernel_vs_torch(kernel, tmp_path):
    """Same seed, same batches: the losses of the two paths agree to float32 rounding (they are not
    bitwise equal: the kernel sums in another order). Tolerance: 1e-4 relative per step."""
    from softnerf.data import load_dataset, simulate_dataset
    from softnerf.train.trainer import Trainer

    root = simulate_dataset(tmp_path / "d", preset="tiny", configs=3, views=4, test_configs=1, seed=3,
                            progress=False)  # fmt: skip
    dataset = load_dataset(root)
    threads = torch.get_num_threads()
    losses = {}
    try:
        for mode in ("off", "on"):
            cfg = tiny()
            cfg.train.threads = 1
            cfg.field.init_fit_steps = 10
            cfg.train.coarse_iters = 0
            cfg.train.start_levels = 2
            cfg.train.level_every = 5  # all 4 levels on within the 20 steps
            trainer = Trainer(cfg, dataset, out=None, device="cpu", progress=False)
            trainer.net.hash_grid.kernel = mode
            losses[mode] = torch.tensor([trainer.step().loss for _ in range(20)], dtype=torch.float64)
            if mode == "on":
                assert trainer.net.hash_grid.uses_kernel(torch.zeros(1, 3))
    finally:
        torch.set_num_threads(threads)
    rel = ((losses["on"] - losses["off"]).abs() / losses["off"].abs()).max()
    print(f"largest relative loss difference over 20 steps: {float(rel):.2e}")
    assert rel < 1e-4, (rel, losses)


def _kernel_env(tmp_path, **extra):
    env = dict(os.environ, SOFTNERF_KERNEL_DIR=str(tmp_path / "kernels"), **extra)
    return env


_BUILD = "from softnerf.model.hash_kernel import available; import sys; sys.exit(0 if available() else 3)"


def test_a_build_killed_half_way_does_not_hang_the_next_command(tmp_path):
    """The first-hour hazard: killing a process while it builds leaves torch's `lock` file behind, and
    every later load used to wait on it forever. The next command must build and load the kernel."""
    if not hash_kernel.available():
        pytest.skip("the fused CPU hash-grid kernel cannot be built here")
    env = _kernel_env(tmp_path, SOFTNERF_HASH_KERNEL="on")
    folder = tmp_path / "kernels" / f"{hash_kernel._EXT_NAME}_{hash_kernel._build_tag()}"
    first = subprocess.Popen([sys.executable, "-c", _BUILD], env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not (folder / "lock").exists():
            assert first.poll() is None, "the build ended before it could be killed"
            assert time.monotonic() < deadline, "the build never took torch's lock"
            time.sleep(0.05)
        time.sleep(1.0)  # half-way: the compiler is running
    finally:
        os.killpg(first.pid, signal.SIGKILL)  # Ctrl-C kills the whole group: python, ninja, the compiler
        first.wait()
    assert (folder / "lock").exists()  # the hazard is there: torch's baton was left behind
    second = subprocess.run(
        [sys.executable, "-c", _BUILD], env=env, capture_output=True, text=True, timeout=400
    )
    assert second.returncode == 0, second.stderr[-2000:]
    assert not (folder / "lock").exists()


@pytest.mark.parametrize("mode, rc", [("auto", 3), ("on", 1)])
def test_waiting_for_another_build_is_said_and_bounded(tmp_path, mode, rc):
    """While another process holds the build lock, a load says so in one line, naming the switch, and
    gives up after SOFTNERF_KERNEL_WAIT seconds: "auto" falls back to the torch path, "on" fails."""
    env = _kernel_env(tmp_path, SOFTNERF_HASH_KERNEL=mode, SOFTNERF_KERNEL_WAIT="1")
    folder = tmp_path / "kernels" / f"{hash_kernel._EXT_NAME}_{hash_kernel._build_tag()}"
    folder.mkdir(parents=True)
    with filelock.FileLock(str(folder) + ".build-lock"):
        code = _BUILD if mode == "auto" else _BUILD.replace("available()", "available(required=True)")
        code = "import logging; logging.basicConfig(level=logging.WARNING); " + code
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
        )
    assert out.returncode == rc, out.stderr[-2000:]
    assert "waiting for another process to build" in out.stderr and "SOFTNERF_HASH_KERNEL=off" in out.stderr
    if mode == "auto":
        assert "pure-PyTorch" in out.stderr


def test_kernel_wait_is_checked(monkeypatch):
    monkeypatch.setenv(hash_kernel.WAIT_VAR, "soon")
    with pytest.raises(ValueError, match="SOFTNERF_KERNEL_WAIT"):
        hash_kernel._wait_limit()


def test_each_environment_has_its_own_build_folder(monkeypatch):
    monkeypatch.delenv(hash_kernel.DIR_VAR, raising=False)
    folder = hash_kernel.kernel_dir()
    if sys.prefix != sys.base_prefix:
        assert Path(sys.prefix) in folder.parents
    assert "torch_extensions" not in str(folder)
