"""Softplus with sharpness beta for the SDF decoder, on the fused CPU loops of `csrc/softplus.cpp`.

In a training step, the decoder's Softplus runs three times: forward, backward, and the backward's
backward of the Eikonal term (Eq. 7). Torch builds the last two from several elementwise passes
(sigmoid, its backward, products). The fused loops do each in one vectorised pass.

`Softplus` is a drop-in `nn.Softplus` (same repr, no state). It takes the fused path for contiguous
float32 CPU tensors when the kernel library is built (softnerf.model.hash_kernel: SOFTNERF_HASH_KERNEL
switches it as it switches the hash grid), and torch's softplus otherwise (CUDA, float64, the "off"
mode). Autograd: `SoftplusFunction`'s backward is `SoftplusBackward`, itself a Function whose backward
is the fused second derivative, so `torch.autograd.grad(..., create_graph=True)` works. Third
derivatives are not supported.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from softnerf.model import hash_kernel


class SoftplusFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, beta: float) -> torch.Tensor:
        ctx.save_for_backward(x)
        ctx.beta = beta
        return torch.ops.softnerf_act.softplus_forward(x, beta)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (x,) = ctx.saved_tensors
        return SoftplusBackward.apply(grad.contiguous(), x, ctx.beta), None


class SoftplusBackward(torch.autograd.Function):
    """(grad, x) -> grad * sigmoid(beta x), the derivative of softplus applied to `grad`."""

    @staticmethod
    def forward(ctx, grad: torch.Tensor, x: torch.Tensor, beta: float) -> torch.Tensor:
        ctx.save_for_backward(grad, x)
        ctx.beta = beta
        return torch.ops.softnerf_act.softplus_backward(grad, x, beta)

    @staticmethod
    @once_differentiable
    def backward(ctx, gg: torch.Tensor):
        grad, x = ctx.saved_tensors
        d_grad, d_x = torch.ops.softnerf_act.softplus_double_backward(gg.contiguous(), grad, x, ctx.beta)
        return d_grad, d_x, None


def fused_applies(x: torch.Tensor) -> bool:
    """Whether the fused loops take this tensor (a built kernel, float32, CPU, contiguous)."""
    if x.device.type != "cpu" or x.dtype != torch.float32 or not x.is_contiguous():
        return False
    mode = hash_kernel.kernel_mode()
    return mode != "off" and hash_kernel.available(required=mode == "on")


class Softplus(nn.Softplus):
    """nn.Softplus(beta) on the fused CPU loops where they apply (see the module docstring). torch's
    `threshold` (linear above it) is not used by the fused path, which is exact at every x."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not fused_applies(x):
            return super().forward(x)
        if torch.is_grad_enabled() and x.requires_grad:
            return SoftplusFunction.apply(x, float(self.beta))
        return torch.ops.softnerf_act.softplus_forward(x, float(self.beta))


__all__ = ["Softplus", "SoftplusBackward", "SoftplusFunction", "fused_applies"]
