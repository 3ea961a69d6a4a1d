import pytest
import torch
from tensordict import TensorDict

from torchrl_vdrl import SampleSelectionTarget
from torchrl_vdrl.ensemble import ensemble_sample

from .conftest import make_batch, make_critic, make_deterministic_actor


@pytest.fixture
def setup():
    critics = [make_critic() for _ in range(2)]
    for critic in critics:  # a non-trivial critic: random output layer, spread-out normaliser
        for p in critic.denoiser.body[-1].parameters():
            torch.nn.init.normal_(p, std=0.5)
        critic.normalizer.update_(torch.randn(64, 1) * 10 + 50)
    params = TensorDict.from_modules(*[c.denoiser for c in critics])
    return critics, params, make_deterministic_actor()


def _target(setup, selection, data, seed=1):
    critics, params, actor = setup
    torch.manual_seed(seed)
    out = SampleSelectionTarget(actor, critics[0], selection=selection)(data.clone(), value_params=params)
    return out["value_target"]


def test_min_is_never_above_mean_for_the_same_noise(setup):
    data = make_batch(64)
    low, mean = _target(setup, "min", data), _target(setup, "mean", data)
    assert low.shape == mean.shape == (64, 1)
    assert (low <= mean + 1e-5).all() and (low < mean - 1e-3).any()


def test_min_target_is_reward_plus_discounted_smallest_sample(setup):
    critics, params, actor = setup
    data = make_batch(32)
    target = _target(setup, "min", data, seed=3)
    torch.manual_seed(3)
    next_action = actor(data["next"].clone())["action"]
    samples = ensemble_sample(critics[0], params, data["next", "observation"], next_action)[:, 0]
    torch.testing.assert_close(target, data["next", "reward"] + 0.99 * samples.min(0).values)


def test_independent_gives_one_target_per_critic(setup):
    data = make_batch(32)
    independent = _target(setup, "independent", data)
    assert independent.shape == (32, 2, 1)
    torch.testing.assert_close(independent.min(-2).values, _target(setup, "min", data))


def test_terminal_states_do_not_bootstrap_but_truncated_ones_do(setup):
    data = make_batch(32)
    data["next", "terminated"][:16] = True
    data["next", "done"][:] = True  # the second half is truncated, not terminated
    target = _target(setup, "min", data)
    torch.testing.assert_close(target[:16], data["next", "reward"][:16])
    alive = data.clone()
    alive["next", "terminated"][:] = False
    alive["next", "done"][:] = False
    torch.testing.assert_close(target[16:], _target(setup, "min", alive)[16:])


def test_next_action_comes_from_the_given_actor_params(setup):
    critics, params, actor = setup
    data = make_batch(16)
    zero_actor = TensorDict.from_module(actor).apply(torch.zeros_like)
    torch.manual_seed(5)
    target = SampleSelectionTarget(actor, critics[0])(data.clone(), value_params=params, actor_params=zero_actor)
    torch.manual_seed(5)
    samples = ensemble_sample(critics[0], params, data["next", "observation"], torch.zeros(16, 2))[:, 0]
    torch.testing.assert_close(target["value_target"], data["next", "reward"] + 0.99 * samples.min(0).values)


def test_unknown_selection_lists_allowed(setup):
    critics, _, actor = setup
    with pytest.raises(ValueError, match="'max'.*min.*mean.*independent"):
        SampleSelectionTarget(actor, critics[0], selection="max")
