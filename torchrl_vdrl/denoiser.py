"""The noise predictor eps_theta(x_t, t, s, a) of the value diffusion model (eq. 10).

The architecture follows Diffusion-QL's MLP denoiser with the paper's sizes (Table 3: two hidden
layers of 256 units, Mish): a sinusoidal embedding of t passed through a small Mish MLP, concatenated
with the noisy return x_t and the conditioning (s, a), then the hidden layers.

The first layer acts on a concatenation ``[x_t, time, s, a]``; it is stored as three blocks so that
the reverse chain can compute the (s, a) block once per chain and the time block once per step index,
instead of T times per sample. ``forward`` computes exactly the concatenated layer.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from .activations import Mish, activation_with_tangent


class SinusoidalTimeEmbedding(nn.Module):
    """The transformer position embedding of an integer diffusion step: [sin(t w_k), cos(t w_k)]."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"time_embed_dim must be an even integer >= 2, got {dim!r}.")
        half = dim // 2
        scale = math.log(10000) / max(half - 1, 1)
        self.register_buffer("frequencies", torch.exp(-scale * torch.arange(half, dtype=torch.float32)))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.embed(t, self.frequencies)

    @staticmethod
    def embed(t: torch.Tensor, frequencies: torch.Tensor) -> torch.Tensor:
        """``[*t.shape, dim]`` from given ``frequencies`` (``[..., dim / 2]``, broadcast against ``t``): the
        ensemble's fast path passes every member's stacked buffer."""
        angles = t.to(frequencies.dtype).unsqueeze(-1) * frequencies
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


LOCATION_INITS = ("zero", "default")


def has_location_head(denoiser: nn.Module) -> bool:
    """Whether ``denoiser`` centres its chain on a learned location m(s, a) (``DenoisingMLP(location_head=True)``)."""
    return getattr(denoiser, "location_net", None) is not None


class DenoisingMLP(nn.Module):
    """eps_theta(x_t, t, s, a): predicts the noise that was added to a (normalised) return sample.

    Args:
        observation_dim: size of the last dimension of the observation.
        action_dim: size of the last dimension of the action.
        num_cells: widths of the hidden layers; the paper uses ``(256, 256)``.
        activation: the hidden activation class; the paper uses Mish for the value networks. The default
            is :class:`torchrl_vdrl.activations.Mish`, ``nn.Mish`` computed through one exponential.
        time_embed_dim: size of the sinusoidal embedding of t (Diffusion-QL uses 16).
        location_head: give the denoiser a location m(s, a), an MLP of (s, a) alone with the same cells,
            around which it denoises (see :class:`DiffusionCritic`). ``False``: the plain conditional MLP.
        location_init: how m(s, a)'s output layer starts: ``"zero"`` (an untrained critic is centred on the
            normaliser's mean) or ``"default"`` (PyTorch's default init, as every other layer, so that m's
            hidden layers get a gradient from the first update).
        learned_variance: a second output beside the noise residual, the log of Var[x_0 | x_t] relative to N(0, 1)
            data's, for ``NoiseSchedule(reverse_variance="learned")`` (see :class:`DiffusionCritic`); outputs are
            then ``[..., 2]``: residual, log-variance offset.

    Examples:
        >>> net = DenoisingMLP(observation_dim=3, action_dim=2)
        >>> eps = net(torch.randn(5, 1), torch.randint(0, 10, (5,)), torch.randn(5, 3), torch.randn(5, 2))
        >>> eps.shape
        torch.Size([5, 1])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        num_cells: Sequence[int] = (256, 256),
        activation: type[nn.Module] = Mish,
        time_embed_dim: int = 16,
        location_head: bool = True,
        location_init: str = "zero",
        learned_variance: bool = False,
    ) -> None:
        super().__init__()
        if location_init not in LOCATION_INITS:
            raise ValueError(f"location_init must be one of {LOCATION_INITS}, got {location_init!r}.")
        self.location_init = location_init
        for name, value in (("observation_dim", observation_dim), ("action_dim", action_dim)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        num_cells = tuple(num_cells)
        if not num_cells or any(not isinstance(c, int) or c < 1 for c in num_cells):
            raise ValueError(f"num_cells must be a non-empty sequence of positive integers, got {num_cells!r}.")
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.learned_variance = bool(learned_variance)
        width = num_cells[0]
        self.time_embedding = nn.Sequential(
            SinusoidalTimeEmbedding(time_embed_dim),
            nn.Linear(time_embed_dim, 2 * time_embed_dim),
            activation(),
            nn.Linear(2 * time_embed_dim, time_embed_dim),
        )
        # First layer, split by input block: W [x_t, time, s, a] + b = W_x x_t + W_t time + W_c [s, a] + b.
        self.input_layer = nn.Linear(1, width)
        self.time_layer = nn.Linear(time_embed_dim, width, bias=False)
        self.condition_layer = nn.Linear(observation_dim + action_dim, width, bias=False)
        layers: list[nn.Module] = [activation()]
        for w_in, w_out in zip(num_cells[:-1], num_cells[1:]):
            layers += [nn.Linear(w_in, w_out), activation()]
        layers.append(nn.Linear(num_cells[-1], 2 if self.learned_variance else 1))
        self.body = nn.Sequential(*layers)
        self.location_net: nn.Sequential | None = None
        if location_head:
            head: list[nn.Module] = []
            for w_in, w_out in zip((observation_dim + action_dim, *num_cells), num_cells):
                head += [nn.Linear(w_in, w_out), activation()]
            self.location_net = nn.Sequential(*head, nn.Linear(num_cells[-1], 1))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Re-draws every weight with PyTorch's default initialisation, as a freshly built net has."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                module.reset_parameters()
        # The three blocks of the first layer are one Linear of fan-in 1 + time + |s| + |a|:
        # initialise them with that fan-in, as a single concatenated layer would be.
        fan_in = self.input_layer.in_features + self.time_layer.in_features + self.condition_layer.in_features
        bound = 1 / math.sqrt(fan_in)
        for block in (self.input_layer.weight, self.input_layer.bias, self.time_layer.weight, self.condition_layer.weight):
            nn.init.uniform_(block, -bound, bound)
        # The output layer starts at zero: with DiffusionCritic's prior term an untrained critic samples
        # the standard normal in its normalised space instead of amplified noise (see critic.py).
        # The location starts at zero too unless asked otherwise: the untrained critic is centred on the
        # normaliser's mean.
        outputs = [self.body[-1]]
        if self.location_net is not None and self.location_init == "zero":
            outputs.append(self.location_net[-1])
        for output in outputs:
            nn.init.zeros_(output.weight)
            nn.init.zeros_(output.bias)

    def condition(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The first-layer contribution of (s, a) and the first-layer bias, shape ``[*batch, width]``;
        constant along a chain."""
        self.check_inputs(observation, action)
        return torch.nn.functional.linear(
            torch.cat([observation, action], dim=-1), self.condition_layer.weight, self.input_layer.bias
        )

    def location(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """m(s, a), shape ``[*batch, 1]``, in the normalised return space; ``None`` without a location head."""
        if self.location_net is None:
            return None
        self.check_inputs(observation, action)
        return self.location_net(torch.cat([observation, action], dim=-1))

    def check_inputs(self, observation: torch.Tensor, action: torch.Tensor) -> None:
        """Raises ``ValueError`` naming the mismatch unless (s, a) have this denoiser's sizes and one batch shape."""
        if observation.shape[-1:] != (self.observation_dim,):
            raise ValueError(
                f"observation has shape {tuple(observation.shape)}, but the denoiser expects a last "
                f"dimension of observation_dim={self.observation_dim}."
            )
        if action.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"action has shape {tuple(action.shape)}, but the denoiser expects a last "
                f"dimension of action_dim={self.action_dim}."
            )
        if observation.shape[:-1] != action.shape[:-1]:
            raise ValueError(
                f"observation batch shape {tuple(observation.shape[:-1])} and action batch shape "
                f"{tuple(action.shape[:-1])} differ."
            )

    def time_features(self, t: torch.Tensor) -> torch.Tensor:
        """The first-layer contribution of the step index t, shape ``[*t.shape, width]``."""
        return self.time_layer(self.time_embedding(t))

    def denoise(self, x_t: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """The output from ``features = condition(s, a) + time_features(t)``, broadcast against ``x_t``.

        The x_t block of the first layer has one input: an outer product, one fused multiply-add.
        """
        return self.body(torch.addcmul(features, x_t, self.input_layer.weight.view(-1)))

    def denoise_with_slope(self, x_t: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``denoise`` and its derivative in ``x_t`` (forward mode by hand: one extra product per layer; what
        ``NoiseSchedule(reverse_variance="tweedie")`` reads the x_0 variance from), both differentiable by autograd."""
        weight = self.input_layer.weight.view(-1)
        h = torch.addcmul(features, x_t, weight)
        tangent = weight.expand_as(h)
        for layer in self.body:
            if isinstance(layer, nn.Linear):
                h, tangent = layer(h), torch.nn.functional.linear(tangent, layer.weight)
            else:
                h, tangent = activation_with_tangent(layer, h, tangent)
        return h, tangent

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, observation: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        return self.denoise(x_t, self.condition(observation, action) + self.time_features(t))
