"""The actor's gradient through the reverse chain, written by hand (eq. 13; issue #12).

Eq. 13 differentiates the critics' return samples with respect to the action only: their weights are detached.
Through autograd, the T-step chain of the N-member ensemble records about 14 nodes per step (the actor loss: 203
nodes; 66 with this backward), each keeping its inputs for a backward that also computes what is not needed. The backward needs far less: the action enters the chain
only through the condition c = W_c [s, a] + b, the first-layer term that is the same at every step, so

    d Z / d c = sum over steps t of d Z / d h_1(t),   h_1(t) = c + W_t time(t) + w_x x_t   (the first pre-activation),

and d Z / d h_1(t) comes from walking the steps back: per step and hidden layer one transposed matmul and one
product with the activation's derivative, kept from the forward pass (one fused Mish kernel returns value and
derivative), plus the clip mask and the posterior step's two coefficients. Autograd carries d Z / d c on to (s, a)
(one matmul) and through the location head, which is outside the chain. Every (member, sample, batch) row of the
chain evolves on its own, and eq. 13's min over the critics passes the gradient to the selected member's row alone:
on a CPU the backward walks only the rows that reach the loss with a gradient (with two critics, half the rows and
half the backward's matmuls; exact, since a row without one contributes zero), on a GPU every row (finding the rows
would synchronise the host and break CUDA-graph capture).

The fast path covers :class:`~torchrl_vdrl.denoiser.DenoisingMLP` with Mish activations (the paper's) in the
stacked ensemble, whenever the weights are detached and a gradient is asked for (and the reverse variance is a
constant per step, not an adaptive one, whose noise scale depends on the action too); anything else runs the autograd
path of :meth:`DiffusionCritic.reverse_chain`, which stays the reference (``tests/test_chain_gradient.py`` checks
that both give the same values and gradients).
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

from .activations import Mish, _transformed, mish_and_derivative
from .schedule import NoiseSchedule

_enabled = True
# The backward walks only the rows with a gradient on a CPU, where finding them (a host-side index) is free; on a GPU
# it would be a synchronisation and would break CUDA-graph capture, so there every row is walked.
_select_rows = True


@contextlib.contextmanager
def dense_chain_backward() -> Iterator[None]:
    """Inside this block the hand-written backward walks every row of the chain, as it does on a GPU, also on a CPU
    (for checks and for ``benchmarks/update_speed.py``'s comparison); outside it, on a CPU, it walks only the rows
    that reach the loss with a gradient (eq. 13's min: the selected critic's)."""
    global _select_rows
    previous, _select_rows = _select_rows, False
    try:
        yield
    finally:
        _select_rows = previous


@contextlib.contextmanager
def autograd_reverse_chain() -> Iterator[None]:
    """Inside this block every reverse chain is differentiated by autograd, the reference path (for checks and
    for ``benchmarks/update_speed.py``'s comparison); outside it the hand-written backward is used where it applies."""
    global _enabled
    previous, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = previous


class _ChainWithConditionGradient(torch.autograd.Function):
    """u_0 of the reverse chain from the condition; the backward returns d u_0 / d condition only."""

    @staticmethod
    def forward(
        ctx,
        condition: torch.Tensor,  # [N, 1, B, W]
        layers: list[tuple[torch.Tensor, torch.Tensor]],  # the body's Linear layers: weight [N, out, in], bias [N, out]
        input_weight: torch.Tensor,  # [N, W, 1]: the x_t column of the first layer
        time_features: torch.Tensor,  # [T, N, 1, 1, W]
        noise: torch.Tensor,  # [noise_draws, N, K, B, 1]
        schedule: NoiseSchedule,
        clip: float | None,
        x0_weights: list[float],  # w_t, the weight of x_t in the implied x_0 (DiffusionCritic.x0_weights)
    ) -> torch.Tensor:
        num_steps = schedule.num_steps  # noise holds noise_draws tensors: T, T + 1 or, for DDIM, x_T alone
        _, n, k, b, _ = noise.shape
        x_weight = input_weight.view(n, 1, 1, -1)
        x = noise[0]
        derivatives: list[list[torch.Tensor]] = []
        masks: list[torch.Tensor] = []
        for t in reversed(range(num_steps)):
            h = torch.addcmul(condition + time_features[t], x, x_weight).view(n, k * b, -1)
            step_derivatives = []
            for weight, bias in layers:  # the body is (activation, Linear) pairs, see DenoisingMLP
                h, derivative = mish_and_derivative(h)
                step_derivatives.append(derivative)
                h = torch.baddbmm(bias.unsqueeze(-2), h, weight.transpose(-1, -2))
            derivatives.append(step_derivatives)
            # The step of DiffusionCritic.reverse_chain: x_0 from the noise prediction, clip, posterior draw.
            sqrt_ratio = schedule.reverse_coefficients[t][1]
            x0 = torch.add(x * x0_weights[t], h.view(n, k, b, 1), alpha=-sqrt_ratio)
            if clip is not None:
                masks.append((x0 >= -clip) & (x0 <= clip))  # where clamp passes the gradient, as torch's does
                x0 = x0.clamp(-clip, clip)
            x = schedule.posterior_step(x0, x, t, schedule.step_noise(noise, t))
        ctx.layers, ctx.input_weight, ctx.coefficients = layers, input_weight, schedule.reverse_coefficients
        ctx.x0_weights = x0_weights
        ctx.derivatives, ctx.masks, ctx.shape = derivatives, masks, (num_steps, n, k, b)
        return x

    @staticmethod
    def backward(ctx, grad_output: torch.Tensor):
        if _select_rows and grad_output.device.type == "cpu":
            return _backward_nonzero_rows(ctx, grad_output), None, None, None, None, None, None, None
        num_steps, n, k, b = ctx.shape
        grad = grad_output  # d L / d x_{t-1}, [N, K, B, 1]
        grad_condition = None
        # The forward ran t = T-1 ... 0 (its list index T-1-t); walk back from t = 0.
        for t in range(num_steps):
            index = num_steps - 1 - t
            _, sqrt_ratio, coef1, coef2, _ = ctx.coefficients[t]
            grad_x0 = grad * coef1
            if ctx.masks:
                grad_x0 = grad_x0 * ctx.masks[index]
            grad_x = torch.add(grad * coef2, grad_x0, alpha=ctx.x0_weights[t])
            h = (grad_x0 * -sqrt_ratio).view(n, k * b, 1)  # d L / d residual
            for (weight, _), derivative in zip(reversed(ctx.layers), reversed(ctx.derivatives[index])):
                # Through the Linear, then the activation; the output layer's single row is an outer product, which
                # a broadcast product computes several times faster than a batched matmul with inner size 1.
                h = h * weight if weight.shape[-2] == 1 else torch.bmm(h, weight)
                h = h.mul_(derivative)
            grad_x = grad_x.add_(torch.bmm(h, ctx.input_weight).view(n, k, b, 1))
            step_condition = h.view(n, k, b, -1).sum(1, keepdim=True)
            grad_condition = step_condition if grad_condition is None else grad_condition.add_(step_condition)
            grad = grad_x
        return grad_condition, None, None, None, None, None, None, None


def _backward_nonzero_rows(ctx, grad_output: torch.Tensor) -> torch.Tensor:
    """The backward above, walked only along the chains whose incoming gradient is not zero.

    Each (member, sample, batch) row of the chain evolves on its own, so a row that reaches the loss with a zero
    gradient contributes exactly zero to d L / d condition. Eq. 13's min over the critics passes the gradient to
    the selected member alone: with two critics, half the rows, so half the backward's matmuls (one ``mm`` per
    member on its own rows instead of one ``bmm`` over all). The gradient of h_1 is summed over the steps per row
    and added to the condition's gradient once, at the end."""
    num_steps, n, k, b = ctx.shape
    grad_condition = grad_output.new_zeros(n, 1, b, ctx.input_weight.shape[-2])
    for member in range(n):
        rows = grad_output[member].reshape(k * b).nonzero().squeeze(-1)
        if rows.numel() == 0:
            continue
        grad = grad_output[member].reshape(k * b, 1).index_select(0, rows)
        layers = [weight[member] for weight, _ in reversed(ctx.layers)]
        input_weight = ctx.input_weight[member]
        total = None  # d L / d h_1 summed over the steps, per row
        for t in range(num_steps):
            index = num_steps - 1 - t
            _, sqrt_ratio, coef1, coef2, _ = ctx.coefficients[t]
            grad_x0 = grad * coef1
            if ctx.masks:
                grad_x0 = grad_x0 * ctx.masks[index][member].reshape(k * b, 1).index_select(0, rows)
            grad_x = torch.add(grad * coef2, grad_x0, alpha=ctx.x0_weights[t])
            h = grad_x0 * -sqrt_ratio
            for weight, derivative in zip(layers, reversed(ctx.derivatives[index])):
                h = h * weight if weight.shape[-2] == 1 else torch.mm(h, weight)
                h = h.mul_(derivative[member].index_select(0, rows))
            grad_x = grad_x.add_(torch.mm(h, input_weight))
            total = h if total is None else total.add_(h)
            grad = grad_x
        grad_condition[member, 0].index_add_(0, rows % b, total)
    return grad_condition


def _body_layers(body: nn.Sequential) -> list[int] | None:
    """Indices of the body's Linear layers when it is (Mish, Linear) pairs, else ``None``."""
    modules = list(body)
    if len(modules) % 2:
        return None
    for activation, linear in zip(modules[::2], modules[1::2]):
        if not isinstance(activation, (Mish, nn.Mish)) or not isinstance(linear, nn.Linear):
            return None
    return list(range(1, len(modules), 2))


def chain_by_hand(
    body: nn.Sequential,
    params,
    condition: torch.Tensor,
    time_features: torch.Tensor,
    noise: torch.Tensor,
    schedule: NoiseSchedule,
    clip: float | None,
    x0_weights: list[float],
) -> torch.Tensor | None:
    """The reverse chain's u_0 (``[N, K, B, 1]``) with the hand-written backward, or ``None`` where it does not
    apply (another activation, weights that need a gradient, no gradient asked for, inside ``torch.compile`` or
    ``torch.vmap``, or inside :func:`autograd_reverse_chain`): the caller then runs the autograd path.

    ``params`` are the stacked denoiser weights of ``torchrl_vdrl.ensemble``; shapes as there. ``x0_weights`` are the
    critic's weights of x_t in the implied x_0 (:attr:`DiffusionCritic.x0_weights`, set by its prior).
    """
    if not (_enabled and torch.is_grad_enabled() and condition.requires_grad) or schedule.adaptive_variance:
        return None  # (an adaptive reverse variance depends on the action too: autograd differentiates it)
    if _transformed():
        return None  # the surrounding transform differentiates the plain ops better than it traces this function
    indices = _body_layers(body)
    if indices is None or time_features.requires_grad:
        return None
    tensors = [params.get(("input_layer", "weight"))]
    layers = []
    for index in indices:
        weight, bias = params.get(("body", str(index), "weight")), params.get(("body", str(index), "bias"))
        tensors += [weight, bias]
        layers.append((weight, bias))
    if any(tensor.requires_grad for tensor in tensors):
        return None
    return _ChainWithConditionGradient.apply(condition, layers, tensors[0], time_features, noise, schedule, clip,
                                             x0_weights)
