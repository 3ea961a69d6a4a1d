"""Deterministic evaluation episodes and the value-estimation bias of the paper's Table 2.

The bias of a critic is Q_est(s_t, a_t) - Q_true(s_t, a_t) averaged over the states of the evaluation
episodes, with a_t the action the (deterministic) policy took and Q_true the discounted return that
actually followed: G_t = sum_k gamma^k r_{t+k}.

Truncation: an episode cut by a time limit lacks the rewards after its last step, so G_t is too low
for states near the end. The missing tail weighs gamma^(L - t) relative to the full return, so we
keep only states whose tail weight is below ``tail_tolerance`` (1% by default): t <= L - H with
H = ceil(log(tail_tolerance) / log(gamma)) (459 steps at gamma = 0.99). Episodes that *terminate* have
no missing tail: all their states count. An episode shorter than H that was truncated contributes none.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.value.functional import reward2go


def discounted_returns_to_go(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """G_t = r_t + gamma G_{t+1} along the last dimension of a single episode, with G after the last step
    taken as 0: TorchRL's ``reward2go`` with the episode ending at the last step."""
    done = torch.zeros_like(rewards, dtype=torch.bool)
    done[..., -1] = True
    return reward2go(rewards.unsqueeze(-1), done.unsqueeze(-1), gamma, time_dim=-2).view_as(rewards)


def tail_horizon(gamma: float, tail_tolerance: float) -> int:
    """Steps H after which gamma^H < tail_tolerance (the states kept in a truncated episode end H before it)."""
    if gamma >= 1:
        return math.inf
    return math.ceil(math.log(tail_tolerance) / math.log(gamma))


@dataclass
class EvalResult:
    return_mean: float
    return_std: float
    q_bias: float  # nan when no state qualified
    num_bias_states: int


@torch.no_grad()
def evaluate(
    env: EnvBase,
    policy: Callable,
    q_estimate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    *,
    episodes: int,
    gamma: float,
    max_steps: int = 100_000,
    tail_tolerance: float = 0.01,
) -> EvalResult:
    """Runs ``episodes`` deterministic episodes; returns their return statistics and the mean Q bias."""
    returns, biases = [], []
    horizon = tail_horizon(gamma, tail_tolerance)
    for _ in range(episodes):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
        rewards = rollout["next", "reward"].squeeze(-1)
        returns.append(rewards.sum().item())
        length = rewards.shape[0]
        terminated = bool(rollout["next", "terminated"][-1].item())
        keep = length if terminated else max(0, length - horizon)
        if keep == 0:
            continue
        true_q = discounted_returns_to_go(rewards.double(), gamma)[:keep]
        est_q = q_estimate(rollout["observation"][:keep], rollout["action"][:keep]).double()
        biases.append(est_q - true_q)
    bias = torch.cat(biases) if biases else torch.empty(0)
    returns_t = torch.tensor(returns)
    return EvalResult(
        return_mean=returns_t.mean().item(),
        return_std=returns_t.std(correction=0).item(),
        q_bias=bias.mean().item() if bias.numel() else float("nan"),
        num_bias_states=bias.numel(),
    )
