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
Pendulum: Q near -1e18 after 2 000 updates). So the normaliser also keeps target statistics, which
target critics de-normalise with (``denormalize(x, target=True)``), and they must move exactly as the
target weights do. They are therefore TorchRL *target parameters*: ``statistics`` (loc, var) and
``target_statistics`` are ``TensorDictParams`` that :class:`~torchrl_vdrl.VDRLLoss` registers as
``return_normalizer_params`` / ``target_return_normalizer_params``, so whatever target updater steps the
loss (``SoftUpdate`` at any tau, ``HardUpdate``, one step per several loss calls) moves the statistics in
the same step by the same rule, and a loss called for evaluation only moves nothing. TorchRL's updaters
follow only sources that require grad: that is the one reason the loc and var buffers are flagged
``requires_grad``. They are not parameters, and never trained by gradient (every read is detached).
The first batch of targets also sets the target statistics (the targets start as copies of a critic
that has seen no return yet).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictParams
from torch import nn


class ReturnNormalizer(nn.Module):
    """Running location and scale of the critic's training targets.

    Args:
        momentum: the weight of a new batch once the warm-up average is over, in (0, 1].
        min_scale: lower bound of ``scale``, so that constant targets do not divide by zero.
        enabled: ``False`` makes the map the identity (``loc = 0``, ``scale = 1``, never updated),
            which is the DDPM of the paper taken literally.
    """

    def __init__(self, momentum: float = 0.01, min_scale: float = 1e-2, enabled: bool = True) -> None:
        super().__init__()
        if not 0 < momentum <= 1:
            raise ValueError(f"momentum must lie in (0, 1], got {momentum!r}.")
        if not min_scale > 0:
            raise ValueError(f"min_scale must be > 0, got {min_scale!r}.")
        self.momentum = momentum
        self.min_scale = min_scale
        self.enabled = enabled
        # Buffers flagged requires_grad only so that TorchRL's target updaters follow them (see the module doc):
        # not parameters (no optimiser sees them), and every read is detached.
        self.statistics = TensorDictParams(
            TensorDict(loc=torch.zeros(()).requires_grad_(), var=torch.ones(()).requires_grad_()), no_convert=True
        )
        self.target_statistics = TensorDictParams(TensorDict(loc=torch.zeros(()), var=torch.ones(())), no_convert=True)
        self.register_buffer("count", torch.zeros(()))

    @property
    def loc(self) -> torch.Tensor:
        return self.statistics["loc"].detach()

    @property
    def var(self) -> torch.Tensor:
        return self.statistics["var"].detach()

    @property
    def target_loc(self) -> torch.Tensor:
        return self.target_statistics["loc"]

    @property
    def target_var(self) -> torch.Tensor:
        return self.target_statistics["var"]

    @property
    def scale(self) -> torch.Tensor:
        return self.var.sqrt().clamp_min(self.min_scale)

    @property
    def target_scale(self) -> torch.Tensor:
        return self.target_var.sqrt().clamp_min(self.min_scale)

    @torch.no_grad()
    def update_(self, target: torch.Tensor) -> None:
        """Folds one batch of raw targets into the online statistics (no-op when disabled); the target statistics
        move only with the target networks, but for the first batch, which sets them."""
        if not self.enabled:
            return
        loc, var = self.loc, self.var  # detached views: the in-place updates below reach the parameters
        target = target.detach().to(loc.dtype)
        batch_var, batch_mean = torch.var_mean(target, correction=0)
        w = (1 / (self.count + 1)).clamp_min(self.momentum)
        delta = batch_mean - loc
        var.copy_((1 - w) * var + w * batch_var + w * (1 - w) * delta.square())
        loc.add_(w * delta)
        first = (self.count == 0).to(loc.dtype)  # branch-free: no host sync
        self.target_loc.lerp_(loc, first)
        self.target_var.lerp_(var, first)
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
        return f"momentum={self.momentum}, min_scale={self.min_scale}, enabled={self.enabled}"
