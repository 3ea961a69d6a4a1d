"""``evaluate``'s bias metric on hand-made episodes whose returns to go are known exactly."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

from torchrl_vdrl.evaluation import discounted_returns_to_go, evaluate, tail_horizon


class _Counter(EnvBase):
    """Observation t, reward t + 1; terminates after ``terminate_after`` steps (if given)."""

    def __init__(self, terminate_after: int | None = None) -> None:
        super().__init__(batch_size=[])
        self.terminate_after = terminate_after
        self.observation_spec = Composite(observation=Unbounded(shape=(1,)))
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, tensordict=None):
        self.t = 0
        return TensorDict(observation=torch.zeros(1), done=torch.zeros(1, dtype=torch.bool),
                          terminated=torch.zeros(1, dtype=torch.bool))

    def _step(self, tensordict):
        self.t += 1
        terminated = self.terminate_after is not None and self.t >= self.terminate_after
        return TensorDict(observation=torch.full((1,), float(self.t)), reward=torch.full((1,), float(self.t)),
                          done=torch.tensor([terminated]), terminated=torch.tensor([terminated]))

    def _set_seed(self, seed):
        return seed


def _env(length: int, terminate: bool):
    if terminate:
        return _Counter(terminate_after=length)
    return TransformedEnv(_Counter(), StepCounter(max_steps=length))  # truncated after ``length`` steps


def _policy(td):
    return td.set("action", torch.zeros(1))


GAMMA = 0.9  # tail horizon H = ceil(log 0.01 / log 0.9) = 44 steps


def _true_q(length: int) -> torch.Tensor:
    """G_t = sum_k gamma^k (t + k + 1), in closed form over the episode's remaining steps."""
    return torch.tensor([sum(GAMMA**k * (t + k + 1) for k in range(length - t)) for t in range(length)], dtype=torch.float64)


def test_returns_to_go_and_tail_horizon():
    rewards = torch.tensor([1.0, 2.0, 3.0])
    torch.testing.assert_close(discounted_returns_to_go(rewards, 0.5), torch.tensor([1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0]))
    assert tail_horizon(GAMMA, 0.01) == 44 == math.ceil(math.log(0.01) / math.log(0.9))
    assert tail_horizon(1.0, 0.01) == math.inf


@pytest.mark.parametrize(
    "length, terminate, kept",
    [(10, True, 10),   # terminated: no missing tail, every state counts
     (50, False, 6),   # truncated: states t <= L - H = 6 - 1
     (45, False, 1),   # one state just beyond the horizon
     (44, False, 0)],  # exactly H: no state qualifies
)
def test_bias_is_estimate_minus_return_to_go_on_the_states_that_qualify(length, terminate, kept):
    seen = []

    def q_estimate(observation, action):
        seen.append(observation.squeeze(-1).clone())
        return 2.0 * observation.squeeze(-1) + 1.0  # any known function of the state

    result = evaluate(_env(length, terminate), _policy, q_estimate, episodes=2, gamma=GAMMA)
    assert result.return_mean == pytest.approx(length * (length + 1) / 2) and result.return_std == 0
    assert result.num_bias_states == 2 * kept
    if kept == 0:
        assert math.isnan(result.q_bias) and not seen
        return
    states = torch.arange(kept, dtype=torch.float64)
    torch.testing.assert_close(seen[0].double(), states)  # only the qualifying states are estimated
    expected = ((2 * states + 1) - _true_q(length)[:kept]).mean().item()  # sign: estimate - truth
    assert result.q_bias == pytest.approx(expected, rel=1e-6)
