"""The hand-written backward of the reverse chain (chain_gradient.py) against autograd, vmap and torch.func."""
import contextlib

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_vdrl import DenoisingMLP, DiffusionCritic, NoiseSchedule, VDRLLoss
from torchrl_vdrl.chain_gradient import autograd_reverse_chain, dense_chain_backward
from torchrl_vdrl.ensemble import ensemble_sample

from .conftest import make_batch, make_tanh_actor

HAND_NODE = "_ChainWithConditionGradientBackward"


def _ensemble(location_head=True, activation=nn.Mish, clip=1.0, reverse_variance="posterior", prior_std=1.0):
    """Two members with non-zero output layers; a small clip, so that the clamp is active in some elements."""
    critic = DiffusionCritic(
        DenoisingMLP(3, 2, (16, 16), activation=activation, location_head=location_head),
        NoiseSchedule(5, reverse_variance=reverse_variance), clip_denoised=clip, prior_std=prior_std,
    )
    members = [DenoisingMLP(3, 2, (16, 16), activation=activation, location_head=location_head) for _ in range(2)]
    for member in members:
        for name, value in member.named_parameters():
            nn.init.normal_(value, std=0.2)
    critic.normalizer.update_(torch.randn(64, 1) * 20 + 100)
    with torch.no_grad():  # target statistics unlike the online ones, so that target=True is told apart
        critic.normalizer.target_loc.add_(7.0)
        critic.normalizer.target_var.mul_(2.0)
    return critic, TensorDict.from_modules(*members).detach()


def _graph_names(tensor):
    names, stack, seen = set(), [tensor.grad_fn], set()
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        names.add(type(node).__name__)
        stack.extend(next_node for next_node, _ in node.next_functions)
    return names


def _sample_and_grad(critic, params, obs, act, noise, target, reference=False):
    act = act.clone().requires_grad_()
    obs = obs.clone().requires_grad_()
    out = ensemble_sample(critic, params, obs, act, noise.shape[2], noise=noise, target=target, reference=reference)
    weights = torch.linspace(-1, 2, out.numel()).view(out.shape)  # an arbitrary upstream gradient
    grads = torch.autograd.grad((out * weights).sum(), [act, obs])
    return out, grads, _graph_names(out)


@pytest.mark.parametrize("num_samples", [1, 3])
@pytest.mark.parametrize("location_head", [True, False])
@pytest.mark.parametrize("target", [False, True])
def test_hand_backward_equals_autograd_and_vmap(num_samples, location_head, target):
    critic, params = _ensemble(location_head)
    obs, act = torch.randn(6, 4, 3), torch.rand(6, 4, 2) * 2 - 1
    noise = torch.randn(2, critic.num_steps, num_samples, 6, 4, 1)
    fast, fast_grads, fast_graph = _sample_and_grad(critic, params, obs, act, noise, target)
    with autograd_reverse_chain():
        slow, slow_grads, slow_graph = _sample_and_grad(critic, params, obs, act, noise, target)
    ref, ref_grads, _ = _sample_and_grad(critic, params, obs, act, noise, target, reference=True)
    assert HAND_NODE in fast_graph and HAND_NODE not in slow_graph
    assert fast.shape == (2, num_samples, 6, 4, 1)
    torch.testing.assert_close(fast, slow, rtol=1e-6, atol=0)  # the same forward arithmetic, to float rounding
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-4)
    for g_fast, g_slow, g_ref in zip(fast_grads, slow_grads, ref_grads):
        assert g_fast.abs().sum() > 0
        torch.testing.assert_close(g_fast, g_slow, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(g_fast, g_ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("reverse_variance", ["beta", "ddim"])
def test_hand_backward_follows_the_schedules_step(reverse_variance):
    """The hand backward reads each step's coefficients from the schedule: beta's noise and DDIM's mean (its step
    coefficients differ from the posterior's) give autograd's gradients, and DDIM's chain draws x_T alone."""
    critic, params = _ensemble(reverse_variance=reverse_variance)
    obs, act = torch.randn(6, 3), torch.rand(6, 2) * 2 - 1
    full = torch.randn(2, critic.num_steps, 2, 6, 1)  # x_T and every step's noise; DDIM's chain takes x_T alone
    noise = full[:, : critic.noise_draws]
    fast, fast_grads, fast_graph = _sample_and_grad(critic, params, obs, act, noise, False)
    with autograd_reverse_chain():
        slow, slow_grads, _ = _sample_and_grad(critic, params, obs, act, noise, False)
    assert HAND_NODE in fast_graph
    torch.testing.assert_close(fast, slow, rtol=1e-6, atol=0)
    for g_fast, g_slow in zip(fast_grads, slow_grads):
        torch.testing.assert_close(g_fast, g_slow, rtol=1e-4, atol=1e-5)
    posterior, _ = _ensemble(reverse_variance="posterior")
    posterior_out = ensemble_sample(posterior, params, obs, act, 2, noise=full)
    assert (fast - posterior_out).abs().max() > 1e-3  # the step is not the posterior's
    if reverse_variance == "ddim":
        assert critic.noise_draws == 1  # the chain has no step noise to draw
        with pytest.raises(ValueError, match=r"noise has shape \(2, 5, 2, 6, 1\); expected \[2, 1, .*'ddim': 1"):
            ensemble_sample(critic, params, obs, act, 2, noise=full)  # step noise it would ignore is an error, not silent
    else:
        other_steps = torch.cat([noise[:, :1], torch.randn_like(noise[:, 1:])], 1)  # the same x_T, new step noise
        plain = ensemble_sample(critic, params, obs, act, 2, noise=noise)
        assert (ensemble_sample(critic, params, obs, act, 2, noise=other_steps) - plain).abs().max() > 1e-3


def test_hand_backward_follows_the_critics_prior():
    """With prior_std != 1 the weight of x_t in the implied x_0 is the critic's, not the schedule's sqrt(ab_t): the hand
    backward reads it from the critic and gives autograd's values and gradients, which differ from the default prior's."""
    critic, params = _ensemble(prior_std=0.3)
    obs, act = torch.randn(6, 3), torch.rand(6, 2) * 2 - 1
    noise = torch.randn(2, critic.num_steps, 2, 6, 1)
    fast, fast_grads, fast_graph = _sample_and_grad(critic, params, obs, act, noise, False)
    with autograd_reverse_chain():
        slow, slow_grads, _ = _sample_and_grad(critic, params, obs, act, noise, False)
    _, default_grads, _ = _sample_and_grad(_ensemble()[0], params, obs, act, noise, False)
    assert HAND_NODE in fast_graph
    torch.testing.assert_close(fast, slow, rtol=1e-6, atol=0)
    for g_fast, g_slow, g_default in zip(fast_grads, slow_grads, default_grads):
        torch.testing.assert_close(g_fast, g_slow, rtol=1e-4, atol=1e-5)
        assert (g_fast - g_default).abs().max() > 1e-3


def test_clipping_is_active_and_its_gradient_follows_the_clamp():
    """The clip of the test ensemble changes samples and gradients (so the tests above cover it), and the hand
    backward matches autograd without the clip too."""
    critic, params = _ensemble()
    obs, act = torch.randn(32, 3), torch.rand(32, 2) * 2 - 1
    noise = torch.randn(2, critic.num_steps, 1, 32, 1)
    clipped, clipped_grads, _ = _sample_and_grad(critic, params, obs, act, noise, False)
    critic.clip_denoised = None
    free, free_grads, _ = _sample_and_grad(critic, params, obs, act, noise, False)
    with autograd_reverse_chain():
        _, reference_grads, _ = _sample_and_grad(critic, params, obs, act, noise, False)
    assert (clipped - free).abs().max() > 1e-2
    assert (clipped_grads[0] - free_grads[0]).abs().max() > 1e-2
    torch.testing.assert_close(free_grads[0], reference_grads[0], rtol=1e-4, atol=1e-5)


def test_hand_backward_equals_torch_func_grad():
    critic, params = _ensemble()
    obs, act = torch.randn(5, 3), torch.rand(5, 2) * 2 - 1
    noise = torch.randn(2, critic.num_steps, 2, 5, 1)

    def total(action, reference):
        return ensemble_sample(critic, params, obs, action, 2, noise=noise, reference=reference).mean(1).min(0).values.sum()

    expected = torch.func.grad(total)(act, True)
    action = act.clone().requires_grad_()
    (got,) = torch.autograd.grad(total(action, False), action)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)


def test_falls_back_where_it_does_not_apply():
    """Weights that need a gradient, another activation, or no gradient asked for: the autograd path, same values."""
    obs, act = torch.randn(4, 3), (torch.rand(4, 2) * 2 - 1).requires_grad_()
    critic, params = _ensemble()
    noise = torch.randn(2, critic.num_steps, 1, 4, 1)
    trainable = params.clone()
    for key, value in trainable.items(True, True):
        if key[-1] != "frequencies":
            value.requires_grad_()
    out = ensemble_sample(critic, trainable, obs, act, noise=noise)
    assert HAND_NODE not in _graph_names(out)
    assert torch.autograd.grad(out.sum(), trainable["body", "1", "weight"])[0].abs().sum() > 0
    relu_critic, relu_params = _ensemble(activation=nn.ReLU)
    assert HAND_NODE not in _graph_names(ensemble_sample(relu_critic, relu_params, obs, act, noise=noise))
    with torch.no_grad():
        torch.testing.assert_close(ensemble_sample(critic, params, obs, act, noise=noise), out.detach())


def test_actor_loss_gradient_is_the_same_on_both_paths():
    """Through VDRLLoss as a user calls it: eq. 13's gradient on the actor equals the autograd path's."""
    torch.manual_seed(0)
    critic = DiffusionCritic(DenoisingMLP(3, 2, (32, 32)), NoiseSchedule(10))
    loss = VDRLLoss(make_tanh_actor(), critic)
    for value in loss.value_network_params.values(True, True):
        if value.requires_grad:
            value.data.normal_(0, 0.2)
    batch = make_batch(32)
    grads = []
    for hand in (True, False):
        torch.manual_seed(1)
        if hand:
            out = loss.actor_loss(batch)[0]
        else:
            with autograd_reverse_chain():
                out = loss.actor_loss(batch)[0]
        leaves = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
        grads.append((out, torch.autograd.grad(out, leaves)))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-6, atol=1e-6)
    for g_hand, g_autograd in zip(grads[0][1], grads[1][1]):
        assert g_hand.abs().sum() > 0
        torch.testing.assert_close(g_hand, g_autograd, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("dense", [False, True])
def test_backward_with_zero_gradient_rows_equals_autograd(dense):
    """Eq. 13's min passes the gradient to one member per row: the CPU backward walks only the rows with a gradient,
    the dense walk (the GPU's) all of them; both equal autograd when whole rows, and a whole member, get none."""
    critic, params = _ensemble()
    obs, act = torch.randn(7, 3), torch.rand(7, 2) * 2 - 1
    noise = torch.randn(2, critic.num_steps, 3, 7, 1)
    weights = torch.randn(2, 3, 7, 1)
    weights[0, :, :4] = 0  # member 0: batch rows 0-3 get no gradient from any sample
    weights[0, 1, 5] = 0  # and one (sample, batch) row alone
    weights[1, :, 4:] = 0  # member 1: rows 4-6 none

    def grads(upstream):
        action = act.clone().requires_grad_()
        out = ensemble_sample(critic, params, obs, action, 3, noise=noise)
        with dense_chain_backward() if dense else contextlib.nullcontext():
            return _graph_names(out), torch.autograd.grad((out * upstream).sum(), action)[0]

    for upstream in (weights, weights * torch.tensor([1.0, 0.0]).view(2, 1, 1, 1)):  # the second: member 1 none
        graph, fast = grads(upstream)
        with autograd_reverse_chain():
            _, expected = grads(upstream)
        reached = upstream.ne(0).any(0).any(0).squeeze(-1)  # batch rows with a gradient from some member
        assert HAND_NODE in graph and reached.any()
        assert (fast[reached].abs().sum(-1) > 0).all() and (fast[~reached] == 0).all()
        torch.testing.assert_close(fast, expected, rtol=1e-4, atol=1e-6)
