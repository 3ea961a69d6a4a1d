"""How well a training run's own critic knows its own policy's Q, checked against Monte-Carlo returns (InvertedPendulum).

    python benchmarks/critic_quality.py outputs/InvertedPendulum/vdrl/seed0_<time> 2000 6000
    python benchmarks/critic_quality.py <run dir> 6000 --local 0.5 --actions 5 --rollouts 8
    python benchmarks/critic_quality.py <run dir> 8000 --near-termination 3

For each checkpoint: states from its replay buffer (the last 1 000 transitions: the latest policy's; with
``--near-termination K``, the latest transitions at most K steps before an episode terminated, where the action
decides whether the pole falls), a grid of actions at each (``--local d``: the policy's mean action +- d, else the
whole action range), and the *soft* Q of the checkpoint's own stochastic policy at every (state, action) from
Monte-Carlo rollouts (the state is set through ``qpos, qvel = observation``, which holds for InvertedPendulum;
rollouts share their random numbers across a state's actions, so differences between actions are sharp). The critic is asked through the recipe's own Q estimate (VDRL:
min over critics of the mean of ``eval.q_samples`` samples; SAC, TD3: the min of the twins), and compared:

- ``bias``: mean of Q_est - Q_MC; ``true_spread``: the std of the Monte-Carlo returns, the width of the true return
  distribution; VDRL adds ``spread``, the std of its return samples;
- ``rank_corr``: within each state, the correlation of Q_est and Q_MC across the actions (1: the critic ranks the
  actions right), averaged over states; ``profile_slope``: the least-squares slope of Q_est's action profile on Q_MC's
  (1: the right amplitude); ``end_sign``: how often the critic gets the sign of Q(a_last) - Q(a_first) right;
- ``greedy_regret``: Q_MC of the best action minus Q_MC of the action the critic rates best;
- ``range``, ``true_range``: max - min over a state's actions of Q_est and of Q_MC, averaged over states: how much
  the critic's profile moves against how much Q moves;
- VDRL with a location head adds ``location_bias``, ``location_rank_corr``, ``location_profile_slope`` and
  ``location_range``: the same for min over critics of the locations m_i(s, a), the mean the samples centre on;
- ``state_corr``, ``state_slope``: the same across states, of the mean over the actions;
- ``terminal_bias`` (with ``--near-termination``): Q_est - r at the terminating transitions among the latest
  3 000, where the target is the reward alone, exactly;
- the policy on those states: ``policy_scale`` (the Gaussian's pre-tanh scale), ``action_std`` (of its sampled
  actions), and ``slope_mu``, the mean |dQ_est / d mu| at its sampled actions (mu the Gaussian's mean): how hard the
  critic pushes the policy's mean, whatever the sign.

Writes ``<run dir>/critic_quality.json`` and prints one row per checkpoint.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_vdrl.denoiser import has_location_head  # noqa: E402
from torchrl_vdrl.ensemble import ensemble_location, ensemble_sample  # noqa: E402
from torchrl_vdrl.factories import load_trained, make_q_estimate, q_network_values  # noqa: E402
from torchrl_vdrl.loss import VDRLLoss  # noqa: E402
from torchrl_vdrl.policy import sample_action  # noqa: E402

HORIZON = 600  # rollout steps: gamma^600 = 0.002 at gamma 0.99


def monte_carlo_q(cfg, actor, params, alpha: float, observations: torch.Tensor, actions: torch.Tensor,
                  num_actions: int, rollouts: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Soft Q of the policy (``actor`` with ``params``) and the std of its returns, per (observation, action) row."""
    env = gym.make(cfg.env.name)
    env.reset(seed=0)
    nq = env.unwrapped.model.nq
    gamma = float(cfg.optim.gamma)
    means, stds = [], []
    for row, (observation, action) in enumerate(zip(observations.double().numpy(), actions.numpy())):
        returns = []
        for rollout in range(rollouts):
            torch.manual_seed(1000 * (row // num_actions) + rollout)  # common random numbers within a state
            env.reset()
            env.unwrapped.set_state(observation[:nq], observation[nq:])
            a, discount, ret = action, 1.0, 0.0
            for _ in range(HORIZON):
                next_observation, reward, terminated, _, _ = env.step(a)
                ret += discount * reward
                if terminated:
                    break
                discount *= gamma
                td = TensorDict(observation=torch.as_tensor(next_observation, dtype=torch.float32)[None], batch_size=[1])
                with torch.no_grad(), params.to_module(actor):
                    sampled, log_prob = sample_action(actor, td, "action", with_log_prob=True)
                a = sampled[0].numpy()
                ret -= discount * alpha * float(log_prob[0])  # the entropy bonus of the soft value
            returns.append(ret)
        means.append(np.mean(returns))
        stds.append(np.std(returns, ddof=1) if rollouts > 1 else 0.0)
    return torch.tensor(means, dtype=torch.float32), torch.tensor(stds, dtype=torch.float32)


def steps_to_termination(transitions: TensorDict) -> torch.Tensor:
    """Per transition of a one-env buffer's content (stored in order), the steps until its episode terminates (0:
    the terminating transition itself); a large number where the episode was truncated or has not ended."""
    done = transitions["next", "done"].reshape(-1).tolist()
    terminated = transitions["next", "terminated"].reshape(-1).tolist()
    never = 1 << 30
    steps, count = [never] * len(done), never
    for i in range(len(done) - 1, -1, -1):
        if done[i]:
            count = 0 if terminated[i] else never
        elif count < never:
            count += 1
        steps[i] = count
    return torch.tensor(steps)


def profile_figures(estimate: torch.Tensor, truth: torch.Tensor) -> dict[str, float]:
    """Agreement of ``estimate`` with ``truth``, both ``[states, actions]``."""
    e, m = estimate - estimate.mean(1, keepdim=True), truth - truth.mean(1, keepdim=True)
    state_e, state_m = estimate.mean(1) - estimate.mean(), truth.mean(1) - truth.mean()
    picked = truth.gather(1, estimate.argmax(1, keepdim=True)).squeeze(1)
    return {
        "bias": (estimate - truth).mean().item(),
        "rank_corr": ((e * m).sum(1) / (e.norm(dim=1) * m.norm(dim=1) + 1e-8)).mean().item(),
        "profile_slope": ((e * m).sum() / (m * m).sum()).item(),
        "end_sign": ((e[:, -1] - e[:, 0]).sign() == (m[:, -1] - m[:, 0]).sign()).float().mean().item(),
        "greedy_regret": (truth.max(1).values - picked).mean().item(),
        "state_corr": torch.corrcoef(torch.stack([state_e, state_m]))[0, 1].item(),
        "state_slope": ((state_e * state_m).sum() / (state_m * state_m).sum()).item(),
        "range": (estimate.max(1).values - estimate.min(1).values).mean().item(),
        "true_range": (truth.max(1).values - truth.min(1).values).mean().item(),
    }


def policy_figures(cfg, loss, actor, params, states: torch.Tensor, draws: int = 8) -> dict[str, float]:
    """The policy's width on ``states`` and the critic's pull on its mean: mean |dQ_est / d mu| at sampled actions."""
    with torch.no_grad(), params.to_module(actor):
        gaussian = actor.module[0](TensorDict(observation=states, batch_size=states.shape[:1]))
    loc, scale = gaussian["loc"].clone().requires_grad_(True), gaussian["scale"]
    space = actor.spec["action"].space
    slopes, actions = [], []
    for _ in range(draws):
        action = TanhNormal(loc, scale, low=space.low, high=space.high).rsample()
        if isinstance(loss, VDRLLoss):  # VDRL: min over critics of the sample mean, differentiable in the action
            samples = ensemble_sample(loss.critic, loss.value_network_params.detach(), states, action, cfg.eval.q_samples,
                                      coupling=loss.coupling)
            q = samples.mean(1).min(0).values.squeeze(-1)
        else:
            q = q_network_values(loss, states, action, loss.qvalue_network_params.detach()).min(0).values.squeeze(-1)
        (grad,) = torch.autograd.grad(q.sum(), loc)
        slopes.append(grad.abs().sum(-1))
        actions.append(action.detach())
    return {"policy_scale": scale.mean().item(), "action_std": torch.stack(actions).std(0).mean().item(),
            "slope_mu": torch.stack(slopes).mean().item()}


def measure(cfg, run_dir: Path, step: int, args) -> dict[str, float]:
    torch.manual_seed(args.seed)
    loss, actor, buffer = load_trained(cfg, run_dir, step)
    alpha = float(loss.log_alpha.detach().exp()) if hasattr(loss, "log_alpha") else 0.0
    params = loss.actor_network_params.detach()

    generator = torch.Generator().manual_seed(args.seed)
    if args.near_termination is None:
        recent = min(len(buffer), 1000)  # the buffer fills in order: its end holds the latest policy's states
        index = len(buffer) - recent + torch.randint(0, recent, (args.states,), generator=generator)
    else:
        transitions = buffer[torch.arange(len(buffer))]
        steps = steps_to_termination(transitions)
        candidates = torch.nonzero(steps <= args.near_termination).squeeze(-1)
        candidates = candidates[-min(len(candidates), 300):]  # the latest ones: the current policy's failures
        index = candidates[torch.randint(0, len(candidates), (args.states,), generator=generator)]
    states = buffer[index]["observation"]
    space = actor.spec["action"].space
    if args.local is not None:
        with torch.no_grad(), params.to_module(actor), set_exploration_type(ExplorationType.DETERMINISTIC):
            mean_action = actor(TensorDict(observation=states, batch_size=[args.states]))["action"]
        grid = (mean_action + torch.linspace(-args.local, args.local, args.actions)).clamp(space.low, space.high)
    else:
        grid = torch.linspace(0.9 * float(space.low), 0.9 * float(space.high), args.actions).expand(args.states, -1)
    observations = states.repeat_interleave(args.actions, 0)
    actions = grid.reshape(-1, 1)
    truth, true_std = monte_carlo_q(cfg, actor, params, alpha, observations, actions, args.actions, args.rollouts)
    q_estimate = make_q_estimate(cfg, loss)
    with torch.no_grad():
        estimate = q_estimate(observations, actions)
    row = {"alpha": alpha, "q_mc": truth.mean().item(), "true_spread": true_std.mean().item(),
           **profile_figures(estimate.view(args.states, -1), truth.view(args.states, -1))}
    row.update(policy_figures(cfg, loss, actor, params, states))
    if args.near_termination is not None:
        # The one Q known exactly from the buffer: at a terminating transition, Q(s, a) is its reward.
        last = torch.nonzero(steps[-3000:] == 0).squeeze(-1) + max(len(steps) - 3000, 0)  # within the latest 3 000
        with torch.no_grad():
            terminal_q = q_estimate(transitions["observation"][last], transitions["action"][last])
        row["terminal_bias"] = (terminal_q - transitions["next", "reward"][last].reshape(-1)).mean().item()
    if isinstance(loss, VDRLLoss):
        with torch.no_grad():
            samples = ensemble_sample(loss.critic, loss.value_network_params, observations, actions, 16, coupling=loss.coupling)
        row["spread"] = samples.std(1).mean().item()
        if has_location_head(loss.critic.denoiser):
            # The mean the samples centre on, against the same truth: does the location know Q better than the chain?
            with torch.no_grad():
                location = ensemble_location(loss.critic, loss.value_network_params, observations, actions)
            figures = profile_figures(location.min(0).values.view(args.states, -1), truth.view(args.states, -1))
            row.update({f"location_{k}": figures[k] for k in ("bias", "rank_corr", "profile_slope", "range")})
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("steps", type=int, nargs="+", help="checkpoints (frames) to measure")
    parser.add_argument("--states", type=int, default=32)
    parser.add_argument("--actions", type=int, default=7)
    parser.add_argument("--rollouts", type=int, default=4)
    parser.add_argument("--local", type=float, default=None, help="actions at the policy's mean +- this")
    parser.add_argument("--near-termination", type=int, default=None, metavar="K",
                        help="states at most K steps before a termination (the latest 300 such transitions)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = OmegaConf.load(args.run_dir / "config.yaml")
    results = {}
    for step in args.steps:
        results[step] = measure(cfg, args.run_dir, step, args)
        print(f"{args.run_dir.name} {step}: " + ", ".join(f"{k} {v:+.3f}" for k, v in results[step].items()), flush=True)
    (args.run_dir / "critic_quality.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                                                  "results": results}, indent=2))


if __name__ == "__main__":
    main()
