"""The paper's central argument, made visible: a diffusion critic fits a bimodal return distribution that
a Gaussian critic (DSAC's Z ~ N(Q(s, a), sigma(s, a)^2)) cannot.

    python -m torchrl_vdrl.demo_multimodal                  # writes multimodal.png, prints the distances
    python -m torchrl_vdrl.demo_multimodal --steps 500 --out /tmp/demo.png

The true return given (s, a) is an equal mixture of N(500 + 20 s - 100, 10^2) and N(500 + 20 s + 100, 10^2)
(a state-dependent pair of outcomes, e.g. an episode that either succeeds or fails). Both critics see the
same samples; each is then sampled at a few states and compared with the truth by the 1-D Wasserstein
distance W1 (the mean absolute difference of sorted samples).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch
from torch import nn

from .critic import DiffusionCritic
from .denoiser import DenoisingMLP
from .schedule import NoiseSchedule

GAP, SPREAD, SLOPE, CENTER = 100.0, 10.0, 20.0, 500.0


def true_returns(state: torch.Tensor) -> torch.Tensor:
    """Draws of the true return at ``state`` (``[n, 1]``): the two modes with equal probability."""
    mode = torch.randint(0, 2, state.shape).float() * 2 - 1
    return CENTER + SLOPE * state + GAP * mode + SPREAD * torch.randn_like(state)


class GaussianCritic(nn.Module):
    """DSAC's value distribution: an MLP giving the mean and log standard deviation of Z(s, a), trained by
    the Gaussian negative log-likelihood of sampled returns (targets standardised by their running
    statistics, as our diffusion critic's are, so that both see the same problem)."""

    def __init__(self, observation_dim: int, action_dim: int, width: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(observation_dim + action_dim, width), nn.Mish(), nn.Linear(width, width), nn.Mish(), nn.Linear(width, 2)
        )
        self.register_buffer("loc", torch.zeros(()))
        self.register_buffer("scale", torch.ones(()))

    def _params(self, observation, action):
        mean, log_std = self.net(torch.cat([observation, action], -1)).unbind(-1)
        return mean.unsqueeze(-1), log_std.clamp(-10, 5).unsqueeze(-1)

    def loss(self, observation, action, target):
        with torch.no_grad():
            self.loc.lerp_(target.mean(), 0.05)
            self.scale.lerp_(target.std(), 0.05)
        mean, log_std = self._params(observation, action)
        y = (target - self.loc) / self.scale
        return (0.5 * ((y - mean) / log_std.exp()).square() + log_std).mean()

    def sample(self, observation, action, num_samples: int = 1):
        mean, log_std = self._params(observation, action)
        z = mean + log_std.exp() * torch.randn(num_samples, *mean.shape)
        return z * self.scale + self.loc


def wasserstein_1(x: torch.Tensor, y: torch.Tensor) -> float:
    """W1 between two equal-size 1-D samples: the mean absolute difference of their order statistics."""
    return (x.flatten().sort().values - y.flatten().sort().values).abs().mean().item()


@dataclass
class DemoResult:
    states: list[float]
    diffusion_w1: list[float]
    gaussian_w1: list[float]
    samples: dict  # state -> (truth, diffusion, gaussian)


def run(steps: int = 2000, batch: int = 256, width: int = 128, num_eval: int = 2000, seed: int = 0) -> DemoResult:
    torch.manual_seed(seed)
    diffusion = DiffusionCritic(DenoisingMLP(1, 1, (width, width)), NoiseSchedule(10))
    gaussian = GaussianCritic(1, 1, width)
    optimizers = [torch.optim.Adam(diffusion.parameters(), 2e-3), torch.optim.Adam(gaussian.parameters(), 2e-3)]
    for _ in range(steps):
        state, action = torch.rand(batch, 1) * 2 - 1, torch.rand(batch, 1) * 2 - 1
        target = true_returns(state)
        losses = [diffusion.denoising_loss(state, action, target).mean(), gaussian.loss(state, action, target)]
        for optimizer, loss in zip(optimizers, losses):
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    result = DemoResult([], [], [], {})
    with torch.no_grad():
        for s in (-0.5, 0.0, 0.5):
            state, action = torch.full((num_eval, 1), s), torch.rand(num_eval, 1) * 2 - 1
            truth = true_returns(state)
            z_diffusion = diffusion.sample(state, action)[0]
            z_gaussian = gaussian.sample(state, action)[0]
            result.states.append(s)
            result.diffusion_w1.append(wasserstein_1(z_diffusion, truth))
            result.gaussian_w1.append(wasserstein_1(z_gaussian, truth))
            result.samples[s] = (truth.squeeze(-1), z_diffusion.squeeze(-1), z_gaussian.squeeze(-1))
    return result


def plot(result: DemoResult, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(result.states), figsize=(4.5 * len(result.states), 3.6), sharey=True)
    bins = torch.linspace(CENTER - 2 * GAP - 50, CENTER + 2 * GAP + 50, 80).numpy()
    for ax, s, wd, wg in zip(axes, result.states, result.diffusion_w1, result.gaussian_w1):
        truth, z_diffusion, z_gaussian = (t.numpy() for t in result.samples[s])
        ax.hist(truth, bins=bins, density=True, color="0.75", label="true return")
        ax.hist(z_diffusion, bins=bins, density=True, histtype="step", lw=2, label=f"diffusion critic (W1 {wd:.1f})")
        ax.hist(z_gaussian, bins=bins, density=True, histtype="step", lw=2, label=f"Gaussian critic (W1 {wg:.1f})")
        ax.set_title(f"Z(s, a) at s = {s:+.1f}")
        ax.set_xlabel("return")
        ax.legend(fontsize=8, loc="upper center")
    axes[0].set_ylabel("density")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="multimodal.png")
    args = parser.parse_args()
    result = run(steps=args.steps, width=args.width, seed=args.seed)
    print("| state | W1 diffusion critic | W1 Gaussian critic |")
    print("|---|---|---|")
    for s, wd, wg in zip(result.states, result.diffusion_w1, result.gaussian_w1):
        print(f"| {s:+.1f} | {wd:.1f} | {wg:.1f} |")
    plot(result, args.out)
    print(f"figure written to {args.out}")


if __name__ == "__main__":
    main()
