"""Mish, x * tanh(softplus(x)), computed through a single exponential in fused kernels.

The paper's value networks use Mish, and the reverse chain calls it 2 x T times per critic and chain,
then the actor loss backpropagates through every call: PyTorch's ``F.mish`` (fwd + bwd 0.6 ms on a
[2, 256, 256] tensor, 2-core CPU) made up about a third of a VDRL update. With n = e^x,

    tanh(softplus(x)) = ((1 + n)^2 - 1) / ((1 + n)^2 + 1) = n (n + 2) / (n (n + 2) + 2),

and the derivative reuses n: d/dx mish(x) = t + x (1 - t^2) n / (1 + n), with t = tanh(softplus(x)).
For x > 20, tanh(softplus(x)) = 1 to float precision (and n^2 would overflow float32 past x ~ 44), so x
is clamped at 20 inside the exponential. The values equal ``F.mish`` to float rounding.

Forward and backward are each one ``torch.compile``d elementwise kernel (fwd + bwd 0.16 ms on the
same tensor), compiled on first use; without a gradient (the target's chain) a forward-only kernel writes
the value alone, and ``mish_and_derivative`` returns value and derivative for the reverse chain's backward
written by hand (``chain_gradient.py``); where compilation is unavailable they run as eager tensor ops
(0.3 ms). Inside a whole-graph ``torch.compile`` the same formula runs as plain tensor ops, which the compiler
fuses into its own kernels and differentiates (``F.mish`` there lowers to three transcendentals: a compiled VDRL
update ran 2x slower with it on a CPU, issue #12); inside ``torch.vmap`` the reference ``F.mish`` is used.
"""
from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import nn

_CLAMP = 20.0


def _forward(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    n = torch.exp(x.clamp(max=_CLAMP))
    m = n * (n + 2)
    t = m / (m + 2)
    return x * t, n, t


def _derivative(x: torch.Tensor, n: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    # t + x (1 - t^2) sigmoid(x), with sigmoid(x) = n / (1 + n)
    return torch.addcmul(t, x * (1 - t * t), n / (1 + n))


def _backward(grad_output: torch.Tensor, x: torch.Tensor, n: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return grad_output * _derivative(x, n, t)


def _value(x: torch.Tensor) -> torch.Tensor:
    return _forward(x)[0]  # the compiler drops the unused outputs


def _value_and_derivative(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    y, n, t = _forward(x)
    return y, _derivative(x, n, t)


class _Kernels:
    """The two kernels, compiled on first use for flat tensors of any length (one dynamic-shape kernel
    each, no recompilation per shape). A compiler failure falls back to the eager formulas for the rest
    of the process."""

    forward = staticmethod(torch.compile(_forward, dynamic=True))
    backward = staticmethod(torch.compile(_backward, dynamic=True))
    value = staticmethod(torch.compile(_value, dynamic=True))
    value_and_derivative = staticmethod(torch.compile(_value_and_derivative, dynamic=True))

    @classmethod
    def call(cls, name: str, *args: torch.Tensor):
        try:
            return getattr(cls, name)(*args)
        except Exception as error:  # noqa: BLE001 - any compiler failure means: run eagerly
            warnings.warn(f"torchrl_vdrl: Mish kernels could not be compiled ({error!r}); running them eagerly.")
            cls.forward, cls.backward = staticmethod(_forward), staticmethod(_backward)
            cls.value, cls.value_and_derivative = staticmethod(_value), staticmethod(_value_and_derivative)
            return getattr(cls, name)(*args)


class _MishFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(-1)
        y, n, t = _Kernels.call("forward", flat)
        ctx.save_for_backward(flat, n, t)
        return y.view(x.shape)

    @staticmethod
    def backward(ctx, grad_output: torch.Tensor) -> torch.Tensor:
        return _Kernels.call("backward", grad_output.reshape(-1), *ctx.saved_tensors).view(grad_output.shape)


def _transformed() -> bool:
    return torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active()


def mish(x: torch.Tensor) -> torch.Tensor:
    """x * tanh(softplus(x)), forward and backward each one fused kernel."""
    if _transformed():  # the compiler fuses the one-exponential formula (module docstring); vmap / grad take F.mish
        return _value(x) if torch.compiler.is_compiling() else F.mish(x)
    if not (torch.is_grad_enabled() and x.requires_grad):
        # Forward only (the target's chain, evaluation): one output written instead of three kept for a backward.
        return _Kernels.call("value", x.reshape(-1)).view(x.shape)
    return _MishFunction.apply(x)


def mish_and_derivative(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mish and its derivative at ``x``, one fused kernel, no autograd graph: for a backward written by hand
    (``torchrl_vdrl.chain_gradient``)."""
    y, derivative = _Kernels.call("value_and_derivative", x.detach().reshape(-1))
    return y.view(x.shape), derivative.view(x.shape)


def activation_with_tangent(activation: nn.Module, x: torch.Tensor, tangent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An elementwise ``activation`` at ``x`` and the forward-mode product of its derivative with ``tangent``, both
    differentiable by autograd (plain tensor ops for Mish; ``torch.func.jvp`` for any other activation)."""
    if isinstance(activation, (Mish, nn.Mish)):
        y, n, t = _forward(x)
        return y, tangent * _derivative(x, n, t)
    return torch.func.jvp(activation, (x,), (tangent,))


class Mish(nn.Module):
    """Drop-in replacement for ``nn.Mish`` (same values), about 3x faster on CPU in eager mode."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)
