"""Return normalisation: the affine map between raw returns and the space the DDPM diffuses in.

The paper is silent on it, but a 10-step DDPM whose chain starts from N(0, 1) cannot produce MuJoCo
returns in the thousands. We therefore diffuse ``(Z - loc) / scale``, where ``loc`` and ``scale`` are
running statistics of the *Bellman targets* the critic is trained on (Diffusion-QL normalises its
data to [-1, 1] offline; online, the data moves, so the statistics must move with it).

Update rule, per training batch of targets with mean m_b and variance v_b: a weight
``w = max(1 / (n + 1), momentum)`` (an exact running average over the first 1 / momentum batches, then
an exponential moving average with time constant 1 / momentum batches), and the weighted combination
of two distributions:

    loc   <- loc + w (m_b - loc)
    var   <- (1 - w) var + w v_b + w (1 - w) (m_b - loc_old)^2

``scale = max(sqrt(var), min_scale)``. The update is branch-free tensor arithmetic: no host sync.

Why the moving average matters: the returns of an RL agent start near 0 and grow by bootstrapping.
Slowly adapting statistics pinned to the first tiny targets, combined with clipping in the normalised
space, cap the representable returns, and the critic's estimates stall far below the truth (see the
project's DESIGN notes). With ``momentum = 0.01`` the statistics lag the targets by ~100 updates, far
faster than the ~1 / (1 - gamma) target-network generations over which values grow.

Target copies: a target critic is a Polyak average of the online critic's weights, and those weights
were trained to produce *normalised* returns under the statistics of their time. De-normalising its
samples with the *current* statistics amplifies them by scale_now / scale_then: while returns grow,
scale grows, the amplified targets widen, scale grows faster, and the estimates run away (seen on
Pendulum: Q near -1e18 after 2 000 updates). So the normaliser also keeps ``target_loc`` and
``target_var``, the Polyak averages of ``loc`` and ``var`` with the rate of the target networks
(``target_rate``, the paper's tau = 0.005), updated once per ``update_`` as SoftUpdate updates the
weights once per step; target critics de-normalise with them (``denormalize(x, target=True)``).
"""
from __future__ import annotations

import torch
from torch import nn


class ReturnNormalizer(nn.Module):
    """Running location and scale of the critic's training targets.

    Args:
        momentum: the weight of a new batch once the warm-up average is over, in (0, 1].
        min_scale: lower bound of ``scale``, so that constant targets do not divide by zero.
        enabled: ``False`` makes the map the identity (``loc = 0``, ``scale = 1``, never updated),
            which is the DDPM of the paper taken literally.
    """

    def __init__(
        self, momentum: float = 0.01, min_scale: float = 1e-2, enabled: bool = True, target_rate: float = 0.005
    ) -> None:
        super().__init__()
        if not 0 < momentum <= 1:
            raise ValueError(f"momentum must lie in (0, 1], got {momentum!r}.")
        if not 0 < target_rate <= 1:
            raise ValueError(f"target_rate must lie in (0, 1], got {target_rate!r}.")
        self.target_rate = target_rate
        if not min_scale > 0:
            raise ValueError(f"min_scale must be > 0, got {min_scale!r}.")
        self.momentum = momentum
        self.min_scale = min_scale
        self.enabled = enabled
        self.register_buffer("loc", torch.zeros(()))
        self.register_buffer("var", torch.ones(()))
        self.register_buffer("count", torch.zeros(()))
        self.register_buffer("target_loc", torch.zeros(()))
        self.register_buffer("target_var", torch.ones(()))

    @property
    def scale(self) -> torch.Tensor:
        return self.var.sqrt().clamp_min(self.min_scale)

    @property
    def target_scale(self) -> torch.Tensor:
        return self.target_var.sqrt().clamp_min(self.min_scale)

    @torch.no_grad()
    def update_(self, target: torch.Tensor) -> None:
        """Folds one batch of raw targets into the statistics (no-op when disabled)."""
        if not self.enabled:
            return
        target = target.detach().to(self.loc.dtype)
        batch_var, batch_mean = torch.var_mean(target, correction=0)
        w = (1 / (self.count + 1)).clamp_min(self.momentum)
        delta = batch_mean - self.loc
        self.var.copy_((1 - w) * self.var + w * batch_var + w * (1 - w) * delta.square())
        self.loc.add_(w * delta)
        # Polyak average for the target copies; the first batch sets them (the targets start as copies).
        rate = torch.where(self.count == 0, 1.0, self.target_rate)
        self.target_loc.lerp_(self.loc, rate)
        self.target_var.lerp_(self.var, rate)
        self.count.add_(1)

    def normalize(self, value: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return value
        return (value - self.loc) / self.scale

    def denormalize(self, value: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Raw returns from normalised ones, with the target copies' statistics when ``target``."""
        if not self.enabled:
            return value
        if target:
            return value * self.target_scale + self.target_loc
        return value * self.scale + self.loc

    def extra_repr(self) -> str:
        return f"momentum={self.momentum}, min_scale={self.min_scale}, enabled={self.enabled}, target_rate={self.target_rate}"
