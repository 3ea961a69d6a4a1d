"""MDPs whose Q^pi is known in closed form, and critic-only training on them (policy evaluation).

A return curve does not tell whether a critic estimates the value it is trained on (see the DESIGN notes:
a critic stuck at 1% of the true returns still ranked actions well enough to balance a pole). These MDPs do:
each gives off-policy transitions (states and actions drawn uniformly), a fixed policy pi whose value is
evaluated, and Q^pi(s, a), dQ^pi/da and, for the stochastic one, the whole return distribution, exactly.

- :class:`LinearQuadraticMDP`: x' = A x + B a, r = -(|x|^2 + rho a^2), a linear policy, a finite horizon
  H with the steps to go in the observation (so episodes terminate and there is no self-loop: the MDP a
  regression critic gets within 2% of). Q from the backward Riccati recursion. Under a Gaussian policy
  (``linear_quadratic_noisy_policy``, std 0.4) the return has a spread and the critic is trained through the
  transient a learning actor sees, where its curvature in a is what matters (``curvature``).
- :class:`SelfLoopChain`: n states on a line, each steps to the next, the last loops on itself with
  reward 1: the worst case for compounding, V = 1 / (1 - gamma) = 100 at the loop. Under a Gaussian
  policy (``self_loop_chain_noisy_policy``) the return has a spread, as under any stochastic actor.
- :class:`BimodalChain`: H steps, the last pays a fair coin of +-c on top of a deterministic reward and
  terminates; the return given (s, a) is a two-point distribution, known, with both points reached only
  through the bootstrap. With an unfair coin (``rare_loss_chain``: the lower atom 10 below the upper, with
  probability 0.1) the law is skewed, as a return with a rare fall is: its mean lies 1 below the upper atom, its
  median on it, so a critic whose loss is robust (a Huber loss, a clipped target) is pulled toward the median.

:class:`PolicyEvaluation` trains :class:`~torchrl_vdrl.VDRLLoss` critics (through ``value_loss``, the real
eq. 10-11 path, with its ``SoftUpdate`` targets and return normaliser) and a clipped-double-Q regression
critic (TorchRL's ``TD3Loss`` with an L2 loss and no target smoothing) on identical batches, with a
supervised control beside them (the same MLP regressed on the true Q^pi of each batch: what the network and
the optimiser do when the answer is given, so that a fitting transient is not read as a TD error), and measures
the figures ``benchmarks/policy_evaluation.py`` prints.
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

from .activations import Mish
from .critic import DiffusionCritic
from .denoiser import DenoisingMLP
from .ensemble import ensemble_sample
from .factories import q_network_values
from .loss import VDRLLoss
from .normalization import ReturnNormalizer
from .schedule import NoiseSchedule


class _LinearPolicy(nn.Module):
    """a = obs @ weight + std * N(0, 1): a fixed policy, its weights buffers so that no optimiser or updater
    moves them. With ``std > 0`` every call draws a new action, as a stochastic actor does in a target."""

    def __init__(self, weight: torch.Tensor, std: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("weight", weight)
        self.std = std

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        mean = observation @ self.weight
        return mean + self.std * torch.randn_like(mean) if self.std > 0 else mean


class KnownQMDP:
    """The interface of the MDPs below. ``observation_dim``, ``action_dim``, ``gamma`` are attributes."""

    observation_dim: int
    action_dim: int
    gamma: float
    policy_std: float = 0.0

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDict:
        """Off-policy transitions: observation and action uniform, then the MDP's step."""
        raise NotImplementedError

    def policy(self) -> TensorDictModule:
        """The evaluated policy ``observation -> action``: linear, plus Gaussian noise of std ``policy_std``."""
        return TensorDictModule(_LinearPolicy(self.policy_weight(), self.policy_std), ["observation"], ["action"])

    def policy_weight(self) -> torch.Tensor:
        raise NotImplementedError

    def grid(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The (observation, action) points the estimates are scored on."""
        raise NotImplementedError

    def q(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q^pi(s, a), shape ``[*batch]`` (the mean return for the stochastic MDP)."""
        raise NotImplementedError

    def dq_da(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """dQ^pi / da, shape ``[*batch, action_dim]``."""
        raise NotImplementedError

    def bootstraps(self, observation: torch.Tensor) -> torch.Tensor:
        """``[*batch]`` bool: the states whose return is reached through at least one bootstrap."""
        return torch.ones(observation.shape[:-1], dtype=torch.bool)

    def return_atoms(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """The return distribution's two support points ``[*batch, 2]``, lower first (the lower one has probability
        ``low_probability``), or ``None`` when the return is deterministic."""
        return None

    low_probability = 0.5


def _transitions(observation, action, next_observation, reward, terminated) -> TensorDict:
    n = observation.shape[0]
    return TensorDict(
        {
            "observation": observation,
            "action": action,
            "next": {"observation": next_observation, "reward": reward.unsqueeze(-1),
                     "terminated": terminated.unsqueeze(-1), "done": terminated.unsqueeze(-1).clone()},
        },
        [n],
    )


class LinearQuadraticMDP(KnownQMDP):
    """x' = A x + B a, r = -(|x|^2 + rho a^2), policy a = -K x + sigma N(0, 1), horizon ``horizon`` steps.

    Observation ``[x_1, x_2, k / H]`` with k the steps to go (1..H); the step with k = 1 terminates.
    V_k(x) = -x' P_k x - c_k with P_0 = 0, c_0 = 0, P_k = I + rho K'K + gamma (A - BK)' P_{k-1} (A - BK),
    c_k = rho sigma^2 + gamma (sigma^2 B' P_{k-1} B + c_{k-1}), and
    Q_k(x, a) = -(|x|^2 + rho a^2) - gamma [(Ax + Ba)' P_{k-1} (Ax + Ba) + c_{k-1}]. States are uniform in
    [-1, 1]^2, actions in [-1, 1], k uniform in 1..H.
    """

    observation_dim, action_dim = 3, 1

    def __init__(self, horizon: int = 20, gamma: float = 0.99, rho: float = 0.5, policy_std: float = 0.0) -> None:
        self.horizon, self.gamma, self.rho, self.policy_std = horizon, gamma, rho, policy_std
        self.A = torch.tensor([[0.99, 0.1], [-0.1, 0.97]], dtype=torch.float64)
        self.B = torch.tensor([[0.0], [0.1]], dtype=torch.float64)
        self.K = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
        closed = self.A - self.B @ self.K
        cost = torch.eye(2, dtype=torch.float64) + rho * self.K.T @ self.K
        P, c = [torch.zeros(2, 2, dtype=torch.float64)], [0.0]
        for _ in range(horizon):
            c.append(rho * policy_std**2 + gamma * (policy_std**2 * (self.B.T @ P[-1] @ self.B).item() + c[-1]))
            P.append(cost + gamma * closed.T @ P[-1] @ closed)
        self.P = torch.stack(P)  # [H + 1, 2, 2]: P[k] for k steps to go
        self.c = torch.tensor(c, dtype=torch.float64)

    def policy_weight(self) -> torch.Tensor:
        return torch.cat([-self.K.T, torch.zeros(1, 1, dtype=torch.float64)]).float()  # ignores k / H

    def _split(self, observation):
        x = observation[..., :2].double()
        k = (observation[..., 2].double() * self.horizon).round().long().clamp(1, self.horizon)
        return x, k

    def sample(self, batch_size, generator=None):
        x = torch.rand(batch_size, 2, generator=generator, dtype=torch.float64) * 2 - 1
        k = torch.randint(1, self.horizon + 1, (batch_size,), generator=generator)
        a = torch.rand(batch_size, 1, generator=generator, dtype=torch.float64) * 2 - 1
        x_next = x @ self.A.T + a @ self.B.T
        reward = -(x.square().sum(-1) + self.rho * a.square().sum(-1))
        obs = torch.cat([x, (k / self.horizon).unsqueeze(-1).double()], -1)
        next_obs = torch.cat([x_next, ((k - 1) / self.horizon).unsqueeze(-1).double()], -1)
        return _transitions(obs.float(), a.float(), next_obs.float(), reward.float(), k == 1)

    def grid(self):
        g = torch.linspace(-0.8, 0.8, 5)
        k = torch.arange(1, self.horizon + 1) / self.horizon
        x1, x2, kk, a = torch.meshgrid(g, g, k, g, indexing="ij")
        return torch.stack([x1, x2, kk], -1).reshape(-1, 3), a.reshape(-1, 1)

    def q(self, observation, action):
        x, k = self._split(observation)
        a = action.double()
        x_next = x @ self.A.T + a @ self.B.T
        future = torch.einsum("bi,bij,bj->b", x_next, self.P[k - 1], x_next) + self.c[k - 1]
        return (-(x.square().sum(-1) + self.rho * a.square().sum(-1)) - self.gamma * future).float()

    def dq_da(self, observation, action):
        x, k = self._split(observation)
        a = action.double()
        x_next = x @ self.A.T + a @ self.B.T
        grad_next = 2 * torch.einsum("bij,bj->bi", self.P[k - 1], x_next)  # d (x'Px) / dx'
        return (-2 * self.rho * a - self.gamma * grad_next @ self.B).float()


def _check_selection(num_critics: int, pessimism: float) -> None:
    if isinstance(num_critics, bool) or not isinstance(num_critics, int) or num_critics < 1:
        raise ValueError(f"num_critics must be an integer >= 1, got {num_critics!r}.")
    if not 0 <= pessimism < math.inf:
        raise ValueError(f"pessimism must be a finite number >= 0, got {pessimism!r}.")


class SelfLoopChain(KnownQMDP):
    """States 0..n-1 at positions i / (n - 1); every state steps to the next, the last loops on itself.

    r(i, a) = (i + 1) / n - a^2 / 2 and the policy a ~ N(0, sigma^2) (sigma = 0: a = 0), so
    V(n - 1) = (1 - sigma^2 / 2) / (1 - gamma) and V(i) = (i + 1) / n - sigma^2 / 2 + gamma V(i + 1).
    Never terminates. Actions uniform in [-1, 1]. With sigma > 0 the return has a spread (the future
    actions' costs) although transitions and rewards are deterministic, as under any stochastic actor.
    """

    observation_dim, action_dim = 1, 1

    def __init__(self, num_states: int = 10, gamma: float = 0.99, policy_std: float = 0.0) -> None:
        self.n, self.gamma, self.policy_std = num_states, gamma, policy_std
        cost = policy_std**2 / 2
        values = [(1.0 - cost) / (1 - gamma)]
        for i in range(num_states - 2, -1, -1):
            values.append((i + 1) / num_states - cost + gamma * values[-1])
        self.values = torch.tensor(values[::-1], dtype=torch.float64)  # V(i)

    def policy_weight(self):
        return torch.zeros(1, 1)

    def _index(self, observation):
        return (observation[..., 0].double() * (self.n - 1)).round().long().clamp(0, self.n - 1)

    def sample(self, batch_size, generator=None):
        i = torch.randint(0, self.n, (batch_size,), generator=generator)
        a = torch.rand(batch_size, 1, generator=generator) * 2 - 1
        i_next = (i + 1).clamp_max(self.n - 1)
        reward = (i + 1) / self.n - 0.5 * a.square().sum(-1)
        pos = lambda j: (j / (self.n - 1)).unsqueeze(-1).float()
        return _transitions(pos(i), a, pos(i_next), reward.float(), torch.zeros(batch_size, dtype=torch.bool))

    def grid(self):
        i, a = torch.meshgrid(torch.arange(self.n).float(), torch.linspace(-0.9, 0.9, 7), indexing="ij")
        return (i / (self.n - 1)).reshape(-1, 1).float(), a.reshape(-1, 1)

    def q(self, observation, action):
        i = self._index(observation)
        next_value = self.values[(i + 1).clamp_max(self.n - 1)]
        return ((i + 1) / self.n - 0.5 * action.double().square().sum(-1) + self.gamma * next_value).float()

    def dq_da(self, observation, action):
        return -action

    def independent_selection_q(self, observation: torch.Tensor, action: torch.Tensor, num_critics: int = 2,
                                pessimism: float = 1.0, particles: int = 2**16, seed: int = 0) -> torch.Tensor:
        """Q at the fixed point of eq. 11's operator when its ``num_critics`` target draws are independent.

        As :meth:`BimodalChain.independent_selection_q`, for the spread a Gaussian policy gives the return (the
        future actions' costs). The target from state i bootstraps from the selection sel = mean_j Z_j - k (mean_j
        Z_j - min_j Z_j) over N independent draws Z_j(i + 1, a'), one a' ~ pi for all; each draw is r(i + 1, a') +
        gamma S_(i + 2), with S_m the selection made at state m, so S_m = r(m, a') + gamma sel(N iid copies of
        S_(m + 1)). The random part of r, -a'^2 / 2, is the same in every state, so every S_m has the same law up to a
        shift, the fixed point C of C = (r - E r) + gamma sel(C) up to one, and since sel commutes with shifts it takes
        the same p = E C - E sel(C) off every target. E S_m lies D below V(m), D = gamma (D + p) (the same at every
        state: every future runs into the loop), so Q(i, a) = Q^pi(i, a) - gamma^2 p / (1 - gamma). C comes from
        population dynamics (the map applied to ``particles`` draws, each used once per draw slot, 400 times; p
        averaged over the last 200: over the first 50 it runs 8% low while the shape settles, later means over 50
        iterations scatter by a few percent around it), so the result is exact up to its Monte-Carlo error: p's
        standard deviation between seeds is 0.4% of p with the defaults. Q^pi under a deterministic policy or k = 0.
        """
        _check_selection(num_critics, pessimism)
        generator = torch.Generator().manual_seed(seed)
        quantiles = (torch.arange(particles, dtype=torch.float64) + 0.5) / particles
        cost = 0.5 * (self.policy_std * math.sqrt(2) * torch.erfinv(2 * quantiles - 1)).square()  # a'^2 / 2, exact
        centred_reward = cost.mean() - cost
        law, taken = torch.zeros(particles, dtype=torch.float64), []  # C up to a shift (settling at -gamma p / (1 - gamma))
        for _ in range(400):
            draws = torch.stack([law[torch.randperm(particles, generator=generator)] for _ in range(num_critics)])
            mean = draws.mean(0)
            selected = mean - pessimism * (mean - draws.min(0).values)
            taken.append(law.mean() - selected.mean())
            law = centred_reward[torch.randperm(particles, generator=generator)] + self.gamma * selected
        p = torch.stack(taken[200:]).mean()
        return (self.q(observation, action).double() - self.gamma**2 * p / (1 - self.gamma)).float()


class BimodalChain(KnownQMDP):
    """H steps with a context u in [-1, 1] that stays fixed; the last step pays m + u + c * coin and terminates.

    Observation ``[k / H, u]``, k the steps to go. r = -a^2 / 2 on every step, plus, when k = 1,
    m + u + c * coin with a coin in {-1, +1}, -1 with probability ``low_probability`` (a fair coin by default).
    The policy a = 0 gives the return from (k, u, a): -a^2 / 2 + gamma^(k-1) (m + u +- c), two points
    2 c gamma^(k-1) apart; for k > 1 they are reached only through the bootstrap, so a critic has them right only
    if its targets keep both modes.
    """

    observation_dim, action_dim = 2, 1

    def __init__(self, horizon: int = 3, gap: float = 2.0, offset: float = 4.0, gamma: float = 0.99,
                 low_probability: float = 0.5) -> None:
        if not 0 < low_probability < 1:
            raise ValueError(f"low_probability must lie in (0, 1), got {low_probability!r}.")
        self.horizon, self.c, self.m, self.gamma = horizon, gap, offset, gamma
        self.low_probability = low_probability

    def policy_weight(self):
        return torch.zeros(2, 1)

    def _split(self, observation):
        k = (observation[..., 0].double() * self.horizon).round().long().clamp(1, self.horizon)
        return k, observation[..., 1].double()

    def sample(self, batch_size, generator=None):
        k = torch.randint(1, self.horizon + 1, (batch_size,), generator=generator)
        u = torch.rand(batch_size, generator=generator) * 2 - 1
        a = torch.rand(batch_size, 1, generator=generator) * 2 - 1
        if self.low_probability == 0.5:  # the fair coin's own draw, so that its stored results stay reproducible
            coin = torch.randint(0, 2, (batch_size,), generator=generator) * 2 - 1
        else:
            coin = torch.where(torch.rand(batch_size, generator=generator) < self.low_probability, -1, 1)
        last = k == 1
        reward = -0.5 * a.square().sum(-1) + last * (self.m + u + self.c * coin)
        obs = torch.stack([k / self.horizon, u], -1).float()
        next_obs = torch.stack([(k - 1) / self.horizon, u], -1).float()
        return _transitions(obs, a, next_obs, reward.float(), last)

    def grid(self):
        k, u, a = torch.meshgrid(
            torch.arange(1, self.horizon + 1) / self.horizon, torch.linspace(-0.8, 0.8, 5),
            torch.linspace(-0.8, 0.8, 5), indexing="ij",
        )
        return torch.stack([k, u], -1).reshape(-1, 2).float(), a.reshape(-1, 1).float()

    def bootstraps(self, observation):
        return self._split(observation)[0] > 1

    def return_atoms(self, observation, action):
        k, u = self._split(observation)
        base = -0.5 * action.double().square().sum(-1) + self.gamma ** (k - 1) * (self.m + u)
        spread = self.c * self.gamma ** (k - 1)
        return torch.stack([base - spread, base + spread], -1).float()

    def q(self, observation, action):
        atoms = self.return_atoms(observation, action)
        return self.low_probability * atoms[..., 0] + (1 - self.low_probability) * atoms[..., 1]

    def dq_da(self, observation, action):
        return -action

    def independent_selection_q(self, observation: torch.Tensor, action: torch.Tensor, num_critics: int = 2,
                                pessimism: float = 1.0) -> torch.Tensor:
        """Q at the fixed point of eq. 11's operator when its ``num_critics`` target draws are independent.

        Eq. 11 bootstraps from y = r + gamma (mean_i Z_i - k (mean_i Z_i - min_i Z_i)), one draw Z_i per target
        critic (k = ``pessimism``; 1 is the paper's min). With every critic at the same law and independent draws,
        the min of N draws of a law with a spread lies below the law's mean, so the operator's fixed point is not
        Q^pi: a risk aversion written into the equation, which a critic that estimates exactly the value it is
        trained on reproduces. Shared chain noise (identical critics then draw identical samples) or k = 0 leave
        Q^pi as the fixed point. Exact here: the return from k steps to go under a = 0 afterwards is
        -a^2 / 2 + gamma^(k-1) (m + u + c X_k), X_1 the coin (-1 with ``low_probability``, else +1) and X_k the law
        of the selection over N independent draws of X_(k-1) (the selection commutes with x -> alpha + beta x,
        beta > 0), enumerated over its atoms.
        """
        _check_selection(num_critics, pessimism)
        law = {-1.0: self.low_probability, 1.0: 1 - self.low_probability}
        means = [sum(x * p for x, p in law.items())]  # E[X_k], k = 1 .. H
        for _ in range(self.horizon - 1):
            selected: dict[float, float] = {}
            for draws in itertools.product(law.items(), repeat=num_critics):
                values = [x for x, _ in draws]
                mean = sum(values) / num_critics
                x = round(mean - pessimism * (mean - min(values)), 12)  # merges equal atoms of the next law
                selected[x] = selected.get(x, 0.0) + math.prod(p for _, p in draws)
            law = selected
            means.append(sum(x * p for x, p in law.items()))
        low, high = self.return_atoms(observation, action).double().unbind(-1)  # the coin's -1 and +1, mapped
        x_mean = torch.tensor(means, dtype=torch.float64)[self._split(observation)[0] - 1]
        return ((low + high) / 2 + (high - low) / 2 * x_mean).float()


MDPS: dict[str, Callable[[], KnownQMDP]] = {
    "linear_quadratic": LinearQuadraticMDP,
    "self_loop_chain": SelfLoopChain,
    "self_loop_chain_noisy_policy": partial(SelfLoopChain, policy_std=0.5),
    "linear_quadratic_noisy_policy": partial(LinearQuadraticMDP, policy_std=0.4),
    "bimodal_chain": BimodalChain,
    "rare_loss_chain": partial(BimodalChain, gap=5.0, low_probability=0.1),
}


# ------------------------------------------------------------------------------------- critic-only training
def make_diffusion_loss(mdp: KnownQMDP, num_cells: Sequence[int] = (256, 256), *, denoiser: dict | None = None,
                        critic: dict | None = None, loss: dict | None = None) -> VDRLLoss:
    """A :class:`VDRLLoss` evaluating ``mdp.policy()`` without entropy term (the policy is fixed):
    ``denoiser`` holds :class:`DenoisingMLP` keywords, ``critic`` :class:`DiffusionCritic` keywords (plus
    ``schedule``, ``steps``, ``reverse_variance`` and ``max_beta``, the :class:`NoiseSchedule`'s, and
    ``normalizer``, the :class:`ReturnNormalizer` keywords) and ``loss`` :class:`VDRLLoss` keywords."""
    critic = dict(critic or {})
    schedule = NoiseSchedule(
        critic.pop("steps", 10), critic.pop("schedule", "cosine"), critic.pop("reverse_variance", "posterior"),
        max_beta=critic.pop("max_beta", 0.999),
    )
    normalizer = ReturnNormalizer(**critic.pop("normalizer", {}))
    denoiser = {"learned_variance": schedule.learned_variance, **(denoiser or {})}
    net = DiffusionCritic(DenoisingMLP(mdp.observation_dim, mdp.action_dim, tuple(num_cells), **denoiser),
                          schedule, normalizer=normalizer, **critic)
    return VDRLLoss(mdp.policy(), net, entropy=False, gamma=mdp.gamma, check_finite=False, **(loss or {}))


def _q_mlp(mdp: KnownQMDP, num_cells: Sequence[int]) -> MLP:
    """Q(s, a) as an MLP of [s, a] with the critics' cells and Mish: the net of both baselines."""
    return MLP(in_features=mdp.observation_dim + mdp.action_dim, out_features=1, num_cells=list(num_cells),
               activation_class=Mish)


def make_regression_loss(mdp: KnownQMDP, num_cells: Sequence[int] = (256, 256)) -> TD3Loss:
    """The regression baseline: twin Q MLPs (same cells, Mish) with clipped double-Q targets and an L2 loss,
    TorchRL's ``TD3Loss`` with no target-policy smoothing (a stochastic evaluated policy draws its own noise)."""
    qnet = ValueOperator(_q_mlp(mdp, num_cells), in_keys=["observation", "action"])
    loss = TD3Loss(mdp.policy(), qnet, bounds=(-100.0, 100.0), policy_noise=0.0, noise_clip=0.0, loss_function="l2")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=mdp.gamma)
    return loss


def _twin_q(loss: TD3Loss, params: TensorDictBase, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``[N, *batch]``: every Q network of a TorchRL twin-Q loss at (s, a)."""
    return q_network_values(loss, observation, action, params).squeeze(-1)


def _scored_points(observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """At most 512 evenly spaced points of the grid, where the action derivatives are scored (idempotent)."""
    stride = max(1, observation.shape[0] // 512)
    return observation[::stride], action[::stride]


def _relative_gradient_error(q: Callable, mdp: KnownQMDP, observation: torch.Tensor, action: torch.Tensor) -> float:
    """mean |dQ_est/da - dQ/da| / mean |dQ/da| on the grid's scored points."""
    observation, action = _scored_points(observation, action)
    action = action.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(q(observation, action).sum(), action)
    true = mdp.dq_da(observation, action.detach())
    return ((grad - true).abs().mean() / true.abs().mean()).item()


def _curvature_ratio(q: Callable, mdp: KnownQMDP, observation: torch.Tensor, action: torch.Tensor,
                     step: float = 0.1) -> float:
    """mean d^2 Q_est / da^2 over mean d^2 Q / da^2 on the grid's scored points: 1 is right, above 1 too concave
    (a Gaussian actor's width falls as the critic's curvature grows, so this is what narrows it).

    Central second differences of step ``step`` along each action dimension, on grid actions that stay inside the
    data's [-1, 1]; ``q`` must be deterministic across its calls (common random numbers for a sampler)."""
    observation, action = _scored_points(observation, action)

    def second_difference(f: Callable) -> torch.Tensor:
        centre = 2 * f(observation, action)
        unit = torch.eye(action.shape[-1], dtype=action.dtype) * step
        return torch.stack([f(observation, action + e) - centre + f(observation, action - e)
                            for e in unit]).mean(0) / step**2

    return (second_difference(q).mean() / second_difference(mdp.q).mean()).item()


@dataclass
class _Supervised:
    """The supervised control: an MLP regressed (L2) on the true Q^pi(s, a) of each batch."""

    net: nn.Module
    optimizer: torch.optim.Optimizer
    mdp: KnownQMDP

    def q(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observation, action], -1)).squeeze(-1)

    def step(self, batch: TensorDict) -> None:
        observation, action = batch["observation"], batch["action"]
        loss = (self.q(observation, action) - self.mdp.q(observation, action)).square().mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()


@dataclass
class _Trained:
    loss: nn.Module
    optimizer: torch.optim.Optimizer
    updater: SoftUpdate

    def step(self, batch: TensorDict) -> None:
        value, _ = self.loss.value_loss(batch.clone())
        self.optimizer.zero_grad(set_to_none=True)
        value.backward()
        self.optimizer.step()
        self.updater.step()


def _trained(loss: nn.Module, params: TensorDictBase, lr: float, tau: float) -> _Trained:
    optimizer = torch.optim.Adam([p for p in params.values(True, True) if p.requires_grad], lr=lr)
    updater = loss.make_target_updater(tau) if isinstance(loss, VDRLLoss) else SoftUpdate(loss, tau=tau)
    return _Trained(loss, optimizer, updater)


class PolicyEvaluation:
    """Critic-only training on a known-Q MDP: VDRL critics (one per variant), the regression twin critic and
    the supervised control (one MLP of the same cells regressed on the true Q), every one on the same batches,
    and the figures that tell whether each estimates the value it is trained on.

    Args:
        mdp: the :class:`KnownQMDP`.
        variants: name -> ``{"denoiser": {...}, "critic": {...}, "loss": {...}}`` keywords of
            :func:`make_diffusion_loss`, and optionally ``"lr"``: that variant's own learning rate (the baselines
            keep ``lr``); ``{}`` is VDRL with the library's defaults.

    Keyword Args:
        num_cells: hidden widths of every critic (the paper's 2x256).
        lr, tau, batch_size: Adam's learning rate, the Polyak rate of every target, transitions per update.
        seed: seeds the networks and the stream of batches (identical for all critics).
        num_samples: return samples per critic behind every diffusion estimate.

    Examples:
        >>> run = PolicyEvaluation(SelfLoopChain(num_states=4), {"vdrl": {}}, num_cells=(16, 16), batch_size=32)
        >>> run.step()
        >>> figures = run.measure()
        >>> figures["step"], sorted(figures)
        (1, ['regression', 'step', 'supervised', 'vdrl'])
        >>> sorted(figures["vdrl"])
        ['bias', 'curvature', 'grad_error', 'mae', 'mean_pessimism', 'pessimism', 'relative_bias', 'residual', 'spread']
    """

    def __init__(
        self,
        mdp: KnownQMDP,
        variants: dict[str, dict],
        *,
        num_cells: Sequence[int] = (256, 256),
        lr: float = 3e-4,
        tau: float = 0.005,
        batch_size: int = 256,
        seed: int = 0,
        num_samples: int = 16,
    ) -> None:
        for reserved in ("regression", "supervised"):
            if reserved in variants:
                raise ValueError(f"{reserved!r} names a baseline; give the VDRL variants other names.")
        self.mdp, self.batch_size, self.num_samples = mdp, batch_size, num_samples
        torch.manual_seed(seed)
        self.diffusion = {}
        for name, spec in variants.items():
            spec = dict(spec)
            variant_lr = spec.pop("lr", lr)
            loss = make_diffusion_loss(mdp, num_cells, **spec)
            self.diffusion[name] = _trained(loss, loss.value_network_params, variant_lr, tau)
        regression = make_regression_loss(mdp, num_cells)
        self.regression = _trained(regression, regression.qvalue_network_params, lr, tau)
        with torch.random.fork_rng():  # its initialisation leaves the stream of the critics' noise as it was
            torch.manual_seed(seed + 3)
            net = _q_mlp(mdp, num_cells)
        self.supervised = _Supervised(net, torch.optim.Adam(net.parameters(), lr=lr), mdp)
        self.batches = torch.Generator().manual_seed(seed + 1)
        self.probe = mdp.sample(256, torch.Generator().manual_seed(seed + 2))
        self.grid = mdp.grid()
        self.true_q = mdp.q(*self.grid)
        self.updates = 0

    def step(self) -> None:
        """One gradient step of every critic on one batch."""
        batch = self.mdp.sample(self.batch_size, self.batches)
        for trained in (*self.diffusion.values(), self.regression, self.supervised):
            trained.step(batch)
        self.updates += 1

    def run(self, updates: int, every: int, callback: Callable[[dict], None] | None = None) -> list[dict]:
        """``updates`` steps, measuring every ``every`` (and at the end); returns the measurements."""
        history = []
        for _ in range(updates):
            self.step()
            if self.updates % every == 0 or self.updates == updates:
                history.append(self.measure())
                if callback is not None:
                    callback(history[-1])
        return history

    def measure(self) -> dict[str, dict[str, float]]:
        """Per critic: ``bias`` and ``mae`` of Q_est - Q on the grid, ``relative_bias`` (bias / mean |Q|),
        ``grad_error`` (relative error of dQ_est/da), ``curvature`` (the estimate's mean d^2/da^2 over the true
        one: 1 is right, above 1 too concave, which narrows a Gaussian actor), ``pessimism`` (E[min_i] -
        E[mean_i] of the target critics' values at the probe's next states; for a diffusion critic times its loss's
        ``pessimism`` k: what eq. 11's target takes off). Diffusion critics add ``mean_pessimism``
        (the same for the critics' means, each over the ``num_samples`` coupled draws: what a selection by the lower
        mean, ``selection="lower_mean"``, takes off; ``pessimism`` is eq. 11's min of one draw each), ``spread``
        (std of the samples at a grid point, averaged), ``residual`` (E[Z(s, a)] - E[y(s, a)] on the probe batch: how far the
        sampled mean sits from the mean of its own targets, per backup) and, where the return is random,
        ``mode_low``, ``mode_high``, ``between`` (the mass within a quarter gap of each atom, and elsewhere)
        and ``w1`` (Wasserstein-1 distance to the true distribution), on the states that bootstrap.
        The supervised control has the first five (it has no targets).
        """
        observation, action = self.grid
        scale = self.true_q.abs().mean().item()
        out = {}
        for name, trained in self.diffusion.items():
            out[name] = self._measure_diffusion(trained.loss, observation, action, scale)
        out["regression"] = self._measure_regression(self.regression.loss, observation, action, scale)
        with torch.no_grad():
            estimate = self.supervised.q(observation, action)
        out["supervised"] = {
            **self._errors(estimate, scale),
            "grad_error": _relative_gradient_error(self.supervised.q, self.mdp, observation, action),
            "curvature": _curvature_ratio(self.supervised.q, self.mdp, observation, action),
        }
        out["step"] = self.updates
        return out

    def _errors(self, estimate: torch.Tensor, scale: float) -> dict[str, float]:
        error = estimate - self.true_q
        return {"bias": error.mean().item(), "mae": error.abs().mean().item(), "relative_bias": error.mean().item() / scale}

    def _next(self) -> tuple[torch.Tensor, torch.Tensor]:
        next_td = self.probe.get("next").clone()
        return next_td.get("observation"), self.mdp.policy()(next_td).get("action")

    def _measure_regression(self, loss: TD3Loss, observation, action, scale) -> dict[str, float]:
        with torch.no_grad():
            estimate = _twin_q(loss, loss.qvalue_network_params, observation, action).min(0).values
            next_q = _twin_q(loss, loss.target_qvalue_network_params, *self._next())
        params = loss.qvalue_network_params.detach()
        return {
            **self._errors(estimate, scale),
            "grad_error": _relative_gradient_error(lambda o, a: _twin_q(loss, params, o, a).min(0).values, self.mdp, observation, action),
            "curvature": _curvature_ratio(lambda o, a: _twin_q(loss, params, o, a).min(0).values, self.mdp, observation, action),
            "pessimism": (next_q.min(0).values - next_q.mean(0)).mean().item(),
        }

    def _measure_diffusion(self, loss: VDRLLoss, observation, action, scale) -> dict[str, float]:
        k = self.num_samples
        params = loss.value_network_params.detach()
        with torch.no_grad():
            samples = ensemble_sample(loss.critic, params, observation, action, k, coupling=loss.coupling)[..., 0]  # [N, K, B]
            estimate = samples.mean(1).min(0).values
            probe_z = ensemble_sample(loss.critic, params, self.probe["observation"], self.probe["action"], k).mean((0, 1))
            targets = []
            for _ in range(k):
                td = self.probe.select(*loss.sample_selection.in_keys, strict=False).clone()
                loss.sample_selection(td, value_params=loss.target_value_network_params,
                                      actor_params=loss.target_actor_network_params)
                targets.append(td.get(loss.tensor_keys.value_target)[..., 0])
            next_z = ensemble_sample(loss.critic, loss.target_value_network_params, *self._next(), k, target=True,
                                     coupling=loss.coupling)[..., 0]
        out = {
            **self._errors(estimate, scale),
            "grad_error": _relative_gradient_error(
                lambda o, a: ensemble_sample(loss.critic, params, o, a, k, coupling=loss.coupling).mean(1).min(0).values[..., 0],
                self.mdp, observation, action),
            "curvature": self._diffusion_curvature(loss, params, observation, action),
            "pessimism": loss.sample_selection.pessimism * (next_z.min(0).values - next_z.mean(0)).mean().item(),
            "mean_pessimism": (next_z.mean(1).min(0).values - next_z.mean((0, 1))).mean().item(),
            "spread": samples.std(1).mean().item(),
            "residual": (probe_z[..., 0] - torch.stack(targets).mean(0)).mean().item(),
        }
        atoms = self.mdp.return_atoms(observation, action)
        if atoms is not None:
            out.update(_shape(samples[0], atoms, self.mdp.bootstraps(observation), self.mdp.low_probability))
        return out

    def _diffusion_curvature(self, loss: VDRLLoss, params: TensorDictBase, observation, action) -> float:
        """The curvature ratio of the estimate the actor differentiates (min over critics of the sample mean), on
        common random numbers: one draw of every chain's noise, reused at a - h, a and a + h."""
        observation, action = _scored_points(observation, action)
        noise = torch.randn(params.batch_size[0], loss.critic.noise_draws, self.num_samples, observation.shape[0], 1)
        if loss.coupling == "shared":
            noise = noise[:1].expand_as(noise)
        with torch.no_grad():
            return _curvature_ratio(
                lambda o, a: ensemble_sample(loss.critic, params, o, a, self.num_samples, noise=noise,
                                             coupling=loss.coupling).mean(1).min(0).values[..., 0],
                self.mdp, observation, action)


def _shape(samples: torch.Tensor, atoms: torch.Tensor, keep: torch.Tensor, low_probability: float) -> dict[str, float]:
    """Mass near each of two atoms (the lower with probability ``low_probability``), mass elsewhere, and W1, for
    samples ``[K, B]``, atoms ``[B, 2]``."""
    samples, atoms = samples[:, keep], atoms[keep]
    gap = atoms[:, 1] - atoms[:, 0]
    low = ((samples - atoms[:, 0]).abs() < gap / 4).float().mean(0)
    high = ((samples - atoms[:, 1]).abs() < gap / 4).float().mean(0)
    k = samples.shape[0]
    quantile_levels = (torch.arange(k) + 0.5) / k
    true_quantiles = torch.where(quantile_levels.unsqueeze(-1) < low_probability, atoms[:, 0], atoms[:, 1])  # [K, B]
    w1 = (samples.sort(0).values - true_quantiles).abs().mean()
    return {"mode_low": low.mean().item(), "mode_high": high.mean().item(), "between": (1 - low - high).mean().item(),
            "w1": w1.item()}
