"""Everything the recipe builds, from a config: env, networks, loss, data pipeline, optimisers.

The functions read attribute-style configs (Hydra's ``DictConfig`` or any namespace) and import no
Hydra themselves. The config layout is documented in ``conf/config.yaml`` and the README.
"""
from __future__ import annotations

import functools
import os
from typing import Any

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    GymEnv,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.modules import (
    MLP,
    AdditiveGaussianModule,
    ProbabilisticActor,
    TanhModule,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import (
    LossModule,
    SACLoss,
    SoftUpdate,
    TD3Loss,
    TQCLoss,
    ValueEstimators,
)

from .activations import Mish
from .checkpoint import checkpoint_path, load_checkpoint
from .critic import DiffusionCritic
from .denoiser import DenoisingMLP
from .loss import VDRLLoss
from .normalization import ReturnNormalizer
from .schedule import NoiseSchedule

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "gelu": nn.GELU,
    "mish": Mish,  # nn.Mish, through fused kernels (activations.py)
    "relu": nn.ReLU,
    "silu": nn.SiLU,
    "tanh": nn.Tanh,
}


def activation_class(name: str) -> type[nn.Module]:
    try:
        return ACTIVATIONS[name.lower()]
    except KeyError:
        raise ValueError(f"Unknown activation {name!r}; allowed: {sorted(ACTIVATIONS)}.") from None


def resolve_device(name: str) -> torch.device:
    """``"auto"`` is CUDA when present, else CPU; ``"cuda"`` without CUDA is an error, not a silent CPU run."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} was asked for, but this machine has no CUDA device; use device=cpu or auto.")
    return device


def make_env(cfg: Any, seed: int, device: torch.device | str = "cpu") -> TransformedEnv:
    """A gymnasium task through TorchRL's ``GymEnv`` with the usual transforms.

    ``RewardSum`` gives the episode return, ``StepCounter`` the step index (used by the value-bias
    metric), ``InitTracker`` marks episode starts, ``DoubleToFloat`` casts MuJoCo's float64 observations.
    """
    env = GymEnv(cfg.env.name, device=device)
    env = TransformedEnv(env, Compose(InitTracker(), StepCounter(), DoubleToFloat(), RewardSum()))
    env.set_seed(seed)
    return env


def _dims(env: EnvBase) -> tuple[int, int]:
    return env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]


def make_actor(cfg: Any, env: EnvBase, device: torch.device) -> ProbabilisticActor | TensorDictSequential:
    """The paper's policy: a tanh-Gaussian whose mean and scale come from a 2x256 GeLU MLP.

    ``algo=td3`` gets the deterministic policy TD3 needs: the same MLP, its output squashed by tanh into the
    action bounds (exploration noise is added by :func:`make_exploration_policy`, for collection only).
    """
    obs_dim, act_dim = _dims(env)
    if cfg.algo.name == "td3":
        mlp = MLP(
            in_features=obs_dim,
            out_features=act_dim,
            num_cells=list(cfg.network.actor_cells),
            activation_class=activation_class(cfg.network.actor_activation),
            device=device,
        )
        spec = env.full_action_spec_unbatched.to(device)
        return TensorDictSequential(
            TensorDictModule(mlp, in_keys=["observation"], out_keys=["action_preactivation"]),
            TanhModule(in_keys=["action_preactivation"], out_keys=["action"], spec=spec),
        )
    net = nn.Sequential(
        MLP(
            in_features=obs_dim,
            out_features=2 * act_dim,
            num_cells=list(cfg.network.actor_cells),
            activation_class=activation_class(cfg.network.actor_activation),
            device=device,
        ),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    )
    spec = env.full_action_spec_unbatched.to(device)
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec["action"].space.low, "high": spec["action"].space.high},
        return_log_prob=True,
    )


def make_exploration_policy(cfg: Any, actor: TensorDictModule, env: EnvBase) -> TensorDictModule:
    """The policy the collector runs. Stochastic actors explore by sampling; TD3's deterministic actor gets
    Gaussian noise of std ``algo.exploration_sigma`` (TD3's 0.1), projected back into the action bounds."""
    if cfg.algo.name != "td3":
        return actor
    sigma = float(cfg.algo.exploration_sigma)
    noise = AdditiveGaussianModule(
        env.full_action_spec_unbatched["action"].to(next(actor.parameters()).device),
        sigma_init=sigma, sigma_end=sigma, annealing_num_steps=1,
    )
    return TensorDictSequential(actor, noise)


def make_critic(cfg: Any, env: EnvBase, device: torch.device) -> DiffusionCritic | ValueOperator:
    """``algo=vdrl``: the diffusion critic. ``sac`` and ``td3``: TorchRL's Q(s, a) MLP with the same cells;
    ``tqc``: the same MLP with ``algo.num_quantiles`` outputs (return quantiles)."""
    obs_dim, act_dim = _dims(env)
    if cfg.algo.name in ("sac", "td3", "tqc"):
        return ValueOperator(
            MLP(
                in_features=obs_dim + act_dim,
                out_features=cfg.algo.num_quantiles if cfg.algo.name == "tqc" else 1,
                num_cells=list(cfg.network.critic_cells),
                activation_class=activation_class(cfg.network.critic_activation),
                device=device,
            ),
            in_keys=["observation", "action"],
        )
    diffusion = cfg.diffusion
    schedule = NoiseSchedule(diffusion.steps, diffusion.schedule, diffusion.get("reverse_variance", "posterior"),
                             max_beta=diffusion.get("max_beta", 0.999))  # absent from runs saved before the key existed
    critic = DiffusionCritic(
        DenoisingMLP(
            obs_dim,
            act_dim,
            num_cells=tuple(cfg.network.critic_cells),
            activation=activation_class(cfg.network.critic_activation),
            time_embed_dim=diffusion.time_embed_dim,
            location_head=diffusion.location_head,
            location_init=diffusion.location_init,
            learned_variance=schedule.learned_variance,
        ),
        schedule,
        normalizer=ReturnNormalizer(momentum=diffusion.normalizer_momentum, enabled=diffusion.normalize_returns),
        clip_denoised=diffusion.clip_denoised,
        location_regression=diffusion.location_regression,
        detach_location=diffusion.detach_location,
        noise_loss=diffusion.get("noise_loss", "l2"),  # absent from runs saved before the key existed
        location_loss=diffusion.get("location_loss", "l2"),
        prior_std=diffusion.get("prior_std", 1.0),
    )
    return critic.to(device)


def make_loss(cfg: Any, actor: ProbabilisticActor, critic: nn.Module) -> tuple[LossModule, SoftUpdate]:
    """The loss and its target updater (a TorchRL ``SoftUpdate`` at rate ``optim.tau``)."""
    algo = cfg.algo
    if algo.name in ("sac", "td3", "tqc"):
        if algo.name == "sac":
            loss = SACLoss(actor, critic, num_qvalue_nets=algo.num_value_nets, alpha_init=algo.alpha_init,
                           loss_function=algo.get("loss_function", "smooth_l1"),  # absent from runs saved before the key
                           action_spec=actor.spec["action"])
        elif algo.name == "tqc":
            loss = TQCLoss(actor, critic, num_qvalue_nets=algo.num_value_nets, alpha_init=algo.alpha_init,
                           top_quantiles_to_drop_per_net=algo.top_quantiles_to_drop_per_net,
                           action_spec=actor.spec["action"])
        else:
            loss = TD3Loss(actor, critic, num_qvalue_nets=algo.num_value_nets, policy_noise=algo.policy_noise,
                           noise_clip=algo.noise_clip, action_spec=actor[-1].spec["action"])
        loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.optim.gamma)
        return loss, SoftUpdate(loss, tau=cfg.optim.tau)
    loss = VDRLLoss(
        actor,
        critic,
        num_value_nets=algo.num_value_nets,
        selection=algo.selection,
        pessimism=algo.get("pessimism", 1.0),  # absent from runs saved before the key existed
        coupling=algo.coupling,
        actor_coupling=algo.get("actor_coupling"),  # absent from runs saved before the key existed
        denoising_coupling=algo.get("denoising_coupling", "independent"),  # absent from runs saved before the key
        antithetic_noise=algo.get("antithetic_noise", False),  # absent from runs saved before the key existed
        num_samples=algo.num_samples,
        target_samples=algo.get("target_samples", 1),  # absent from runs saved before the key existed
        targets_per_transition=algo.get("targets_per_transition", 1),
        target_policy=algo.get("target_policy", "target"),
        actor_critics=algo.get("actor_critics", "online"),
        actor_value=algo.get("actor_value", "samples"),  # absent from runs saved before the key existed
        target_clip=algo.get("target_clip"),
        target_clip_centre=algo.get("target_clip_centre", "location"),  # absent from runs saved before the key existed
        target_clip_side=algo.get("target_clip_side", "both"),  # absent from runs saved before the key existed
        location_target=cfg.diffusion.get("location_target", "sampled"),  # absent from runs saved before the key
        entropy=algo.entropy,
        alpha_init=algo.alpha_init,
        gamma=cfg.optim.gamma,
        check_finite=False,  # the recipe checks its metrics once per batch instead of syncing per update
    )
    return loss, loss.make_target_updater(tau=cfg.optim.tau)


def make_optimizers(cfg: Any, loss: LossModule) -> dict[str, torch.optim.Optimizer]:
    optim = cfg.optim
    # A CUDA graph replays Adam.step() too, which torch allows only for a capturable optimiser.
    adam = functools.partial(torch.optim.Adam, capturable=bool(cfg.cudagraphs))
    critic_params = loss.value_network_params if isinstance(loss, VDRLLoss) else loss.qvalue_network_params
    optimizers = {
        "actor": adam(loss.actor_network_params.values(True, True), lr=optim.actor_lr),
        "critic": adam([p for p in critic_params.values(True, True) if p.requires_grad], lr=optim.critic_lr),
    }
    if isinstance(loss, SACLoss) or (isinstance(loss, VDRLLoss) and loss.entropy):  # TQCLoss is a SACLoss
        optimizers["alpha"] = adam([loss.log_alpha], lr=optim.alpha_lr)
    return optimizers


def make_q_estimate(cfg: Any, loss: LossModule):
    """Q_est(s, a) for the value-bias metric, from each algorithm's own critics, as each one's policy sees it:
    VDRL, the min over the ensemble of the mean of ``eval.q_samples`` return samples; SAC and TD3, the min over
    the Q networks (their Bellman target's rule); TQC, the mean of every critic's quantiles (what its actor
    maximises; the truncation of the top quantiles applies to its targets only)."""
    if isinstance(loss, VDRLLoss):
        return lambda observation, action: loss.q_estimate(observation, action, cfg.eval.q_samples)

    @torch.no_grad()
    def q_networks(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        values = q_network_values(loss, observation, action)
        if isinstance(loss, TQCLoss):
            return values.mean((0, -1))
        return values.min(0).values.squeeze(-1)

    return q_networks


def q_network_values(
    loss: LossModule, observation: torch.Tensor, action: torch.Tensor, params: Any = None
) -> torch.Tensor:
    """``[nets, *batch, outputs]``: every Q network of a TorchRL SAC / TD3 / TQC loss at (s, a), with ``params``
    (stacked, the loss's online ones by default); differentiable in the inputs and the weights."""
    net = loss.qvalue_network
    params = loss.qvalue_network_params if params is None else params

    def member(member_params):
        with member_params.to_module(net, preserve_module_state=False):
            return net.module(torch.cat([observation, action], -1))

    return torch.vmap(member)(params)


def make_replay_buffer(cfg: Any, device: torch.device, scratch_dir: str | None = None) -> TensorDictReplayBuffer:
    """A uniform buffer on the training device; ``replay_buffer.on_disk`` memory-maps it under the run dir.

    A memory-mapped storage lives on the CPU (TorchRL's ``LazyMemmapStorage`` refuses other devices): its
    sampled batches are moved to ``device`` by a transform, as TorchRL's sota recipes do."""
    rb = cfg.replay_buffer
    device = torch.device(device)
    if rb.on_disk:
        # existsok: a resumed run maps the same files again before loading the checkpoint into them
        storage = LazyMemmapStorage(rb.capacity, scratch_dir=scratch_dir, device="cpu", existsok=True)
    else:
        storage = LazyTensorStorage(rb.capacity, device=device)
    buffer = TensorDictReplayBuffer(storage=storage, batch_size=rb.batch_size)
    if rb.on_disk and device.type != "cpu":
        buffer.append_transform(lambda batch: batch.to(device, non_blocking=True))
    return buffer


def make_collector(cfg: Any, policy: TensorDictModule, total_frames: int, init_random_frames: int, seed: int, device: torch.device) -> Collector:
    return Collector(
        lambda: make_env(cfg, seed),
        policy,
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=total_frames,
        init_random_frames=init_random_frames,
        device=device,
        storing_device=device,
    )


def load_trained(cfg: Any, run_dir: str | os.PathLike, step: int) -> tuple[LossModule, TensorDictModule, TensorDictReplayBuffer]:
    """A run's loss with the weights of its checkpoint at frame ``step``, its actor and its replay buffer, on CPU:
    what the diagnostics in ``benchmarks/`` read a trained run from (``cfg`` is the run's saved config)."""
    cpu = torch.device("cpu")
    env = make_env(cfg, 0)
    try:
        actor = make_actor(cfg, env, cpu)
        loss, _ = make_loss(cfg, actor, make_critic(cfg, env, cpu))
    finally:
        env.close()
    buffer = make_replay_buffer(cfg, cpu)
    loss.load_state_dict(load_checkpoint(checkpoint_path(run_dir, step), buffer)["loss"])
    return loss, actor, buffer
