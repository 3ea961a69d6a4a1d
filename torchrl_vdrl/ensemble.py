"""N value-diffusion critics evaluated as one vmapped call (double value diffusion, sec. 3.2).

The members share one module structure (the first critic's denoiser, schedule and normaliser);
their denoiser weights are stacked along a leading dimension of size N and swapped in with
``TensorDict.to_module`` inside ``torch.vmap``. Noise is drawn with ``randomness="different"``, so every
member runs its own reverse chain. Schedule and normaliser are *not* vmapped: all members, online and
target, diffuse in the same normalised space.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .critic import DiffusionCritic


def ensemble_sample(
    critic: DiffusionCritic,
    params: TensorDictBase,
    observation: torch.Tensor,
    action: torch.Tensor,
    num_samples: int = 1,
) -> torch.Tensor:
    """Return samples of every member, shape ``[N, num_samples, *batch, 1]``.

    ``params`` holds the N members' denoiser weights, stacked along dim 0.
    """

    def member(member_params: TensorDictBase) -> torch.Tensor:
        with member_params.to_module(critic.denoiser, preserve_module_state=False):
            return critic.sample(observation, action, num_samples)

    return torch.vmap(member, randomness="different")(params)


def ensemble_denoising_loss(
    critic: DiffusionCritic,
    params: TensorDictBase,
    observation: torch.Tensor,
    action: torch.Tensor,
    target_return: torch.Tensor,
    *,
    per_member_targets: bool = False,
) -> torch.Tensor:
    """Eq. 10 for every member, shape ``[N, *batch]``.

    ``target_return`` is ``[*batch, 1]`` (one target for all members) or, with
    ``per_member_targets=True``, ``[N, *batch, 1]``. The normaliser is left untouched: update it once,
    outside the vmapped call, with :meth:`ReturnNormalizer.update_`.
    """

    def member(member_params: TensorDictBase, target: torch.Tensor) -> torch.Tensor:
        with member_params.to_module(critic.denoiser, preserve_module_state=False):
            return critic.denoising_loss(observation, action, target, update_normalizer=False)

    in_dims = (0, 0 if per_member_targets else None)
    return torch.vmap(member, in_dims=in_dims, randomness="different")(params, target_return)
