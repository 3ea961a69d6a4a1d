"""Drawing a ~ pi(. | s) for the target (eq. 11) and the actor loss (eq. 13), with log pi(a | s) when the
entropy term needs it.

The log-probability comes from the actor's *distribution* (``get_dist``), scored on the same draw that made
the action (``rsample_and_log_prob``), as TorchRL's ``SACLoss`` does: so it exists whatever the actor writes
(``return_log_prob=False``, other out keys, aggregated log-probs), and a saturated tanh is never inverted.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, set_composite_lp_aggregate
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.distributions.utils import rsample_and_log_prob


def has_distribution(actor: TensorDictModuleBase) -> bool:
    """Whether the actor exposes a distribution TorchRL can score (``ProbabilisticActor`` and its kin)."""
    return callable(getattr(actor, "get_dist", None))


def check_entropy_actor(actor: TensorDictModuleBase) -> None:
    if not has_distribution(actor):
        raise ValueError(
            f"entropy=True needs a stochastic actor with a distribution to score (a ProbabilisticActor, which has "
            f"get_dist); {type(actor).__name__} has none. Pass entropy=False for a deterministic or diffusion actor."
        )


def sample_action(
    actor: TensorDictModuleBase, tensordict: TensorDictBase, action_key: NestedKey, *, with_log_prob: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """a ~ pi(. | s), reparameterised, from the actor as it is (swap weights in around the call), and log pi(a | s)
    of shape ``[*batch]`` when ``with_log_prob`` (else ``None``). Sampled in random mode: eq. 11 and eq. 13 both
    take expectations over the policy."""
    with set_exploration_type(ExplorationType.RANDOM):
        if not with_log_prob:
            return actor(tensordict).get(action_key), None
        with set_composite_lp_aggregate(True):
            return rsample_and_log_prob(actor.get_dist(tensordict))
