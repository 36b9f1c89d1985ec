"""The fused softplus of the SDF decoder against its closed form and against torch's softplus: value,
first and second derivatives (the Eikonal term's double backward), and the cases that fall back."""

from __future__ import annotations

import math

import pytest
import torch

from softnerf.model import hash_kernel
from softnerf.model.activations import Softplus, fused_applies

BETA = 100.0


@pytest.fixture(scope="module")
def kernel():
    if not hash_kernel.available():
        pytest.skip("the fused CPU kernels could not be built here (the fallback is tested below)")


def _closed_form(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """softplus, its derivative and second derivative in float64."""
    t = BETA * x.double()
    s = torch.sigmoid(t)
    value = torch.clamp(t, min=0) / BETA + torch.log1p(torch.exp(-t.abs())) / BETA
    return value, s, BETA * s * (1 - s)


def test_value_and_derivatives_match_the_closed_form(kernel):
    # the decoder's range (|beta x| up to ~20), the far tails, zero, and the exp's underflow limit
    x = torch.cat([torch.linspace(-0.3, 0.3, 20001), torch.tensor([0.0, -5.0, 5.0, -0.87, 0.87, -1e-9])])
    x = x.float().requires_grad_(True)
    assert fused_applies(x)
    y = Softplus(beta=BETA)(x)
    (dy,) = torch.autograd.grad(y.sum(), x, create_graph=True)
    (d2y,) = torch.autograd.grad(dy.sum(), x)
    value, first, second = _closed_form(x.detach())
    assert torch.allclose(y.double(), value, rtol=4e-6, atol=1e-12)
    assert torch.allclose(dy.double(), first, rtol=4e-6, atol=1e-12)
    assert torch.allclose(d2y.double(), second, rtol=2e-5, atol=1e-9)
    assert second.max() == pytest.approx(BETA / 4, rel=1e-6)  # the test sees the curvature's peak


def test_gradients_through_a_decoder_match_torch_softplus(kernel):
    """The Eikonal pattern: dSDF/dx with create_graph, a loss on it, gradients to the weights."""
    torch.manual_seed(0)
    lin1, lin2 = torch.nn.Linear(3, 32), torch.nn.Linear(32, 1)
    x = (torch.rand(500, 3) * 0.2 - 0.1).requires_grad_(True)

    def grads(activation):
        sdf = lin2(activation(lin1(x)))[:, 0]
        (g,) = torch.autograd.grad(sdf.sum(), x, create_graph=True)
        loss = ((g.norm(dim=-1) - 1) ** 2).mean() + sdf.square().mean()
        return [sdf, g, *torch.autograd.grad(loss, [lin1.weight, lin1.bias, lin2.weight, x])]

    fused = grads(Softplus(beta=BETA))
    reference = grads(torch.nn.Softplus(beta=BETA))
    for a, b in zip(fused, reference):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6 * float(b.detach().abs().max()))


def test_float64_cuda_and_off_take_torch_softplus(kernel, monkeypatch):
    x64 = torch.randn(100, dtype=torch.float64, requires_grad=True)
    assert not fused_applies(x64)
    assert torch.autograd.gradcheck(Softplus(beta=BETA), (x64 * 0.01,))  # torch's path, exact maths
    strided = torch.randn(10, 20)[:, ::2]
    assert not fused_applies(strided)
    assert torch.equal(Softplus(beta=BETA)(strided), torch.nn.Softplus(beta=BETA)(strided))
    monkeypatch.setenv(hash_kernel.ENV_VAR, "off")
    assert not fused_applies(torch.randn(4))
    if torch.cuda.is_available():
        assert not fused_applies(torch.randn(4, device="cuda"))


def test_no_autograd_forward_has_no_graph(kernel):
    x = torch.randn(64) * 0.02
    with torch.no_grad():
        y = Softplus(beta=BETA)(x.requires_grad_(True))
    assert not y.requires_grad
    assert torch.allclose(y, torch.nn.functional.softplus(x.detach(), BETA), rtol=4e-6, atol=1e-12)
    assert math.isfinite(float(Softplus(beta=BETA)(torch.tensor([1e30, -1e30])).sum()))
