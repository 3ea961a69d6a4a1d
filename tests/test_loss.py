import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type
from torchrl.modules import DiffusionActor
from torchrl.objectives import SoftUpdate

from torchrl_vdrl import DenoisingMLP, DiffusionCritic, NoiseSchedule, VDRLLoss
from torchrl_vdrl import loss as loss_module
from torchrl_vdrl.ensemble import ensemble_location, ensemble_sample

from .conftest import ACT_DIM, OBS_DIM, make_batch, make_critic, make_deterministic_actor, make_tanh_actor


def _warm_critic(loss, steps=3):
    """A few critic updates, so that the zero-initialised output layers carry signal back to every layer."""
    optimizer = torch.optim.Adam(loss.value_network_params.values(True, True), 1e-2)
    for _ in range(steps):
        optimizer.zero_grad()
        loss(make_batch())["loss_qvalue"].backward()
        optimizer.step()


def _grads(params):
    return {k: v.grad for k, v in params.items(True, True) if v.requires_grad}  # buffers excluded


def _zero_grads(loss):
    for p in loss.parameters():
        p.grad = None


def test_default_keys_and_set_keys():
    loss = VDRLLoss(make_tanh_actor(), make_critic())
    assert loss.tensor_keys.action == "action" and loss.tensor_keys.reward == "reward"
    assert loss.tensor_keys.action == "action" and loss.tensor_keys.terminated == "terminated"
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(rewardd="r")
    loss.set_keys(reward="my_reward")
    assert loss.value_estimator.tensor_keys.reward == "my_reward"
    assert ("next", "my_reward") in loss.in_keys and ("next", "reward") not in loss.in_keys
    out = loss(make_batch(reward_key="my_reward"))
    assert torch.isfinite(out["loss_qvalue"])
    with pytest.raises(KeyError):
        loss(make_batch())  # the default key is no longer read


def test_gradient_isolation_per_loss_term():
    loss = VDRLLoss(make_tanh_actor(), make_critic())
    _warm_critic(loss)
    out = loss(make_batch())

    _zero_grads(loss)
    out["loss_qvalue"].backward(retain_graph=True)
    assert all(g is None for g in _grads(loss.actor_network_params).values())
    assert loss.log_alpha.grad is None
    assert all(g is not None and g.abs().sum() > 0 for g in _grads(loss.value_network_params).values())

    _zero_grads(loss)
    out["loss_actor"].backward(retain_graph=True)
    assert all(g is None for g in _grads(loss.value_network_params).values())
    assert loss.log_alpha.grad is None
    assert all(g is not None and g.abs().sum() > 0 for g in _grads(loss.actor_network_params).values())

    _zero_grads(loss)
    out["loss_alpha"].backward(retain_graph=True)
    assert loss.log_alpha.grad is not None
    assert all(g is None for g in _grads(loss.actor_network_params).values())
    assert all(g is None for g in _grads(loss.value_network_params).values())

    _zero_grads(loss)
    (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
    for name, param in loss.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    for target in (loss.target_value_network_params, loss.target_actor_network_params):
        assert all(not v.requires_grad and v.grad is None for v in target.values(True, True))


def test_actor_loss_samples_actions_in_random_mode():
    seen = []

    def record(observation):
        seen.append(exploration_type())
        return torch.tanh(observation[..., :ACT_DIM])

    actor = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(OBS_DIM, OBS_DIM)), ["observation"], ["hidden"])
    actor = torch.nn.ModuleList([actor])  # a parametrised module is needed for convert_to_functional
    recording = TensorDictModule(record, ["observation"], ["action"])
    recording.extra = actor  # give it parameters
    loss = VDRLLoss(recording, make_critic(), entropy=False)
    loss.actor_loss(make_batch())
    assert seen and all(mode == ExplorationType.RANDOM for mode in seen)


def test_target_params_unchanged_by_backward_and_moved_by_tau():
    loss = VDRLLoss(make_tanh_actor(), make_critic())
    updater = SoftUpdate(loss, tau=0.1)
    before = {name: getattr(loss, name).clone() for name in ("target_value_network_params", "target_actor_network_params")}
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.5)
    out = loss(make_batch())
    (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
    for name, old in before.items():
        assert (getattr(loss, name) == old).all()
    optimizer.step()
    updater.step()
    for name, old in before.items():
        source = getattr(loss, name[len("target_"):])
        expected = old.apply(lambda t, s: t + 0.1 * (s.detach() - t), source)
        new = getattr(loss, name)
        for key, value in expected.items(True, True):
            torch.testing.assert_close(new.get(key), value)
        assert (new != old).any()


def test_tensordict_free_call_equals_tensordict_call():
    loss = VDRLLoss(make_tanh_actor(), make_critic())
    data = make_batch()
    state = {k: v.clone() for k, v in loss.state_dict().items()}  # a call updates the return normaliser: start both calls from one state
    torch.manual_seed(7)
    expected = loss(data.clone())
    kwargs = {"_".join(key) if isinstance(key, tuple) else key: data.get(key) for key in loss.in_keys}
    loss.load_state_dict(state)
    torch.manual_seed(7)
    values = loss(**kwargs)
    assert len(values) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, values):
        torch.testing.assert_close(value, expected[key])


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_reductions(reduction):
    data = make_batch(16)
    loss = VDRLLoss(make_tanh_actor(), make_critic(), reduction="none")
    state = {k: v.clone() for k, v in loss.state_dict().items()}
    torch.manual_seed(11)
    per_element = loss(data.clone())
    loss = VDRLLoss(make_tanh_actor(), make_critic(), reduction=reduction)
    loss.load_state_dict(state)
    torch.manual_seed(11)
    out = loss(data.clone())
    reduce = {"mean": torch.mean, "sum": torch.sum, "none": lambda x: x}[reduction]
    for key in ("loss_qvalue", "loss_actor", "loss_alpha"):
        torch.testing.assert_close(out[key], reduce(per_element[key]), rtol=1e-4, atol=1e-4)
    if reduction == "none":
        assert out.batch_size == (16,) and out["loss_qvalue"].shape == (16,) and out["q_estimate"].shape == (16,)
    else:
        assert out["loss_qvalue"].shape == () and out["alpha"].shape == ()


def test_state_dict_round_trip():
    loss = VDRLLoss(make_tanh_actor(), make_critic())
    _warm_critic(loss)
    state = {k: v.clone() for k, v in loss.state_dict().items()}
    assert any("return_normalizer" in k for k in state) and any(k.startswith("target_value_network_params") for k in state)
    other = VDRLLoss(make_tanh_actor(), make_critic())
    other.load_state_dict(state)
    for key, value in other.state_dict().items():
        torch.testing.assert_close(value, state[key])
    data = make_batch()
    torch.manual_seed(3)
    a = loss(data.clone())
    torch.manual_seed(3)
    b = other(data.clone())
    for key in loss.out_keys:
        torch.testing.assert_close(a[key], b[key])


def test_single_critic_is_copied_and_reinitialised_list_keeps_its_members():
    critic = make_critic()
    loss = VDRLLoss(make_tanh_actor(), critic, num_value_nets=3)
    weights = loss.value_network_params["condition_layer", "weight"]
    assert weights.shape[0] == 3
    torch.testing.assert_close(weights[0], critic.denoiser.condition_layer.weight)
    assert not torch.allclose(weights[1], weights[2]) and not torch.allclose(weights[0], weights[1])
    critics = [make_critic() for _ in range(2)]
    loss = VDRLLoss(make_tanh_actor(), critics)
    for i, member in enumerate(critics):
        torch.testing.assert_close(loss.value_network_params["condition_layer", "weight"][i], member.denoiser.condition_layer.weight)
    single = VDRLLoss(make_tanh_actor(), make_critic(), num_value_nets=1)
    assert torch.isfinite(single(make_batch())["loss_qvalue"])


def test_entropy_switch_and_deterministic_actor():
    assert "loss_alpha" not in VDRLLoss(make_tanh_actor(), make_critic(), entropy=False)(make_batch()).keys()
    assert "loss_alpha" not in VDRLLoss(make_deterministic_actor(), make_critic(), entropy=False)(make_batch()).keys()
    with pytest.raises(ValueError, match="entropy=True needs a stochastic actor.*TensorDictModule.*entropy=False"):
        VDRLLoss(make_deterministic_actor(), make_critic())
    loss = VDRLLoss(make_tanh_actor(), make_critic())
    assert loss.target_entropy.item() == -ACT_DIM


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_value_nets": 0}, "num_value_nets"),
        ({"num_samples": 0}, "num_samples"),
        ({"selection": "max"}, "selection rule 'max'"),
        ({"reduction": "median"}, "reduction 'median'"),
        ({"gamma": 1.5}, "gamma"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VDRLLoss(make_tanh_actor(), make_critic(), **kwargs)


def test_mismatched_shapes_are_named():
    loss = VDRLLoss(make_tanh_actor(obs_dim=4), make_critic(obs_dim=4))
    with pytest.raises(ValueError, match="observation_dim=4"):
        loss(make_batch(obs_dim=3))


def test_nan_target_is_reported():
    data = make_batch()
    data["next", "reward"][0] = float("nan")
    with pytest.raises(FloatingPointError, match="target return"):
        VDRLLoss(make_tanh_actor(), make_critic())(data)


def test_value_estimates_reach_the_true_return():
    """r = 100 forever, gamma = 0.8: every Q is exactly 500. Checks magnitudes, not just rankings."""
    loss = VDRLLoss(make_deterministic_actor(), make_critic(width=64), gamma=0.8, entropy=False)
    updater = loss.make_target_updater(tau=0.1)
    optimizer = torch.optim.Adam(loss.value_network_params.values(True, True), 1e-3)
    for _ in range(700):
        data = make_batch(64)
        data["next", "reward"].fill_(100.0)
        loss_qvalue, _ = loss.value_loss(data)  # the critics' half of forward(): the actor's chain is not needed
        optimizer.zero_grad()
        loss_qvalue.backward()
        optimizer.step()
        updater.step()
    q = loss.q_estimate(torch.randn(256, OBS_DIM), torch.rand(256, ACT_DIM) * 2 - 1)
    assert q.mean().item() == pytest.approx(500, rel=0.03)


def _diffusion_actor():
    return DiffusionActor(action_dim=ACT_DIM, obs_dim=OBS_DIM, num_steps=5)


@pytest.mark.parametrize("make_actor", [make_tanh_actor, make_deterministic_actor, _diffusion_actor])
def test_short_training_loop_with_each_actor_kind(make_actor):
    actor = make_actor()
    loss = VDRLLoss(actor, make_critic(), entropy=make_actor is make_tanh_actor)
    updater = loss.make_target_updater(tau=0.05)
    optimizer = torch.optim.Adam(loss.parameters(), 1e-3)
    actor_before = loss.actor_network_params.clone()
    target_before = loss.target_actor_network_params.clone()
    for _ in range(10):
        out = loss(make_batch())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        assert torch.isfinite(total)
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        updater.step()
    assert (loss.actor_network_params != actor_before).any()
    assert (loss.target_actor_network_params != target_before).any()
    # the collector's actor is the module handed to the loss: it acts with the trained weights
    td = TensorDict(observation=torch.randn(4, OBS_DIM), batch_size=[4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        live = actor(td.clone())["action"]
        with actor_before.to_module(actor):
            untrained = actor(td.clone())["action"]
        with loss.actor_network_params.to_module(actor):
            trained = actor(td.clone())["action"]
    assert live.shape == (4, ACT_DIM)
    torch.testing.assert_close(live, trained)
    assert not torch.allclose(live, untrained)


# ------------------------------------------------------------------ the equations, term by term, through VDRLLoss
def _perturbed_loss(critic=None, **kwargs) -> VDRLLoss:
    """A VDRLLoss whose online and target critics, online and target actors, and online and target return
    statistics all differ, with alpha = 0.5: a test can tell which of each the loss uses."""
    loss = VDRLLoss(make_tanh_actor(), make_critic() if critic is None else critic, **kwargs)
    loss.return_normalizer.update_(torch.randn(64, 1) * 3 + 10)
    loss.return_normalizer.target_loc.sub_(4.0)
    loss.return_normalizer.target_var.mul_(2.0)
    with torch.no_grad():
        for params in (loss.value_network_params, loss.actor_network_params):
            for p in params.values(True, True):
                if p.requires_grad:
                    p.add_(torch.randn_like(p) * 0.3)
        for params in (loss.target_value_network_params, loss.target_actor_network_params):
            for p in params.values(True, True):
                if p.is_floating_point():
                    p.add_(torch.randn_like(p) * 0.3)  # targets that differ from the online nets and per critic
        if loss.entropy:
            loss.log_alpha.fill_(math.log(0.5))
    return loss


def _batch_with_terminals() -> TensorDict:
    data = make_batch(16)
    data["next", "terminated"][:4] = True
    data["next", "done"][:4] = True
    return data


def _next_actions(loss, observation, params, seed):
    """a' ~ pi(. | s') with the given actor weights, sampled (random mode), with the loss's first draws."""
    torch.manual_seed(seed)
    td = TensorDict(observation=observation, batch_size=observation.shape[:-1])
    with set_exploration_type(ExplorationType.RANDOM), params.to_module(loss.actor_network):
        td = loss.actor_network(td)
    return td["action"], td.get("action_log_prob", None)


def _expected_targets(loss, data, seed, actor_params=None):
    """Eq. 11 per critic, from the *target* actor (or ``actor_params``), critics and statistics:
    r + gamma (1 - term) (Z_i' - alpha log pi')."""
    actor_params = loss.target_actor_network_params if actor_params is None else actor_params
    action, log_prob = _next_actions(loss, data["next", "observation"], actor_params, seed)
    samples = ensemble_sample(loss.critic, loss.target_value_network_params, data["next", "observation"], action,
                              target=True, coupling=loss.coupling)[:, 0]  # [N, B, 1]
    if loss.entropy:
        samples = samples - loss.log_alpha.exp() * log_prob.unsqueeze(-1)
    alive = (~data["next", "terminated"]).float()
    return data["next", "reward"] + 0.99 * alive * samples


@pytest.mark.parametrize("entropy", [True, False])
@pytest.mark.parametrize("selection", ["min", "mean"])
def test_target_is_eq_11_from_the_target_networks_with_the_soft_term(entropy, selection):
    loss = _perturbed_loss(entropy=entropy, selection=selection)
    data = _batch_with_terminals()
    expected = _expected_targets(loss, data, seed=3)
    expected = expected.min(0).values if selection == "min" else expected.mean(0)
    torch.manual_seed(3)
    _, info = loss.value_loss(data.clone())
    torch.testing.assert_close(info["target_return"], expected.squeeze(-1), rtol=1e-4, atol=1e-4)


def test_online_target_policy_draws_the_next_action_from_the_current_policy():
    loss = _perturbed_loss(target_policy="online")
    data = _batch_with_terminals()
    expected = _expected_targets(loss, data, seed=3, actor_params=loss.actor_network_params).min(0).values
    from_target_policy = _expected_targets(loss, data, seed=3).min(0).values
    assert not torch.allclose(expected, from_target_policy, atol=1e-2)  # the two policies differ in this loss
    torch.manual_seed(3)
    _, info = loss.value_loss(data.clone())
    torch.testing.assert_close(info["target_return"], expected.squeeze(-1), rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="'behaviour'.*target.*online"):
        VDRLLoss(make_tanh_actor(), make_critic(), target_policy="behaviour")


def _regressed_critic(detach: bool = True) -> DiffusionCritic:
    return DiffusionCritic(DenoisingMLP(OBS_DIM, ACT_DIM, (32, 32)), NoiseSchedule(10), location_regression=0.5,
                           detach_location=detach)


def _spy_location_target(monkeypatch) -> dict:
    seen = {}
    real = loss_module.ensemble_denoising_loss

    def spy(*args, location_target=None, **kwargs):
        seen["location_target"] = None if location_target is None else location_target.clone()
        return real(*args, location_target=location_target, **kwargs)

    monkeypatch.setattr(loss_module, "ensemble_denoising_loss", spy)
    return seen


@pytest.mark.parametrize("selection", ["min", "mean"])
def test_expected_location_target_is_eq_11_on_the_target_critics_locations(monkeypatch, selection):
    # r + gamma (1 - term) (sel_i m_i(s', a') - alpha log pi'), with the same a' as eq. 11's sample and the target
    # critics' locations de-normalised with the target statistics; eq. 11's sampled target is unchanged.
    loss = _perturbed_loss(_regressed_critic(), selection=selection, location_target="expected")
    data = _batch_with_terminals()
    sampled = _expected_targets(loss, data, seed=3)
    action, log_prob = _next_actions(loss, data["next", "observation"], loss.target_actor_network_params, seed=3)
    locations = torch.stack([
        loss.critic.normalizer.denormalize(loss.get_critic(i, target=True).denoiser.location(data["next", "observation"],
                                                                                              action), target=True)
        for i in range(2)
    ])
    locations = locations.min(0).values if selection == "min" else locations.mean(0)
    alive = (~data["next", "terminated"]).float()
    expected = data["next", "reward"] + 0.99 * alive * (locations - 0.5 * log_prob.unsqueeze(-1))
    seen = _spy_location_target(monkeypatch)
    torch.manual_seed(3)
    _, info = loss.value_loss(data.clone())
    torch.testing.assert_close(seen["location_target"], expected, rtol=1e-4, atol=1e-4)
    sampled = sampled.min(0).values if selection == "min" else sampled.mean(0)
    torch.testing.assert_close(info["target_return"], sampled.squeeze(-1), rtol=1e-4, atol=1e-4)
    assert not torch.allclose(seen["location_target"], sampled, atol=1e-2)  # the two targets differ here
    torch.testing.assert_close(seen["location_target"][:4], data["next", "reward"][:4])  # terminal: the reward


def test_expected_location_target_moves_only_the_locations_gradient(monkeypatch):
    # Same draws, the two location targets: eq. 10's gradient (every parameter outside m(s, a)) is the same, and m's
    # gradient is that of w (location target - m(s, a))^2 in the normalised space, summed over critics.
    data = _batch_with_terminals()
    seen = _spy_location_target(monkeypatch)

    def gradients(location_target):
        torch.manual_seed(0)
        loss = _perturbed_loss(_regressed_critic(), location_target=location_target)
        torch.manual_seed(7)
        value, _ = loss.value_loss(data.clone())
        value.backward()
        return loss, seen.get("location_target"), _grads(loss.value_network_params)

    _, _, sampled = gradients("sampled")
    expected_loss, location_target, expected = gradients("expected")
    for key in expected:
        if key[0] != "location_net":
            torch.testing.assert_close(expected[key], sampled[key], rtol=1e-5, atol=1e-6)
    params = {k: v.detach().requires_grad_() for k, v in expected_loss.value_network_params.items(True, True)
              if k[0] == "location_net"}
    y = expected_loss.critic.normalizer.normalize(location_target)
    hand = 0.0
    for i in range(2):
        member = expected_loss.get_critic(i).denoiser
        layers = {".".join(k[1:]): v[i] for k, v in params.items()}
        m = torch.func.functional_call(member.location_net, layers, (torch.cat([data["observation"], data["action"]], -1),))
        hand = hand + 0.5 * (y - m).square().squeeze(-1).mean()
    hand.backward()
    moved = False
    for key, param in params.items():
        torch.testing.assert_close(expected[key], param.grad, rtol=1e-4, atol=1e-6)
        moved |= not torch.allclose(expected[key], sampled[key], atol=1e-6)
    assert moved  # the location target changes m's gradient


def test_expected_location_target_needs_a_location_regression():
    with pytest.raises(ValueError, match="location_target='expected' needs critics with location_regression > 0"):
        VDRLLoss(make_tanh_actor(), make_critic(), location_target="expected")
    with pytest.raises(ValueError, match="Unknown location_target 'mean'"):
        VDRLLoss(make_tanh_actor(), _regressed_critic(), location_target="mean")


def _spy_centred_targets(monkeypatch, loss) -> dict:
    """What eq. 10 and the location regression fit after the critic centres them (its ``centre``), in raw returns:
    u + m and (location error) + m, one row per critic."""
    seen = {}
    real = loss.critic.centre

    def spy(y, location, location_y=None, clip=None, anchor=None, side="both"):
        error, chain_u = real(y, location, location_y, clip, anchor, side)
        m = 0.0 if location is None else location.detach()
        seen.update(target=loss.critic.normalizer.denormalize((chain_u + m).detach()),
                    location_target=loss.critic.normalizer.denormalize((error + m).detach()))
        return error, chain_u

    monkeypatch.setattr(loss.critic, "centre", spy)
    return seen


@pytest.mark.parametrize("selection", ["min", "independent"])
def test_target_clip_fits_each_critic_the_target_within_b_of_its_own_location(monkeypatch, selection):
    # DSAC-T's bounded TD error with a fixed b: critic i's eq. 10 and location regression fit m_i + clamp(y - m_i, -b, b),
    # m_i its online location in raw returns; the reported target stays eq. 11's.
    loss = _perturbed_loss(_regressed_critic(detach=False), selection=selection, target_clip=1.0).eval()  # statistics fixed
    seen = _assert_targets_clipped_around(monkeypatch, loss, selection, _locations)
    torch.testing.assert_close(seen["location_target"], seen["target"])  # the regression fits the same clipped y


def _locations(loss, data) -> torch.Tensor:
    """Every online critic's location m_i(s, a) at the batch, raw returns [N, B, 1]."""
    with torch.no_grad():
        return torch.stack([loss.critic.normalizer.denormalize(loss.get_critic(i).denoiser.location(
            data["observation"], data["action"])) for i in range(loss.num_value_nets)])


def _assert_targets_clipped_around(monkeypatch, loss, selection, centres_of) -> dict:
    """Eq. 10 fits c_i + clamp(y - c_i, -b, b) for each critic i, c = ``centres_of(loss, data)``, with b the median
    distance (some elements clipped, some not), or only its upper or lower bound (``loss.target_clip_side``); the
    reported target stays eq. 11's. Returns what the critic saw."""
    data = _batch_with_terminals()
    target = _expected_targets(loss, data, seed=6).detach()  # [N, 16, 1]
    target = target.min(0).values if selection == "min" else target
    centres = centres_of(loss, data)
    loss.target_clip = b = float((target - centres).abs().median())
    side = loss.target_clip_side
    expected = centres + (target - centres).clamp(None if side == "above" else -b, None if side == "below" else b)
    seen = _spy_centred_targets(monkeypatch, loss)
    torch.manual_seed(6)
    _, info = loss.value_loss(data.clone())
    torch.testing.assert_close(seen["target"].reshape(expected.shape), expected, rtol=1e-4, atol=1e-4)
    distance = target - centres
    moved = {"both": distance.abs() > b, "above": distance > b, "below": distance < -b}[side]
    assert 0 < moved.float().mean() < 1  # some targets clipped, some not
    reported = target if selection == "min" else target.mean(0)
    torch.testing.assert_close(info["target_return"], reported.squeeze(-1), rtol=1e-4, atol=1e-4)
    return seen


def _noiseless_chains(loss, data) -> torch.Tensor:
    """Every online critic's reverse chain at the batch's (s, a) from x_T = 0 with no noise, raw returns [N, B, 1],
    through the single critic's own ``sample`` (not the ensemble path the loss takes)."""
    observation, action = data["observation"], data["action"]
    with torch.no_grad():
        return torch.stack([
            loss.get_critic(i).sample(observation, action, noise=torch.zeros(loss.critic.noise_draws, 1,
                                                                             *observation.shape[:-1], 1))[0]
            for i in range(loss.num_value_nets)
        ])


@pytest.mark.parametrize("location_head", [True, False])
@pytest.mark.parametrize("selection", ["min", "independent"])
def test_chain_centred_clip_bounds_each_critics_target_around_its_own_noiseless_chain(monkeypatch, selection,
                                                                                      location_head):
    # target_clip_centre="chain": critic i fits c_i + clamp(y - c_i, -b, b), c_i its noiseless chain at (s, a); no
    # location regression is needed, nor a location head.
    critic = DiffusionCritic(DenoisingMLP(3, 2, (32, 32), location_head=location_head), NoiseSchedule(10))
    loss = _perturbed_loss(critic, selection=selection, target_clip=1.0, target_clip_centre="chain").eval()
    centres = _noiseless_chains(loss, _batch_with_terminals())
    assert not torch.allclose(centres[0], centres[1])  # each critic its own centre
    _assert_targets_clipped_around(monkeypatch, loss, selection, _noiseless_chains)


@pytest.mark.parametrize("side", ["above", "below"])
def test_one_sided_clip_moves_only_the_targets_beyond_b_on_its_side(monkeypatch, side):
    # target_clip_side="above": critic i fits min(y, c_i + b), a target far below its centre as it is; "below" the mirror.
    loss = _perturbed_loss(_regressed_critic(detach=False), selection="min", target_clip=1.0, target_clip_centre="chain",
                           target_clip_side=side).eval()
    seen = _assert_targets_clipped_around(monkeypatch, loss, "min", _noiseless_chains)
    centres = _noiseless_chains(loss, _batch_with_terminals())
    distance = seen["target"].reshape(centres.shape) - centres
    beyond = distance < -loss.target_clip - 1e-3 if side == "above" else distance > loss.target_clip + 1e-3
    assert beyond.any()  # a target left beyond b on the unbounded side


def test_chain_centre_needs_a_clip_and_is_one_of_the_allowed():
    with pytest.raises(ValueError, match="target_clip_centre='chain' needs target_clip"):
        VDRLLoss(make_tanh_actor(), make_critic(), target_clip_centre="chain")
    with pytest.raises(ValueError, match="Unknown target_clip_centre 'mean'"):
        VDRLLoss(make_tanh_actor(), make_critic(), target_clip=1.0, target_clip_centre="mean")
    with pytest.raises(ValueError, match="target_clip_side='above' needs target_clip"):
        VDRLLoss(make_tanh_actor(), make_critic(), target_clip_side="above")
    with pytest.raises(ValueError, match="Unknown target_clip_side 'up'; allowed are"):
        VDRLLoss(make_tanh_actor(), make_critic(), target_clip=1.0, target_clip_centre="chain", target_clip_side="up")


def test_target_clip_bounds_the_expected_location_target_too(monkeypatch):
    loss = _perturbed_loss(_regressed_critic(), location_target="expected", target_clip=0.5).eval()
    data = _batch_with_terminals()
    locations = _locations(loss, data)
    seen = _spy_centred_targets(monkeypatch, loss)
    loss.value_loss(data.clone())
    distance = (seen["location_target"].reshape(locations.shape) - locations).abs()
    assert distance.max() <= 0.5 + 1e-4 and (distance > 0.5 - 1e-4).any()  # within b, and clipped somewhere


def test_target_clip_bounds_the_pull_of_a_distant_target():
    # Beyond b, a target pulls the critics as one at b: the losses and gradients for y = m + 5 and y = m + 500 agree
    # under the same draws; within b they differ.
    critic = _regressed_critic(detach=False)

    def gradients(offset, clip):
        torch.manual_seed(0)
        loss = VDRLLoss(make_tanh_actor(), critic, target_clip=clip, entropy=False)
        loss.return_normalizer.update_(torch.randn(64, 1) * 3)
        loss.eval()  # the normaliser's statistics stay those above, whatever the target
        data = make_batch(16)
        with torch.no_grad():
            locations = loss.critic.normalizer.denormalize(loss.get_critic(0).denoiser.location(data["observation"],
                                                                                                data["action"]))
        loss.sample_selection.forward = lambda td, **kwargs: td.set(loss.tensor_keys.value_target, locations + offset)
        value, _ = loss.value_loss(data)
        value.backward()
        return value.detach(), _grads(loss.value_network_params)

    near, near_grads = gradients(5.0, 2.0)
    far, far_grads = gradients(500.0, 2.0)
    torch.testing.assert_close(near, far)
    for key in near_grads:
        torch.testing.assert_close(near_grads[key], far_grads[key])
    unclipped, _ = gradients(5.0, 50.0)
    assert not torch.allclose(unclipped, near, rtol=1e-3)


@pytest.mark.parametrize("clip", [0.0, -1.0, float("inf"), "1", True])
def test_target_clip_needs_a_positive_bound_and_a_location_regression(clip):
    with pytest.raises(ValueError, match=f"target_clip must be a finite number > 0.*got {clip!r}"):
        VDRLLoss(make_tanh_actor(), _regressed_critic(), target_clip=clip)
    with pytest.raises(ValueError, match="target_clip needs critics with location_regression > 0"):
        VDRLLoss(make_tanh_actor(), make_critic(), target_clip=1.0)


def test_n_step_data_is_discounted_by_gamma_to_the_n(tmp_path):
    """TorchRL's MultiStep writes ``steps_to_next_obs`` (n, or fewer before a terminal state) and sums the n
    rewards: eq. 11's bootstrap must then be discounted by gamma^n, as TorchRL's TD(0) does with the key."""
    loss = _perturbed_loss(entropy=False)
    data = _batch_with_terminals()
    steps = torch.randint(1, 4, (16, 1))
    data["steps_to_next_obs"] = steps
    expected = _expected_targets(loss, data, seed=5).min(0).values  # gamma^1
    reward = data["next", "reward"]
    expected = reward + (expected - reward) * 0.99 ** (steps - 1).float()
    torch.manual_seed(5)
    _, info = loss.value_loss(data.clone())
    torch.testing.assert_close(info["target_return"], expected.squeeze(-1), rtol=1e-4, atol=1e-4)


def test_independent_selection_trains_each_critic_on_its_own_target(monkeypatch):
    loss = _perturbed_loss(selection="independent")
    data = _batch_with_terminals()
    expected = _expected_targets(loss, data, seed=4)
    seen = {}
    real = loss_module.ensemble_denoising_loss

    def spy(critic, params, observation, action, target, per_member_targets=False, **kwargs):
        seen.update(target=target.clone(), per_member=per_member_targets)
        return real(critic, params, observation, action, target, per_member_targets=per_member_targets, **kwargs)

    monkeypatch.setattr(loss_module, "ensemble_denoising_loss", spy)
    torch.manual_seed(4)
    loss.value_loss(data.clone())
    assert seen["per_member"] is True and seen["target"].shape == (2, 16, 1)
    torch.testing.assert_close(seen["target"], expected, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(seen["target"][0], seen["target"][1])


@pytest.mark.parametrize("selection", ["min", "independent"])
def test_targets_per_transition_give_each_transition_m_independent_eq_10_terms(monkeypatch, selection):
    # M eq. 11 targets per transition, each drawn as the single target is (target actor, critics, statistics),
    # each scored by its own eq. 10 term on the transition's (s, a); the loss is their mean.
    m = 3
    loss = _perturbed_loss(selection=selection, targets_per_transition=m)
    data = _batch_with_terminals()
    expected = _expected_targets(loss, data.expand(m, 16).clone(), seed=6)  # [N, M, B, 1]
    if selection == "min":
        expected = expected.min(0).values
    seen = {}
    real = loss_module.ensemble_denoising_loss

    def spy(critic, params, observation, action, target, **kwargs):
        out = real(critic, params, observation, action, target, **kwargs)
        seen.update(observation=observation, action=action, target=target.clone(), terms=out.detach())
        return out

    monkeypatch.setattr(loss_module, "ensemble_denoising_loss", spy)
    torch.manual_seed(6)
    value, info = loss.value_loss(data.clone())
    torch.testing.assert_close(seen["target"], expected, rtol=1e-4, atol=1e-4)
    draws = seen["target"] if selection == "min" else seen["target"][0]
    assert not torch.allclose(draws[0], draws[1])  # independent draws, not one target repeated
    for name in ("observation", "action"):
        assert seen[name].shape == (m, 16, data[name].shape[-1])
        torch.testing.assert_close(seen[name], data[name].expand(m, *data[name].shape))
    torch.testing.assert_close(value, seen["terms"].sum(0).mean(0).mean())
    per_transition = expected.mean(0) if selection == "min" else expected.mean(1).mean(0)
    torch.testing.assert_close(info["target_return"], per_transition.squeeze(-1), rtol=1e-4, atol=1e-4)


def test_more_targets_per_transition_lower_the_loss_noise_not_its_mean():
    def losses(m):
        loss = _perturbed_loss(targets_per_transition=m)
        data = _batch_with_terminals()
        values = []
        for seed in range(16):
            torch.manual_seed(seed)
            values.append(loss.value_loss(data.clone())[0].detach())
        return torch.stack(values)

    torch.manual_seed(0)
    one = losses(1)
    torch.manual_seed(0)  # the same networks
    eight = losses(8)
    assert eight.std() < 0.6 * one.std()  # 1 / sqrt(8) = 0.35 expected
    assert (eight.mean() - one.mean()).abs() < 3 * one.std() / 16**0.5
    with pytest.raises(ValueError, match="targets_per_transition"):
        VDRLLoss(make_tanh_actor(), make_critic(), targets_per_transition=0)


@pytest.mark.parametrize("entropy, actor_critics", [(True, "online"), (False, "online"), (True, "target")])
def test_actor_loss_is_eq_13_min_over_critics_of_the_mc_mean_plus_alpha_log_pi(entropy, actor_critics):
    loss = _perturbed_loss(entropy=entropy, num_samples=3, reduction="none", actor_critics=actor_critics)
    data = make_batch(16)
    action, log_prob = _next_actions(loss, data["observation"], loss.actor_network_params, seed=5)
    target = actor_critics == "target"  # the Polyak copies with the target statistics, else the online ones
    params = loss.target_value_network_params if target else loss.value_network_params
    samples = ensemble_sample(loss.critic, params, data["observation"], action, 3, target=target,
                              coupling=loss.coupling)  # [N, K, B, 1]
    means = samples.mean(1).squeeze(-1)
    assert not torch.allclose(means[0], means[1])  # the min over critics matters here
    expected = -means.min(0).values + (loss.log_alpha.exp() * log_prob if entropy else 0)
    torch.manual_seed(5)
    actual, info = loss.actor_loss(data.clone())
    torch.testing.assert_close(actual, expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(info["q_estimate"], means.min(0).values, rtol=1e-4, atol=1e-4)


def test_actor_loss_on_the_target_critics_reaches_the_actor_only():
    loss = _perturbed_loss(actor_critics="target")
    other = _perturbed_loss(actor_critics="online")
    other.load_state_dict(loss.state_dict())
    data = make_batch(16)
    torch.manual_seed(5)
    target_value, _ = loss.actor_loss(data.clone())
    torch.manual_seed(5)
    online_value, _ = other.actor_loss(data.clone())
    assert not torch.allclose(target_value, online_value, atol=1e-3)  # the switch changes whose samples are used
    target_value.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.actor_network_params.values(True, True)
               if p.requires_grad)
    assert all(p.grad is None for p in loss.value_network_params.values(True, True))
    with pytest.raises(ValueError, match="'critics'.*online.*target"):
        VDRLLoss(make_tanh_actor(), make_critic(), actor_critics="critics")


def _assert_the_actor_maximises(loss: VDRLLoss, data: TensorDict, values: torch.Tensor, log_prob: torch.Tensor) -> None:
    """``loss.actor_loss`` (its action drawn at seed 5) is -min_i values_i + alpha log pi, not eq. 13's samples' value,
    and its gradient reaches the actor only."""
    assert not torch.allclose(values[0], values[1])  # the min over critics matters here
    expected = -values.min(0).values + loss.log_alpha.exp() * log_prob
    torch.manual_seed(5)
    actual, info = loss.actor_loss(data.clone())
    torch.testing.assert_close(actual, expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(info["q_estimate"], values.min(0).values, rtol=1e-4, atol=1e-4)
    torch.manual_seed(5)
    samples_loss = _perturbed_loss(reduction="none")
    samples_loss.load_state_dict(loss.state_dict(), strict=False)  # (strict=False: the median's DDIM schedule)
    assert not torch.allclose(samples_loss.actor_loss(data.clone())[0], actual, atol=1e-3)  # eq. 13's samples differ
    actual.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.actor_network_params.values(True, True)
               if p.requires_grad)
    assert all(p.grad is None for p in loss.value_network_params.values(True, True))


def test_actor_value_location_maximises_the_critics_locations_and_reaches_the_actor_only():
    loss = _perturbed_loss(actor_value="location", reduction="none")
    data = make_batch(16)
    action, log_prob = _next_actions(loss, data["observation"], loss.actor_network_params, seed=5)
    locations = ensemble_location(loss.critic, loss.value_network_params, data["observation"], action).squeeze(-1)
    _assert_the_actor_maximises(loss, data, locations, log_prob)
    with pytest.raises(ValueError, match="'mean'.*samples.*location.*median"):
        VDRLLoss(make_tanh_actor(), make_critic(), actor_value="mean")
    with pytest.raises(ValueError, match="location head"):
        VDRLLoss(make_tanh_actor(), DiffusionCritic(DenoisingMLP(3, 2, num_cells=(16,), location_head=False),
                                                    NoiseSchedule(5)), actor_value="location")


def test_actor_value_median_maximises_each_critics_deterministic_chain_from_zero_and_reaches_the_actor_only():
    loss = _perturbed_loss(actor_value="median", reduction="none")
    data = make_batch(16)
    action, log_prob = _next_actions(loss, data["observation"], loss.actor_network_params, seed=5)
    ddim = NoiseSchedule(10, reverse_variance="ddim")  # the critics' betas (make_critic: T = 10, cosine), DDIM's steps
    medians = torch.stack([  # each critic by hand: its own module, DDIM's chain, x_T = 0
        loss.get_critic(i).sample(data["observation"], action, noise=torch.zeros(1, 1, 16, 1), schedule=ddim)[0, :, 0]
        for i in range(2)
    ])
    _assert_the_actor_maximises(loss, data, medians, log_prob)
    learned = DiffusionCritic(DenoisingMLP(3, 2, num_cells=(16,), learned_variance=True),
                              NoiseSchedule(5, reverse_variance="learned"))
    with pytest.raises(ValueError, match="actor_value='median' needs a reverse variance that is not 'learned'"):
        VDRLLoss(make_tanh_actor(), learned, actor_value="median")


def test_temperature_moves_toward_the_target_entropy():
    loss = VDRLLoss(make_tanh_actor(), make_critic())  # target entropy -|A| = -2
    for log_prob, alpha_should in ((5.0, "rise"), (-5.0, "fall")):  # entropy -5 is below the target, 5 above
        loss.log_alpha.grad = None
        value = loss.alpha_loss(torch.full((8,), log_prob))
        torch.testing.assert_close(value, -loss.log_alpha.detach() * (log_prob - ACT_DIM))
        value.backward()
        descent = -loss.log_alpha.grad.item()  # the direction a gradient step moves log alpha
        assert (descent > 0) == (alpha_should == "rise"), (log_prob, descent)
