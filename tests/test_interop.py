"""VDRLLoss as a TorchRL objective among others: dtype and device moves, the trained critic handed back."""
import copy

import pytest
import torch

from torchrl_vdrl import DiffusionCritic, VDRLLoss

from .conftest import ROOT, load_recipe, make_batch, make_critic, make_tanh_actor


def _loss(**kwargs) -> VDRLLoss:
    return VDRLLoss(make_tanh_actor(), make_critic(), **kwargs)


def _run(loss, data, seed=1):
    torch.manual_seed(seed)
    return loss(data)


def test_a_float64_loss_computes_in_float64_on_both_ensemble_paths(monkeypatch):
    # Built in float32 and moved: the module kept for structure (the first critic) stays float32, so any tensor
    # read from it instead of from the loss's parameters makes the fast path mix dtypes.
    loss = _loss().double()
    data = make_batch(8).apply(lambda x: x.double() if x.is_floating_point() else x)
    twin = copy.deepcopy(loss)  # a loss call updates the return normaliser: start both from the same state
    fast = _run(loss, data)
    import torchrl_vdrl.ensemble as ensemble

    with monkeypatch.context() as patch:  # the vmap reference path, on the same random numbers
        patch.setattr(ensemble, "DenoisingMLP", type("NotThisClass", (), {}))
        reference = _run(twin, data)
    for key in ("loss_qvalue", "loss_actor", "loss_alpha", "q_estimate", "target_return"):
        assert fast[key].dtype == torch.float64, key
        torch.testing.assert_close(fast[key], reference[key], msg=key)
    (fast["loss_qvalue"] + fast["loss_actor"]).backward()
    grads = [p.grad for p in loss.value_network_params.values(True, True) if p.requires_grad]
    assert grads and all(g is not None and g.dtype == torch.float64 for g in grads)


def test_get_critic_returns_a_standalone_critic_with_the_trained_weights():
    critic = make_critic()
    loss = VDRLLoss(make_tanh_actor(), critic)
    optimizer = torch.optim.Adam(loss.value_network_params.values(True, True), lr=1e-2)
    for _ in range(3):
        optimizer.zero_grad()
        loss(make_batch(16))["loss_qvalue"].backward()
        optimizer.step()
    trained = [loss.get_critic(i) for i in range(2)]
    target = loss.get_critic(1, target=True)
    for member, online in zip(trained, (0, 1)):
        assert isinstance(member, DiffusionCritic) and member is not critic
        for name, value in member.denoiser.state_dict().items():
            torch.testing.assert_close(value, loss.value_network_params.get(tuple(name.split(".")))[online].data)
    for name, value in target.denoiser.state_dict().items():
        torch.testing.assert_close(value, loss.target_value_network_params.get(tuple(name.split(".")))[1].data)
    # the training moved the weights away from the critic the user built, and the copies are independent of the loss
    assert not torch.equal(trained[0].denoiser.body[-1].weight, critic.denoiser.body[-1].weight)
    trained[0].denoiser.body[-1].weight.data.add_(1.0)
    assert not torch.equal(trained[0].denoiser.body[-1].weight, loss.value_network_params["body", "3", "weight"][0])
    # a returned critic samples like the loss's own ensemble does for that member
    observation, action = torch.randn(4, 3), torch.rand(4, 2) * 2 - 1
    noise = torch.randn(10, 5, 4, 1)
    from torchrl_vdrl.ensemble import ensemble_sample

    expected = ensemble_sample(loss.critic, loss.value_network_params.detach(), observation, action, 5,
                               noise=noise.expand(2, *noise.shape))[1]
    torch.testing.assert_close(trained[1].sample(observation, action, 5, noise=noise), expected.detach())
    with pytest.raises(IndexError, match="index 2.*2 critics"):
        loss.get_critic(2)


# ------------------------------------------------------------------ the recipe's GPU paths, exercised on the CPU
def _config(overrides):
    from hydra import compose, initialize_config_dir

    from .test_recipe import TINY

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


def test_an_on_disk_buffer_stays_on_the_cpu_and_hands_batches_to_the_training_device(tmp_path):
    # LazyMemmapStorage refuses CUDA; "meta" stands in for it here: any device that is not the CPU.
    from torchrl_vdrl.factories import make_replay_buffer

    buffer = make_replay_buffer(_config(["replay_buffer.on_disk=true"]), torch.device("meta"), str(tmp_path))
    buffer.extend(make_batch(32))
    assert buffer.storage.device == torch.device("cpu")
    batch = buffer.sample()
    assert batch.batch_size == (256,) and batch["observation"].device.type == "meta"


def test_cudagraphs_get_capturable_optimisers():
    from torchrl_vdrl.factories import make_loss, make_optimizers

    for cudagraphs in (False, True):
        cfg = _config([f"cudagraphs={str(cudagraphs).lower()}"])
        loss, _ = make_loss(cfg, make_tanh_actor(), make_critic())
        optimizers = make_optimizers(cfg, loss)
        assert sorted(optimizers) == ["actor", "alpha", "critic"]
        assert all(group["capturable"] is cudagraphs for o in optimizers.values() for group in o.param_groups)


def test_the_recipe_evaluates_on_the_training_device(monkeypatch):
    recipe = load_recipe()
    built = []

    class Stop(Exception):
        pass

    def make_env(cfg, seed, device="cpu"):
        built.append(torch.device(device))
        if len(built) == 2:  # the training env, then the evaluation env: enough seen
            raise Stop
    monkeypatch.setattr(recipe, "make_env", make_env)
    monkeypatch.setattr(recipe, "resolve_device", lambda name: torch.device("meta"))  # a stand-in for CUDA
    cfg = _config([])
    with pytest.raises(Stop):
        recipe.train(cfg, None)
    assert built[1] == torch.device("meta")


# ------------------------------------------------------------------ actors as TorchRL users build them
def _actor_like(reference, **kwargs):
    """``reference``'s network in another ProbabilisticActor (same weights): e.g. return_log_prob=False."""
    from torchrl.modules import ProbabilisticActor, TanhNormal

    return ProbabilisticActor(reference.module[0], in_keys=["loc", "scale"], distribution_class=TanhNormal,
                              distribution_kwargs={"low": -1.0, "high": 1.0}, **kwargs)


@pytest.mark.parametrize("kwargs", [{"return_log_prob": False}, {"return_log_prob": True, "log_prob_key": "sample_log_prob"}],
                         ids=["no_log_prob", "other_log_prob_key"])
def test_an_actor_that_writes_no_action_log_prob_keeps_the_entropy_term(kwargs):
    reference = make_tanh_actor()
    critic = make_critic()
    expected_loss = VDRLLoss(reference, copy.deepcopy(critic))
    loss = VDRLLoss(_actor_like(reference, **kwargs), copy.deepcopy(critic))
    loss.load_state_dict(expected_loss.state_dict())
    data = make_batch(16)
    out, expected = _run(loss, data.clone()), _run(expected_loss, data.clone())
    assert {"loss_alpha", "alpha", "entropy"} <= set(out.keys())
    for key in ("loss_qvalue", "loss_actor", "loss_alpha", "entropy", "target_return"):
        torch.testing.assert_close(out[key], expected[key], msg=key)


def test_log_pi_of_a_saturated_tanh_is_scored_on_the_draw_not_by_inverting_the_action():
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import ProbabilisticActor, TanhNormal

    class Saturated(torch.nn.Module):  # loc 6 and -7: tanh rounds most actions to +-1 in float32
        def __init__(self):
            super().__init__()
            self.loc = torch.nn.Parameter(torch.tensor([6.0, -7.0]))

        def forward(self, observation):
            return self.loc.expand(*observation.shape[:-1], 2), torch.ones(*observation.shape[:-1], 2)

    actor = ProbabilisticActor(TensorDictModule(Saturated(), ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               distribution_class=TanhNormal, distribution_kwargs={"low": -1.0, "high": 1.0})
    loss = VDRLLoss(actor, make_critic(), reduction="none")
    data = make_batch(64)
    torch.manual_seed(4)
    _, info = loss.actor_loss(data)
    torch.manual_seed(4)
    with set_exploration_type(ExplorationType.RANDOM):
        dist = actor.get_dist(TensorDict(observation=data["observation"], batch_size=[64]))
        action, exact = dist.rsample_and_log_prob()
    inverted = dist.log_prob(action)
    assert (exact - inverted).abs().max() > 0.1  # the two scores differ here: the check below can tell them apart
    torch.testing.assert_close(info["log_prob"], exact.detach())


# ------------------------------------------------------------------ target statistics follow any target updater
def _statistics(loss):
    norm = loss.return_normalizer
    return torch.stack([norm.loc, norm.var]).clone(), torch.stack([norm.target_loc, norm.target_var]).clone()


def _weights(loss):
    return loss.value_network_params["body", "3", "bias"].detach().clone(), loss.target_value_network_params["body", "3", "bias"].clone()


@pytest.mark.parametrize("make_updater", ["soft_0.01", "hard_every_3"])
def test_target_statistics_move_when_and_as_the_target_weights_move(make_updater):
    from torchrl.objectives import HardUpdate, SoftUpdate

    loss = _loss()
    optimizer = torch.optim.Adam(loss.value_network_params.values(True, True), lr=1e-2)
    loss(make_batch(16))  # the first batch sets the target statistics (module doc); from here on only the updater moves them
    updater = SoftUpdate(loss, tau=0.01) if make_updater == "soft_0.01" else HardUpdate(loss, value_network_update_interval=3)
    moved = 0
    for step in range(8):
        for _ in range(2):  # two loss calls per target step: the statistics see both batches, the targets neither
            batch = make_batch(16)
            batch["next", "reward"].add_(5.0 * (step + 1))  # returns that keep growing: the statistics keep moving
            optimizer.zero_grad()
            loss(batch)["loss_qvalue"].backward()
            optimizer.step()
        (online, target), (weight, target_weight) = _statistics(loss), _weights(loss)
        loss.eval()
        loss(make_batch(16))  # an evaluation-only call moves nothing
        loss.train()
        assert torch.equal(_statistics(loss)[1], target)
        updater.step()
        new_target, new_target_weight = _statistics(loss)[1], _weights(loss)[1]
        if make_updater == "soft_0.01":
            torch.testing.assert_close(new_target, target + 0.01 * (online - target))
            torch.testing.assert_close(new_target_weight, target_weight + 0.01 * (weight - target_weight))
        elif torch.equal(new_target_weight, weight):  # HardUpdate copied this step: the statistics too
            moved += 1
            torch.testing.assert_close(new_target, online)
        else:
            assert torch.equal(new_target, target) and torch.equal(new_target_weight, target_weight)
    assert make_updater == "soft_0.01" or moved == 2  # HardUpdate(interval 3) copies on its 4th and 8th step


def test_the_statistics_get_no_gradient_from_any_loss():
    loss = _loss()
    out = loss(make_batch(16))
    (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
    assert all(p.grad is None for p in loss.return_normalizer.statistics.values())


# ------------------------------------------------------------------ prioritised replay and loss masks
def test_priority_weights_weight_every_loss_and_the_td_error_ranks_surprising_transitions():
    data = make_batch(32)
    data["next", "reward"][:8] += 50.0  # eight transitions the critic cannot expect
    weights = torch.rand(32) + 0.5
    weighted = data.clone().set("priority_weight", weights)
    none = _loss(reduction="none")
    for _ in range(100):  # statistics of ordinary targets, so that the critic's draws spread by ~1, not by the outliers
        none.return_normalizer.update_(torch.randn(256, 1))
    mean = copy.deepcopy(none)
    mean.reduction = "mean"
    plain = _run(copy.deepcopy(none), data.clone())
    out_none = _run(none, weighted_none := weighted.clone())
    out_mean = _run(mean, weighted_mean := weighted.clone())
    # eq. 10 draws its noise before the TD error's extra chain: per element, the same numbers as without weights
    torch.testing.assert_close(out_none["loss_qvalue"], plain["loss_qvalue"] * weights)
    for key in ("loss_qvalue", "loss_actor", "loss_alpha"):
        torch.testing.assert_close(out_mean[key], out_none[key].sum() / weights.sum(), msg=key)
    for td in (weighted_none, weighted_mean):
        td_error = td["td_error"]
        assert td_error.shape == (32,) and (td_error >= 0).all()
        assert td_error[:8].min() > td_error[8:].max()
    assert "td_error" not in data.keys()  # no priority weights: no extra chain, nothing written


def test_a_loss_mask_keeps_padding_out_of_every_loss_and_of_the_return_statistics():
    data = make_batch(16)
    valid = torch.ones(16, 1, dtype=torch.bool)
    valid[10:] = False
    data.set(("collector", "mask"), valid)
    data["next", "reward"][10:] = float("nan")  # padding may hold anything
    none = _loss(reduction="none")
    mean = copy.deepcopy(none)
    mean.reduction = "mean"
    per_element, out = _run(none, data.clone()), _run(mean, data.clone())  # same seed, same draws
    total = out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]
    assert torch.isfinite(total)
    total.backward()
    assert all(torch.isfinite(p.grad).all() for p in mean.parameters() if p.grad is not None)
    for key in ("loss_qvalue", "loss_actor", "loss_alpha", "entropy", "q_estimate"):
        torch.testing.assert_close(out[key], per_element[key][:10].mean(), msg=key)
    # the first batch sets the statistics: from the ten valid targets only
    targets = per_element["target_return"][:10]
    torch.testing.assert_close(mean.return_normalizer.loc, targets.mean())
    torch.testing.assert_close(mean.return_normalizer.var, targets.var(correction=0))


def test_a_denoiser_with_dropout_runs_on_the_vmap_path_under_the_losss_vmap_randomness(monkeypatch):
    """Random layers in a denoiser need vmap randomness on the reference path, which the loss takes from TorchRL's
    ``vmap_randomness`` (detected from its modules, or set by the user) instead of hard-coding it."""
    import torchrl_vdrl.ensemble as ensemble
    from torchrl_vdrl import DenoisingMLP, NoiseSchedule

    denoiser = DenoisingMLP(3, 2, (32, 32))
    denoiser.body.insert(1, torch.nn.Dropout(0.1))
    loss = VDRLLoss(make_tanh_actor(), DiffusionCritic(denoiser, NoiseSchedule(10)))
    assert loss.vmap_randomness == "different"  # TorchRL detects the dropout
    monkeypatch.setattr(ensemble, "DenoisingMLP", type("NotThisClass", (), {}))  # the vmap path
    out = loss(make_batch(8))
    assert torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_actor"])
    loss.set_vmap_randomness("error")
    with pytest.raises(RuntimeError, match="randomness"):
        loss(make_batch(8))


def test_the_compiled_loss_gives_the_eager_losses_and_gradients():
    import torch._inductor.config as inductor_config

    loss = _loss(check_finite=False)  # the finiteness check syncs the host: a graph break, so the recipe turns it off
    compiled_loss = copy.deepcopy(loss)
    data = make_batch(16)
    with inductor_config.patch(fallback_random=True):  # the eager random streams, so that draws match
        compiled = _run(torch.compile(compiled_loss), data.clone())
    eager = _run(loss, data.clone())
    for key in ("loss_qvalue", "loss_actor", "loss_alpha", "q_estimate", "target_return", "entropy"):
        torch.testing.assert_close(compiled[key], eager[key], rtol=1e-4, atol=1e-4, msg=key)
    for model, out in ((compiled_loss, compiled), (loss, eager)):
        (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
    for (name, p), q in zip(loss.named_parameters(), compiled_loss.parameters()):
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-3, atol=1e-5, msg=name)


def test_an_estimator_assigned_to_the_loss_discounts_the_target():
    from torchrl.objectives import ValueEstimators
    from torchrl.objectives.value import TD0Estimator

    data = make_batch(16)
    assigned, made = _loss(), _loss(gamma=0.3)
    assigned.load_state_dict(made.state_dict())
    assigned.value_estimator = TD0Estimator(gamma=0.3, value_network=None)
    torch.testing.assert_close(_run(assigned, data.clone())["target_return"], _run(made, data.clone())["target_return"])
    default = _loss()
    # The same networks at gamma 0.99 (the estimator's gamma is in the state dict: leave it out), so that the check
    # above can fail.
    networks = {k: v for k, v in made.state_dict().items() if "value_estimator" not in k}
    default.load_state_dict(networks, strict=False)
    assert default.value_estimator.gamma == pytest.approx(0.99)
    assert not torch.allclose(_run(default, data.clone())["target_return"], _run(made, data.clone())["target_return"])
    with pytest.raises(NotImplementedError, match="TD\\(lambda\\).*Supported value types: \\['TD0'\\]"):
        made.make_value_estimator(ValueEstimators.TDLambda, gamma=0.5, lmbda=0.9)
