"""N value-diffusion critics evaluated as one batched call (double value diffusion, sec. 3.2).

The members share one module structure (the first critic's denoiser, schedule and normaliser); their
denoiser weights are stacked along a leading dimension of size N. Schedule and normaliser are not
stacked: all members, online and target, diffuse in the same normalised space.

Two paths compute the same thing:

- the fast path, for :class:`DenoisingMLP`: every layer of the N members is one ``torch.baddbmm``
  over the stacked weights, and the chain's per-step work runs once for all members;
- the reference path, for any denoiser: ``torch.vmap`` over the stacked weights swapped in with
  ``TensorDict.to_module``. It is 1.5-2x slower on CPU (functorch's per-op cost, and custom autograd
  functions such as our Mish run through a generated batching rule).

All noise is drawn outside the batched call, one tensor for all members, so that both paths consume
the same random numbers: ``tests/test_ensemble.py`` checks they agree in values and gradients.

Coupling (``coupling="shared"``): every member runs its reverse chain on the *same* noise (x_T and the
noise of every step). Each member's sample is still an exact draw of its own distribution; only their
joint law changes. Where two members have learned the same distribution they return the same value, so
a minimum over members (eq. 11) measures how much they *disagree*, as TD3's clipped double Q does, and
not the spread of the return: the minimum of two independent draws of one distribution is below its
mean by about 0.56 standard deviations (two Gaussians), a pessimism the bootstrap compounds by
1 / (1 - gamma). ``"independent"`` draws each member's noise separately.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from ._checks import check_count
from .activations import activation_with_tangent
from .chain_gradient import chain_by_hand
from .critic import DiffusionCritic
from .denoiser import DenoisingMLP, has_location_head
from .schedule import NoiseSchedule

COUPLINGS = ("shared", "independent")


class _StackedDenoisingMLP:
    """N :class:`DenoisingMLP` members from stacked weights, with a flat batch ``[B]``.

    Every tensor comes from ``params``; ``module`` gives only the structure (layer order, parameter-free
    activations), so a loss moved with ``.to(device)`` or ``.double()`` never meets the module's own,
    unmoved, initial tensors.

    Shapes: ``condition`` ``[N, 1, B, W]``; ``time_features`` ``[T, N, 1, 1, W]`` (``time_table``
    ``[N, T, W]``); ``denoise`` takes x ``[N, K, B, 1]`` and returns ``[N, K, B, outputs]`` (2 with a learned variance).
    """

    def __init__(self, module: DenoisingMLP, params: TensorDictBase) -> None:
        self.module = module
        self.params = params

    def _linear(self, prefix: tuple[str, ...], x: torch.Tensor, bias: bool = True) -> torch.Tensor:
        """x ``[N, M, in]`` -> ``[N, M, out]`` through the stacked Linear at ``prefix``."""
        weight = self.params.get((*prefix, "weight")).transpose(-1, -2)
        if not bias:
            return torch.bmm(x, weight)
        return torch.baddbmm(self.params.get((*prefix, "bias")).unsqueeze(-2), x, weight)

    def condition(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        self.module.check_inputs(observation, action)
        inputs = torch.cat([observation, action], dim=-1)
        n = self.params.batch_size[0]
        weight = self.params.get(("condition_layer", "weight")).transpose(-1, -2)
        bias = self.params.get(("input_layer", "bias")).unsqueeze(-2)
        return torch.baddbmm(bias, inputs.expand(n, *inputs.shape), weight).unsqueeze(1)

    def location(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """``[N, 1, B, 1]``: every member's m(s, a), or ``None`` without a location head."""
        if self.module.location_net is None:
            return None
        n = self.params.batch_size[0]
        h = torch.cat([observation, action], dim=-1).expand(n, *observation.shape[:-1], -1)
        for index, layer in enumerate(self.module.location_net):
            h = self._linear(("location_net", str(index)), h) if isinstance(layer, torch.nn.Linear) else layer(h)
        return h.unsqueeze(1)

    def time_table(self, steps: torch.Tensor) -> torch.Tensor:
        """``[N, len(steps), W]``: the time features of every member at every step."""
        embedding = self.module.time_embedding
        frequencies = self.params.get(("time_embedding", "0", "frequencies")).unsqueeze(-2)  # [N, 1, dim / 2]
        h = embedding[0].embed(steps, frequencies)
        h = self._linear(("time_embedding", "1"), h)
        h = embedding[2](h)
        h = self._linear(("time_embedding", "3"), h)
        return self._linear(("time_layer",), h, bias=False)

    def denoise(self, x_t: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        n, k, b, _ = x_t.shape
        weight = self.params.get(("input_layer", "weight")).view(n, 1, 1, -1)
        h = torch.addcmul(features, x_t, weight).reshape(n, k * b, -1)
        for index, layer in enumerate(self.module.body):
            if isinstance(layer, torch.nn.Linear):
                h = self._linear(("body", str(index)), h)
            else:
                h = layer(h)
        return h.view(n, k, b, -1)

    def denoise_with_slope(self, x_t: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``denoise`` and its derivative in ``x_t``, as :meth:`DenoisingMLP.denoise_with_slope`."""
        n, k, b, _ = x_t.shape
        weight = self.params.get(("input_layer", "weight")).view(n, 1, 1, -1)
        h = torch.addcmul(features, x_t, weight).reshape(n, k * b, -1)
        tangent = weight.view(n, 1, -1).expand_as(h)
        for index, layer in enumerate(self.module.body):
            if isinstance(layer, torch.nn.Linear):
                h = self._linear(("body", str(index)), h)
                tangent = torch.bmm(tangent, self.params.get(("body", str(index), "weight")).transpose(-1, -2))
            else:
                h, tangent = activation_with_tangent(layer, h, tangent)
        return h.view(n, k, b, -1), tangent.view(n, k, b, -1)


def check_coupling(coupling: str, name: str = "sample coupling") -> None:
    """A ``ValueError`` naming ``name``, the bad value and the allowed ones, unless ``coupling`` is one of COUPLINGS."""
    if coupling not in COUPLINGS:
        raise ValueError(f"Unknown {name} {coupling!r}; allowed couplings are {COUPLINGS}.")


def _flat(observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return observation.reshape(-1, observation.shape[-1]), action.reshape(-1, action.shape[-1])


def ensemble_sample(
    critic: DiffusionCritic,
    params: TensorDictBase,
    observation: torch.Tensor,
    action: torch.Tensor,
    num_samples: int = 1,
    *,
    noise: torch.Tensor | None = None,
    target: bool = False,
    reference: bool = False,
    coupling: str = "independent",
    randomness: str = "error",
    schedule: NoiseSchedule | None = None,
) -> torch.Tensor:
    """Return samples of every member, shape ``[N, num_samples, *batch, 1]``.

    ``params`` holds the N members' denoiser weights, stacked along dim 0; ``noise``
    (``[N, critic.noise_draws, num_samples, *batch, 1]``) is drawn when ``None``, one draw shared by all members with
    ``coupling="shared"`` (see the module doc). ``target=True``: the params are target copies,
    de-normalised with the target statistics. ``reference=True`` takes the vmap path, whose ``torch.vmap``
    runs with ``randomness`` (the loss's ``vmap_randomness``): the chain's noise is drawn outside, so only a
    denoiser with random layers (dropout) needs ``"different"``. ``schedule``: other reverse steps for the critic's
    betas (:meth:`DiffusionCritic.sample`), the critic's own by default.
    """
    check_count("num_samples", num_samples)
    check_coupling(coupling)
    schedule = critic.chain_schedule(schedule)
    n = params.batch_size[0]
    batch = observation.shape[:-1]
    if noise is None:
        members = 1 if coupling == "shared" else n
        noise = torch.randn(members, schedule.noise_draws, num_samples, *batch, 1, device=observation.device, dtype=observation.dtype)
        noise = noise.expand(n, *noise.shape[1:])
    elif noise.shape[:2] != (n, schedule.noise_draws):
        raise ValueError(f"noise has shape {tuple(noise.shape)}; expected [{n}, {schedule.noise_draws}, num_samples, *batch, 1] "
                         f"(noise draws per chain with reverse_variance={schedule.reverse_variance!r}: {schedule.noise_draws}).")
    if reference or not isinstance(critic.denoiser, DenoisingMLP):

        def member(member_params: TensorDictBase, member_noise: torch.Tensor) -> torch.Tensor:
            with member_params.to_module(critic.denoiser, preserve_module_state=False):
                return critic.sample(observation, action, num_samples, noise=member_noise, target=target, schedule=schedule)

        return torch.vmap(member, randomness=randomness)(params, noise)
    stacked = _StackedDenoisingMLP(critic.denoiser, params)
    flat_observation, flat_action = _flat(observation, action)
    steps = torch.arange(critic.num_steps, device=observation.device)
    time_features = stacked.time_table(steps).transpose(0, 1).unsqueeze(2).unsqueeze(2)  # [T, N, 1, 1, W]
    flat_noise = noise.reshape(n, schedule.noise_draws, num_samples, -1, 1).transpose(0, 1)  # [noise_draws, N, K, B, 1]
    condition = stacked.condition(flat_observation, flat_action)
    location = stacked.location(flat_observation, flat_action)
    chain = chain_by_hand(
        critic.denoiser.body, params, condition, time_features, flat_noise, schedule,
        critic.clip_denoised, critic.x0_weights,
    )
    if chain is None:
        samples = critic.reverse_chain(stacked, condition, time_features, flat_noise, target=target, location=location,
                                       schedule=schedule)
    else:  # eq. 13's pass: the chain's backward by hand (chain_gradient.py), the rest through autograd
        samples = critic.to_returns(chain, location, target=target)
    return samples.view(n, num_samples, *batch, 1)


def ensemble_location(
    critic: DiffusionCritic,
    params: TensorDictBase,
    observation: torch.Tensor,
    action: torch.Tensor,
    *,
    target: bool = False,
    randomness: str = "error",
) -> torch.Tensor:
    """Every member's location m(s, a) in raw returns, shape ``[N, *batch, 1]`` (``target=True``: de-normalised
    with the target statistics). No chain runs: it is the mean a member's samples centre on. ``ValueError`` for a
    denoiser without a location head."""
    if not has_location_head(critic.denoiser):
        raise ValueError("ensemble_location needs a denoiser with a location head (DenoisingMLP(location_head=True)).")
    n = params.batch_size[0]
    batch = observation.shape[:-1]
    if isinstance(critic.denoiser, DenoisingMLP):
        location = _StackedDenoisingMLP(critic.denoiser, params).location(*_flat(observation, action))
    else:

        def member(member_params: TensorDictBase) -> torch.Tensor:
            with member_params.to_module(critic.denoiser, preserve_module_state=False):
                return critic.denoiser.location(observation, action)

        location = torch.vmap(member, randomness=randomness)(params)
    return critic.normalizer.denormalize(location, target=target).reshape(n, *batch, 1)


def ensemble_denoising_loss(
    critic: DiffusionCritic,
    params: TensorDictBase,
    observation: torch.Tensor,
    action: torch.Tensor,
    target_return: torch.Tensor,
    *,
    per_member_targets: bool = False,
    location_target: torch.Tensor | None = None,
    target_clip: float | None = None,
    clip_anchor: torch.Tensor | None = None,
    target_clip_side: str = "both",
    t: torch.Tensor | None = None,
    noise: torch.Tensor | None = None,
    coupling: str = "independent",
    antithetic: bool = False,
    reference: bool = False,
    randomness: str = "error",
) -> torch.Tensor:
    """Eq. 10 for every member, shape ``[N, *batch]``.

    ``target_return`` is ``[*batch, 1]`` (one target for all members) or, with
    ``per_member_targets=True``, ``[N, *batch, 1]``; ``location_target``, shaped alike, is what the location
    regression fits instead of ``target_return`` (``None``: ``target_return``); ``target_clip`` bounds both around each
    member's own location, or around ``clip_anchor`` (raw returns, ``[N, *batch, 1]``: one per member) when it is given
    (:meth:`DiffusionCritic.centre`), on ``target_clip_side``. ``t`` (``[N, *batch]``) and ``noise``
    (``[N, *batch, 1]``) are drawn when ``None``: one draw per member, or with ``coupling="shared"`` one draw for all
    (common random numbers: the members' stochastic gradients then differ by their weights alone, not by which
    noise level and noise each was dealt). ``antithetic=True`` scores every (t, epsilon) twice, with epsilon and with
    -epsilon, and averages the two terms: the same expectation as eq. 10 (-epsilon is as standard normal as epsilon),
    with the part of each pair's gradient that is odd in epsilon cancelled (all of it, for a noise prediction linear
    in x_t such as its N(0, 1) prior; ``tests/test_ensemble.py`` measures the variance). The normaliser is
    left untouched: update it once, outside, with :meth:`ReturnNormalizer.update_`. ``randomness``: as for
    :func:`ensemble_sample`.
    """
    check_coupling(coupling, "denoising coupling")
    n = params.batch_size[0]
    batch = observation.shape[:-1]
    members = 1 if coupling == "shared" else n
    if t is None:
        t = torch.randint(0, critic.num_steps, (members, *batch), device=observation.device).expand(n, *batch)
    if noise is None:
        noise = torch.randn(members, *batch, 1, device=observation.device, dtype=observation.dtype).expand(n, *batch, 1)
    fast = not reference and isinstance(critic.denoiser, DenoisingMLP)
    if antithetic and not fast:  # the reference path scores the pair as two calls
        def scored(pair_noise: torch.Tensor) -> torch.Tensor:
            return ensemble_denoising_loss(
                critic, params, observation, action, target_return, per_member_targets=per_member_targets,
                location_target=location_target, target_clip=target_clip, clip_anchor=clip_anchor,
                target_clip_side=target_clip_side, t=t, noise=pair_noise, coupling=coupling, reference=reference,
                randomness=randomness,
            )

        return 0.5 * (scored(noise) + scored(-noise))
    if not per_member_targets:
        target_return = target_return.expand(n, *target_return.shape)
        if location_target is not None:
            location_target = location_target.expand(n, *location_target.shape)
    if not fast:

        def member(member_params, member_target, member_location_target, member_anchor, member_t, member_noise):
            with member_params.to_module(critic.denoiser, preserve_module_state=False):
                return critic.denoising_loss(
                    observation, action, member_target, update_normalizer=False, t=member_t, noise=member_noise,
                    location_target=member_location_target, target_clip=target_clip, clip_anchor=member_anchor,
                    target_clip_side=target_clip_side,
                )

        in_dims = (0, 0, None if location_target is None else 0, None if clip_anchor is None else 0, 0, 0)
        return torch.vmap(member, in_dims=in_dims, randomness=randomness)(
            params, target_return, location_target, clip_anchor, t, noise
        )
    for name, value in (("target_return", target_return), ("location_target", location_target),
                        ("clip_anchor", clip_anchor)):
        if value is not None and value.shape != (n, *batch, 1):
            raise ValueError(f"{name} has shape {tuple(value.shape)}; expected {(n, *batch, 1)}.")
    stacked = _StackedDenoisingMLP(critic.denoiser, params)
    flat_observation, flat_action = _flat(observation, action)
    y = critic.normalizer.normalize(target_return.detach()).reshape(n, 1, -1, 1)
    location_y = None
    if location_target is not None:
        location_y = critic.normalizer.normalize(location_target.detach()).reshape(n, 1, -1, 1)
    anchor = None
    if clip_anchor is not None:
        anchor = critic.normalizer.normalize(clip_anchor.detach()).reshape(n, 1, -1, 1)
    # u = y - m(s, a), see critic.py; the location regression fits location_y (y when None)
    error, chain_u = critic.centre(y, stacked.location(flat_observation, flat_action), location_y, target_clip, anchor,
                                   target_clip_side)
    flat_t = t.reshape(n, 1, -1, 1)
    flat_noise = noise.reshape(n, 1, -1, 1)
    if antithetic:  # the pair side by side along the sample dim: one pass of m(s, a), the condition and t's features
        flat_noise = torch.cat([flat_noise, -flat_noise], 1)
    x_t = critic.schedule.q_sample(chain_u, flat_t, flat_noise)
    steps = torch.arange(critic.num_steps, device=observation.device)
    table = stacked.time_table(steps)  # [N, T, W]
    time_features = torch.gather(table, 1, t.reshape(n, -1, 1).expand(-1, -1, table.shape[-1]))
    features = stacked.condition(flat_observation, flat_action) + time_features.unsqueeze(1)
    loss = critic.denoising_terms(x_t, flat_t, stacked.denoise(x_t, features), flat_noise, chain_u, error)
    return loss.mean(1).view(n, *batch)  # (the pair's average with antithetic noise)
