"""The baselines' pieces of the harness: TD3's exploration, delayed policy updates (TD3's and VDRL's
``algo.policy_delay``), each algorithm's own Q estimate for the value-bias metric."""

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_vdrl.factories import (
    make_actor,
    make_critic,
    make_env,
    make_exploration_policy,
    make_loss,
    make_optimizers,
    make_q_estimate,
)

from .conftest import ROOT, load_recipe



def config(algo: str):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=[
            f"algo={algo}", "env=InvertedPendulum", "network.actor_cells=[16,16]", "network.critic_cells=[16,16]",
        ])


def build(algo: str):
    cfg = config(algo)
    env = make_env(cfg, seed=0)
    actor = make_actor(cfg, env, torch.device("cpu"))
    loss, updater = make_loss(cfg, actor, make_critic(cfg, env, torch.device("cpu")))
    return cfg, env, actor, loss, updater


def snapshot(params):
    return params.detach().clone()


def same(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.values(True, True), b.values(True, True)))


def max_difference(a, b) -> float:
    return max((x - y).abs().max().item() for x, y in zip(a.values(True, True), b.values(True, True)))


def test_vdrl_critic_only_step_trains_the_critics_alone_without_the_actor_chain(monkeypatch):
    cfg, env, _, loss, updater = build("vdrl")
    batch = env.rollout(64, break_when_any_done=False).reshape(-1)
    optimizers = make_optimizers(cfg, loss)
    make_update = load_recipe().make_update
    calls = []
    actor_loss = loss.actor_loss
    monkeypatch.setattr(loss, "actor_loss", lambda td: (calls.append(1), actor_loss(td))[1])
    make_update(loss, optimizers, updater, actor_step=True)(batch)  # the first targets also set the target statistics
    calls.clear()

    actor0, critic0, alpha0 = snapshot(loss.actor_network_params), snapshot(loss.value_network_params), loss.log_alpha.item()
    targets0 = [snapshot(p) for p in (loss.target_actor_network_params, loss.target_value_network_params,
                                      loss.target_return_normalizer_params)]
    assert make_update(loss, optimizers, updater, actor_step=False)(batch) is None
    assert calls == []  # no reverse chain through the actor's action
    assert same(loss.actor_network_params, actor0) and loss.log_alpha.item() == alpha0
    assert not same(loss.value_network_params, critic0)
    assert all(same(p, p0) for p, p0 in zip((loss.target_actor_network_params, loss.target_value_network_params,
                                             loss.target_return_normalizer_params), targets0))

    out = make_update(loss, optimizers, updater, actor_step=True)(batch)
    assert calls == [1] and "loss_actor" in out.keys()
    assert not same(loss.actor_network_params, actor0) and loss.log_alpha.item() != alpha0
    tau = cfg.optim.tau
    expected = targets0[1] + tau * (loss.value_network_params.detach() - targets0[1])
    assert max_difference(loss.target_value_network_params, expected) < 1e-6


def test_td3_critic_only_step_leaves_actor_and_targets_then_actor_step_moves_them_by_tau():
    cfg, env, _, loss, updater = build("td3")
    batch = env.rollout(64, break_when_any_done=False).reshape(-1)  # random actions
    optimizers = make_optimizers(cfg, loss)
    make_update = load_recipe().make_update

    actor0, critic0 = snapshot(loss.actor_network_params), snapshot(loss.qvalue_network_params)
    targets0 = snapshot(loss.target_actor_network_params), snapshot(loss.target_qvalue_network_params)

    def no_actor_loss(*args, **kwargs):
        raise AssertionError("a critic-only step computed TD3's actor loss")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(loss, "actor_loss", no_actor_loss)
        assert make_update(loss, optimizers, updater, actor_step=False)(batch) is None  # metrics: the actor steps'
    assert same(loss.actor_network_params, actor0)
    assert not same(loss.qvalue_network_params, critic0)
    assert same(loss.target_actor_network_params, targets0[0])
    assert same(loss.target_qvalue_network_params, targets0[1])

    critic1 = snapshot(loss.qvalue_network_params)
    make_update(loss, optimizers, updater, actor_step=True)(batch)
    assert not same(loss.actor_network_params, actor0)
    tau = cfg.optim.tau
    expected_actor_target = targets0[0] + tau * (loss.actor_network_params.detach() - targets0[0])
    expected_critic_target = targets0[1] + tau * (loss.qvalue_network_params.detach() - targets0[1])
    assert not same(loss.target_actor_network_params, targets0[0])
    assert max_difference(loss.target_actor_network_params, expected_actor_target) < 1e-6
    assert max_difference(loss.target_qvalue_network_params, expected_critic_target) < 1e-6
    assert not same(loss.qvalue_network_params, critic1)


def test_td3_explores_with_clipped_gaussian_noise_and_evaluates_deterministically():
    cfg, env, actor, _, _ = build("td3")
    policy = make_exploration_policy(cfg, actor, env)
    assert make_exploration_policy(config("sac"), actor, env) is actor  # stochastic actors explore by sampling
    observations = env.reset().expand(4096).clone()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        clean = actor(observations.clone())["action"]
        again = policy(observations.clone())["action"]
    with set_exploration_type(ExplorationType.RANDOM):
        noisy = policy(observations.clone())["action"]
    assert torch.equal(clean, again)  # evaluation sees the deterministic actor
    low, high = env.action_spec.space.low, env.action_spec.space.high
    assert (noisy >= low).all() and (noisy <= high).all()
    inside = (clean - low > 0.5) & (high - clean > 0.5)  # far from the bounds, the noise is not projected
    assert inside.float().mean() > 0.9
    noise = (noisy - clean)[inside]
    assert noise.std().item() == pytest.approx(cfg.algo.exploration_sigma, rel=0.1)
    assert noise.mean().abs() < 0.01


@pytest.mark.parametrize("algo", ["sac", "td3", "tqc"])
def test_q_estimate_is_each_algorithms_own(algo):
    cfg, env, _, loss, _ = build(algo)
    obs, act = torch.randn(32, 4), env.action_spec.rand((32,))
    net = loss.qvalue_network
    members = []
    for i in range(cfg.algo.num_value_nets):
        with loss.qvalue_network_params[i].to_module(net, preserve_module_state=False):
            members.append(net.module(torch.cat([obs, act], -1)).detach())
    members = torch.stack(members)  # [nets, batch, outputs]
    expected = members.mean((0, -1)) if algo == "tqc" else members.min(0).values.squeeze(-1)
    assert members.shape[-1] == (cfg.algo.num_quantiles if algo == "tqc" else 1)
    torch.testing.assert_close(make_q_estimate(cfg, loss)(obs, act), expected)
