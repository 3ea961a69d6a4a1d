"""The batched ensemble (the fast path) against torch.vmap over to_module (the plain reference path)."""
import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_vdrl import DenoisingMLP, DiffusionCritic, NoiseSchedule, VDRLLoss
from torchrl_vdrl.ensemble import ensemble_denoising_loss, ensemble_location, ensemble_sample

from .conftest import make_batch, make_deterministic_actor, make_tanh_actor


def _members(activation=nn.Mish, variance="posterior"):
    schedule = NoiseSchedule(4, reverse_variance=variance)
    learned = variance == "learned"
    critics = [
        DiffusionCritic(DenoisingMLP(3, 2, (16, 16), activation=activation, learned_variance=learned), schedule)
        for _ in range(3)
    ]
    for critic in critics:  # non-zero output layers, so that every layer (and the location head) matters
        nn.init.normal_(critic.denoiser.body[-1].weight, std=0.3)
        nn.init.normal_(critic.denoiser.location_net[-1].weight, std=0.3)
    critics[0].normalizer.update_(torch.randn(32, 1) * 20 + 100)
    params = TensorDict.from_modules(*[c.denoiser for c in critics]).clone()
    for key, value in params.items(True, True):
        if key[-1] != "frequencies":  # a buffer: the sinusoidal embedding is fixed
            value.requires_grad_()
    return critics[0], params


def _leaves(params):
    return [v for v in params.values(True, True) if v.requires_grad]


@pytest.mark.parametrize("variance", ["posterior", "learned", "tweedie"])
@pytest.mark.parametrize("num_samples", [1, 3])
def test_batched_sample_matches_vmap_in_values_and_gradients(num_samples, variance):
    critic, params = _members(variance=variance)
    obs, act = torch.randn(5, 4, 3), torch.randn(5, 4, 2, requires_grad=True)
    noise = torch.randn(3, critic.noise_draws, num_samples, 5, 4, 1)
    results = []
    for reference in (False, True):
        out = ensemble_sample(critic, params, obs, act, num_samples, noise=noise, reference=reference)
        grads = torch.autograd.grad(out.square().sum(), [act, *_leaves(params)])
        results.append((out, grads))
    (fast, fast_grads), (ref, ref_grads) = results
    assert fast.shape == (3, num_samples, 5, 4, 1)
    shared = ensemble_sample(critic, params, obs, act, num_samples, coupling="shared")  # one expanded noise draw
    assert shared.shape == fast.shape and torch.isfinite(shared).all()
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-4)
    for g_fast, g_ref in zip(fast_grads, ref_grads):
        torch.testing.assert_close(g_fast, g_ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("per_member", [False, True])
@pytest.mark.parametrize("location_target, variance, clip, anchored, side", [
    (False, "posterior", None, False, "both"), (True, "posterior", None, False, "both"),
    (False, "learned", None, False, "both"), (True, "posterior", 15.0, False, "both"),
    (True, "posterior", 15.0, True, "both"), (False, "posterior", 15.0, True, "both"),
    (True, "posterior", 15.0, True, "above"), (False, "posterior", 15.0, True, "below")])
def test_batched_denoising_loss_matches_vmap(per_member, location_target, variance, clip, anchored, side):
    critic, params = _members(variance=variance)
    obs, act = torch.randn(6, 3), torch.randn(6, 2)
    target = torch.randn(3, 6, 1) * 20 + 100 if per_member else torch.randn(6, 1) * 20 + 100
    fitted = None
    if location_target:  # the location regression on a target of its own
        critic.location_regression = 0.5
        fitted = target + torch.randn_like(target) * 5
    t, noise = torch.randint(0, 4, (3, 6)), torch.randn(3, 6, 1)
    anchor = torch.randn(3, 6, 1) * 20 + 100 if anchored else None  # a clip centre per member (target_clip_centre)
    results = []
    for reference in (False, True):
        out = ensemble_denoising_loss(critic, params, obs, act, target, per_member_targets=per_member, t=t,
                                      noise=noise, reference=reference, location_target=fitted, target_clip=clip,
                                      clip_anchor=anchor, target_clip_side=side)
        results.append((out, torch.autograd.grad(out.sum(), _leaves(params))))
    if clip is not None:  # the bound binds on some elements, so the clamp's (zero) gradient is compared too
        unclipped = ensemble_denoising_loss(critic, params, obs, act, target, per_member_targets=per_member, t=t,
                                            noise=noise, location_target=fitted)
        assert not torch.allclose(unclipped, results[0][0])
    if anchored:  # the anchor, not the location, centres the clip
        located = ensemble_denoising_loss(critic, params, obs, act, target, per_member_targets=per_member, t=t,
                                          noise=noise, location_target=fitted, target_clip=clip,
                                          target_clip_side=side)
        assert not torch.allclose(located, results[0][0])
    if side != "both":  # one side alone moves fewer targets than both
        both = ensemble_denoising_loss(critic, params, obs, act, target, per_member_targets=per_member, t=t,
                                       noise=noise, location_target=fitted, target_clip=clip, clip_anchor=anchor)
        assert not torch.allclose(both, results[0][0])
    torch.testing.assert_close(results[0][0], results[1][0], rtol=1e-5, atol=1e-5)
    for g_fast, g_ref in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(g_fast, g_ref, rtol=1e-4, atol=1e-5)


def test_target_clip_without_a_location_head_is_refused():
    bare = DiffusionCritic(DenoisingMLP(3, 2, (16, 16), location_head=False), NoiseSchedule(4))
    obs, act, target = torch.randn(6, 3), torch.randn(6, 2), torch.randn(6, 1)
    for reference in (False, True):
        with pytest.raises(ValueError, match="target_clip=1.0 needs a denoiser with a location head"):
            ensemble_denoising_loss(bare, TensorDict.from_modules(bare.denoiser, bare.denoiser), obs, act, target,
                                    target_clip=1.0, reference=reference)


def test_clip_anchor_needs_a_target_clip_and_a_member_shape():
    critic, params = _members()
    obs, act, target = torch.randn(6, 3), torch.randn(6, 2), torch.randn(6, 1)
    with pytest.raises(ValueError, match="clip anchor was given without target_clip"):
        ensemble_denoising_loss(critic, params, obs, act, target, clip_anchor=torch.zeros(3, 6, 1))
    with pytest.raises(ValueError, match=r"clip_anchor has shape \(6, 1\); expected \(3, 6, 1\)"):
        ensemble_denoising_loss(critic, params, obs, act, target, target_clip=1.0, clip_anchor=torch.zeros(6, 1))


def test_ensemble_location_is_every_members_denormalised_location():
    critic, params = _members()
    obs, act = torch.randn(5, 4, 3), torch.randn(5, 4, 2)
    critic.normalizer.target_loc.sub_(7.0)  # the target statistics differ from the online ones
    for target in (False, True):
        out = ensemble_location(critic, params, obs, act, target=target)
        assert out.shape == (3, 5, 4, 1)
        for i in range(3):
            with params[i].to_module(critic.denoiser):
                expected = critic.normalizer.denormalize(critic.denoiser.location(obs, act), target=target)
            torch.testing.assert_close(out[i], expected, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="needs a denoiser with a location head"):
        bare = DiffusionCritic(DenoisingMLP(3, 2, (16, 16), location_head=False), NoiseSchedule(4))
        ensemble_location(bare, TensorDict.from_modules(bare.denoiser), obs, act)


def test_fast_mish_loss_equals_nn_mish_loss():
    """The whole VDRLLoss with our Mish kernels and with nn.Mish: same losses and gradients for one seed."""
    outputs = []
    state = None
    for activation in (None, nn.Mish):
        torch.manual_seed(0)
        kwargs = {} if activation is None else {"activation": activation}
        critic = DiffusionCritic(DenoisingMLP(3, 2, (32, 32), **kwargs), NoiseSchedule(10))
        loss = VDRLLoss(make_tanh_actor(), critic)
        if state is None:
            for p in loss.value_network_params.values(True, True):
                if p.requires_grad:
                    p.data.normal_(0, 0.2)
            state = {k: v.clone() for k, v in loss.state_dict().items()}
        loss.load_state_dict(state)
        torch.manual_seed(1)
        out = loss(make_batch(32))
        total = out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]
        grads = torch.autograd.grad(total, list(loss.parameters()))
        outputs.append((out, grads))
    for key in ("loss_qvalue", "loss_actor", "loss_alpha", "q_estimate"):
        torch.testing.assert_close(outputs[0][0][key], outputs[1][0][key], rtol=1e-5, atol=1e-5)
    for a, b in zip(outputs[0][1], outputs[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("reference", [False, True])
def test_shared_denoising_coupling_deals_every_member_the_same_noise_level_and_noise(reference):
    """coupling="shared" draws eq. 10's (t, epsilon) once for all members: identical members then score identical
    terms, equal to eq. 10 at that one draw; independent draws give identical members different terms."""
    critic, params = _members()
    same = params.detach().apply(lambda v: v[:1].expand_as(v).clone())  # three copies of the first member
    obs, act, y = torch.randn(6, 3), torch.randn(6, 2), torch.randn(6, 1) * 20 + 100
    torch.manual_seed(3)
    shared = ensemble_denoising_loss(critic, same, obs, act, y, coupling="shared", reference=reference)
    independent = ensemble_denoising_loss(critic, same, obs, act, y, reference=reference)
    assert shared.shape == independent.shape == (3, 6)
    assert torch.equal(shared[0], shared[1]) and torch.equal(shared[0], shared[2])
    assert (independent[0] - independent[1]).abs().max() > 1e-3
    torch.manual_seed(3)  # the same single draw, made by hand in the function's order (t, then epsilon)
    t, noise = torch.randint(0, critic.num_steps, (1, 6)), torch.randn(1, 6, 1)
    by_hand = ensemble_denoising_loss(critic, same, obs, act, y, t=t.expand(3, 6), noise=noise.expand(3, 6, 1),
                                      reference=reference)
    torch.testing.assert_close(shared, by_hand, rtol=1e-6, atol=1e-6)
    # M targets per transition (a leading batch dimension, targets_per_transition): shared across the members only
    repeated = ensemble_denoising_loss(critic, same, obs.expand(2, 6, 3), act.expand(2, 6, 2), y.expand(2, 6, 1),
                                       coupling="shared", reference=reference)
    assert torch.equal(repeated[0], repeated[1]) and (repeated[0, 0] - repeated[0, 1]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="denoising coupling 'paired'"):
        ensemble_denoising_loss(critic, same, obs, act, y, coupling="paired")


@pytest.mark.parametrize("reference", [False, True])
@pytest.mark.parametrize("variance", ["posterior", "learned"])
def test_antithetic_noise_scores_each_draw_at_plus_and_minus_epsilon(reference, variance):
    """antithetic=True averages eq. 10 at (t, epsilon) and at (t, -epsilon): one draw of each, the same t for both
    (the fast path scores the pair in one pass; with a variance output and a location regression too)."""
    critic, params = _members(variance=variance)
    critic.location_regression = 1.0 if variance == "learned" else 0.0
    obs, act, y = torch.randn(6, 3), torch.randn(6, 2), torch.randn(6, 1) * 20 + 100
    t, noise = torch.randint(0, critic.num_steps, (3, 6)), torch.randn(3, 6, 1)
    plus, minus = (ensemble_denoising_loss(critic, params, obs, act, y, t=t, noise=sign * noise, reference=reference)
                   for sign in (1, -1))
    assert (plus - minus).abs().max() > 1e-3  # the two halves differ, so their mean is neither
    pair = ensemble_denoising_loss(critic, params, obs, act, y, t=t, noise=noise, antithetic=True, reference=reference)
    torch.testing.assert_close(pair, 0.5 * (plus + minus), rtol=1e-6, atol=1e-6)
    torch.manual_seed(3)
    drawn = ensemble_denoising_loss(critic, params, obs, act, y, antithetic=True, reference=reference)
    torch.manual_seed(3)  # the function's own draw, by hand in its order (t, then epsilon)
    t, noise = torch.randint(0, critic.num_steps, (3, 6)), torch.randn(3, 6, 1)
    by_hand = [ensemble_denoising_loss(critic, params, obs, act, y, t=t, noise=sign * noise, reference=reference)
               for sign in (1, -1)]
    torch.testing.assert_close(drawn, 0.5 * (by_hand[0] + by_hand[1]), rtol=1e-6, atol=1e-6)


def test_antithetic_noise_keeps_eq_10s_mean_and_cuts_its_gradient_noise():
    """Over 100 draws of (t, epsilon) on fixed targets the antithetic loss has eq. 10's mean (within 4 standard errors)
    and its gradient's variance is a quarter of a plain draw's, well below the half that two independent draws
    would give: the pair cancels the part of the gradient that is odd in epsilon."""
    critic, params = _members()
    obs, act, y = torch.randn(64, 3), torch.randn(64, 2), torch.randn(64, 1) * 20 + 100
    leaves = _leaves(params)

    def draws(antithetic):
        values, grads = [], []
        for _ in range(100):
            value = ensemble_denoising_loss(critic, params, obs, act, y, antithetic=antithetic).mean()
            grads.append(torch.cat([g.flatten() for g in torch.autograd.grad(value, leaves)]))
            values.append(value.detach())
        values, grads = torch.stack(values), torch.stack(grads)
        return values.mean(), values.var() / len(values), (grads - grads.mean(0)).square().sum(1).mean()

    torch.manual_seed(0)
    plain_mean, plain_var_of_mean, plain_noise = draws(False)
    pair_mean, pair_var_of_mean, pair_noise = draws(True)
    assert (pair_mean - plain_mean).abs() < 4 * (plain_var_of_mean + pair_var_of_mean).sqrt()
    assert pair_noise < 0.35 * plain_noise


@pytest.mark.parametrize("denoising_coupling", ["shared", "independent"])
def test_vdrl_loss_passes_its_denoising_coupling_to_eq_10(denoising_coupling):
    """Two identical critics get identical eq. 10 gradients exactly when their (t, epsilon) are shared."""
    critic = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(4))
    for layer in (critic.denoiser.body[-1], critic.denoiser.location_net[-1]):
        nn.init.normal_(layer.weight, std=0.3)
    twin = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(4))
    twin.denoiser.load_state_dict(critic.denoiser.state_dict())
    loss = VDRLLoss(make_tanh_actor(3, 2), [critic, twin], denoising_coupling=denoising_coupling)
    loss(make_batch(32, 3, 2))["loss_qvalue"].backward()
    grads = [v.grad for v in loss.value_network_params.values(True, True) if v.requires_grad]
    differences = [(g[0] - g[1]).abs().max().item() for g in grads]
    if denoising_coupling == "shared":
        assert max(differences) < 1e-6
    else:
        assert max(differences) > 1e-4
    with pytest.raises(ValueError, match="denoising_coupling 'paired'"):
        VDRLLoss(make_tanh_actor(3, 2), critic, denoising_coupling="paired")


def test_actor_coupling_penalises_the_spread_in_eq_13_and_leaves_eq_11_alone():
    """Two identical critics: with shared noise eq. 13's min over them is one exact draw of either (its mean the
    critics' mean), with ``actor_coupling="independent"`` the min of two independent draws, ~0.56 sigma below it;
    eq. 11's target and eq. 10's loss are the same draws with either actor coupling."""
    torch.manual_seed(0)
    critic = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(4))
    for layer in (critic.denoiser.body[-1], critic.denoiser.location_net[-1]):
        nn.init.normal_(layer.weight, std=0.3)
    critic.normalizer.update_(torch.randn(64, 1) * 5)
    twin = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(4))
    twin.denoiser.load_state_dict(critic.denoiser.state_dict())
    actor = make_deterministic_actor(3, 2)  # a fixed action per state: the per-state law is the critics' alone
    losses = {c: VDRLLoss(actor, copy.deepcopy([critic, twin]), entropy=False, actor_coupling=c)  # own normalisers
              for c in ("shared", "independent")}
    for loss in losses.values():
        loss.make_value_estimator(gamma=0.99)
    assert losses["shared"].actor_coupling == "shared" and losses["independent"].coupling == "shared"
    batch = make_batch(16, 3, 2)
    obs = batch["observation"]
    action = actor(batch.select("observation").clone())["action"]
    draws = ensemble_sample(losses["shared"].critic, losses["shared"].value_network_params.detach(), obs, action, 4000,
                            coupling="independent")[0].squeeze(-1)  # [K, B]: critic 0's law per state
    mean, sigma = draws.mean(0), draws.std(0)
    values = {c: torch.stack([loss.actor_loss(batch)[1]["q_estimate"] for _ in range(800)]) for c, loss in losses.items()}
    shift = {c: ((v.mean(0) - mean) / sigma).mean().item() for c, v in values.items()}
    assert abs(shift["shared"]) < 0.05  # an unbiased draw of each critic
    assert -0.68 < shift["independent"] < -0.44  # E[min of two] = mean - sigma / sqrt(pi) for a Gaussian law
    outputs = {}
    for c, loss in losses.items():
        torch.manual_seed(1)
        outputs[c] = loss.value_loss(batch.clone())
    assert torch.equal(outputs["shared"][0], outputs["independent"][0])
    with pytest.raises(ValueError, match="actor_coupling 'paired'"):
        VDRLLoss(make_tanh_actor(3, 2), critic, actor_coupling="paired")


def test_pessimism_moves_eq_11s_target_only():
    """k scales eq. 11's min in the target that eq. 10 fits; eq. 13's actor value and the Q estimate keep their min."""
    torch.manual_seed(0)
    critics = [DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(4)) for _ in range(2)]
    for critic in critics:  # critics that disagree: the min has something to scale
        for layer in (critic.denoiser.body[-1], critic.denoiser.location_net[-1]):
            nn.init.normal_(layer.weight, std=0.3)
    critics[0].normalizer.update_(torch.randn(64, 1) * 5)
    actor = make_tanh_actor(3, 2)
    losses = {k: VDRLLoss(actor, copy.deepcopy(critics), pessimism=k) for k in (1.0, 4.0)}
    losses[4.0].load_state_dict(losses[1.0].state_dict())  # the same critics, targets and actor
    batch = make_batch(32, 3, 2)
    outputs = {}
    for k, loss in losses.items():
        torch.manual_seed(1)
        actor_loss = loss.actor_loss(batch.clone())[0]
        estimate = loss.q_estimate(batch["observation"], batch["action"])
        target = loss.draw_targets(batch.clone())["value_target"]
        outputs[k] = actor_loss, estimate, target
    assert torch.equal(outputs[1.0][0], outputs[4.0][0]) and torch.equal(outputs[1.0][1], outputs[4.0][1])
    assert (outputs[4.0][2] < outputs[1.0][2] - 1e-4).any() and (outputs[4.0][2] <= outputs[1.0][2] + 1e-5).all()


def test_vdrl_loss_passes_antithetic_noise_to_eq_10(monkeypatch):
    """The loss's switch reaches eq. 10's call (off by default), and a value other than a bool is refused."""
    import torchrl_vdrl.loss as loss_module

    seen = []

    def recording(*args, antithetic=False, **kwargs):
        seen.append(antithetic)
        return ensemble_denoising_loss(*args, antithetic=antithetic, **kwargs)

    monkeypatch.setattr(loss_module, "ensemble_denoising_loss", recording)
    critic = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(4))
    for antithetic in (False, True):
        VDRLLoss(make_tanh_actor(3, 2), critic, antithetic_noise=antithetic).value_loss(make_batch(8, 3, 2))
    assert seen == [False, True]
    with pytest.raises(ValueError, match="antithetic_noise must be True or False, got 'yes'"):
        VDRLLoss(make_tanh_actor(3, 2), critic, antithetic_noise="yes")
