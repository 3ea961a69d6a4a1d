"""The reverse chain's own error: the T-step sampler run with the *exact* denoiser of a known law.

No network and no bootstrap: x-hat_0 = E[x_0 | x_t] in closed form, for a Gaussian return law (the chain's width
against the law's) and for a law of two atoms, 90% and 10%, one gap apart (a rare loss, as `rare_loss_chain`
of the known-Q benchmark has): the chain's mean error in gaps and the mass it puts near the rare atom (0.10); and, for
two atoms near an even split (the coin chain's), the chain's *mass gain*, how much it amplifies an imbalance. Any
error printed here is the sampler's, which a learned critic inherits and eq. 11's bootstrap carries on. Widths and
gaps are in normaliser units (the space the chain runs in).

Rows: the reverse steps of ``NoiseSchedule(reverse_variance=)`` with a fixed variance (``posterior``: DDPM's
beta-tilde, the default, also with the betas clipped at 0.95 instead of 0.999, ``max_beta``; ``beta``; ``ddim``: DDIM's
deterministic step) and ``exact adaptive``: the Gaussian step with the exact Var[x_0 | x_t] (what ``tweedie`` and
``learned`` estimate from the network). A second table gives how much of a fair coin's mass an error of the noise
prediction at one step moves (``step_sensitivity``): a fitted denoiser is exact nowhere, and at the first reverse step
of the cosine schedule, whose alpha_bar_T is 2.4e-5 with the betas clipped at 0.999, x-hat_0 is read from the noise
prediction through a factor of 204.

    python benchmarks/sampler_error.py [--steps 10] [--kind cosine] [--samples 200000]
"""
from __future__ import annotations

import argparse

import torch

from torchrl_vdrl import NoiseSchedule

WIDTHS = (0.05, 0.17, 0.5, 1.0)
GAPS = (0.3, 1.0, 3.0)
RARE = 0.1


def _gaussian_moments(x: torch.Tensor, ab: torch.Tensor, width: float) -> tuple[torch.Tensor, torch.Tensor]:
    """E and Var of x_0 ~ N(0, width^2) given x_t = sqrt(ab) x_0 + sqrt(1 - ab) eps."""
    denominator = ab * width**2 + 1 - ab
    return ab.sqrt() * width**2 * x / denominator, torch.full_like(x, (width**2 * (1 - ab) / denominator).item())


def _atom_moments(x: torch.Tensor, ab: torch.Tensor, gap: float, low: float = RARE) -> tuple[torch.Tensor, torch.Tensor]:
    """E and Var of x_0 given x_t for two atoms one ``gap`` apart, the lower with probability ``low`` (by default
    +0.1 gap (90%) and -0.9 gap (10%)): mean 0."""
    atoms = torch.tensor([low * gap, -(1 - low) * gap], dtype=x.dtype)
    log_prior = torch.tensor([1 - low, low], dtype=x.dtype).log()
    weights = (log_prior - (x[:, None] - ab.sqrt() * atoms) ** 2 / (2 * (1 - ab))).softmax(-1)
    mean = (weights * atoms).sum(-1)
    return mean, (weights * atoms**2).sum(-1) - mean**2


def run_chain(schedule: NoiseSchedule, moments, samples: int, adaptive: bool, seed: int = 0,
              error: tuple[int, float] | None = None) -> torch.Tensor:
    """u_0 of the reverse chain whose x-hat_0 (and, ``adaptive``, Var[x_0 | x_t]) are ``moments(x_t, ab_t)``;
    ``error=(t, e)`` adds e to the noise prediction that x-hat_0 is read from at step index t (a fitted denoiser's)."""
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(samples, dtype=torch.float64, generator=generator)
    alphas_cumprod = schedule.alphas_cumprod.double()
    for t in reversed(range(schedule.num_steps)):
        x0, x0_variance = moments(x, alphas_cumprod[t])
        if error is not None and error[0] == t:
            x0 = x0 - schedule.reverse_coefficients[t][1] * error[1]  # x-hat_0 = (x_t - sqrt(1 - ab) eps) / sqrt(ab)
        noise = torch.randn(samples, dtype=torch.float64, generator=generator)
        x = schedule.posterior_step(x0, x, t, noise, x0_variance if adaptive else None)
    return x


def low_mass(u: torch.Tensor, gap: float, low: float) -> float:
    """The share of samples nearer the lower of :func:`_atom_moments`'s atoms than the upper."""
    return (u < (low - 0.5) * gap).double().mean().item()


def mass_gain(schedule: NoiseSchedule, gap: float, adaptive: bool, samples: int, step: float = 0.05) -> float:
    """d(mass out) / d(mass in) of the lower atom around a fair coin (0.5 +- ``step``), on common random numbers.
    Above 1 the chain sharpens an imbalance toward the likelier atom, and every bootstrapped backup that samples
    the critic's own law repeats it; below 1 it pulls the law toward an even split."""
    out = [low_mass(run_chain(schedule, lambda x, ab: _atom_moments(x, ab, gap, p), samples, adaptive), gap, p)
           for p in (0.5 - step, 0.5 + step)]
    return (out[1] - out[0]) / (2 * step)


def step_sensitivity(schedule: NoiseSchedule, gap: float, step: int, samples: int, error: float = 0.01) -> float:
    """d(mass of the lower atom) / d(error of the noise prediction at step index ``step``) for a fair coin one ``gap``
    apart, on common random numbers: how much of a two-atom law's mass a fitted denoiser's error at that step moves."""
    out = [low_mass(run_chain(schedule, lambda x, ab: _atom_moments(x, ab, gap, 0.5), samples, False, error=(step, e)),
                    gap, 0.5) for e in (-error, error)]
    return (out[1] - out[0]) / (2 * error)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--kind", default="cosine")
    parser.add_argument("--samples", type=int, default=200_000)
    args = parser.parse_args()
    rows = {
        "posterior (default)": (NoiseSchedule(args.steps, args.kind), False),
        "posterior, betas clipped at 0.95": (NoiseSchedule(args.steps, args.kind, max_beta=0.95), False),
        "beta": (NoiseSchedule(args.steps, args.kind, "beta"), False),
        "ddim": (NoiseSchedule(args.steps, args.kind, "ddim"), False),
        "exact adaptive": (NoiseSchedule(args.steps, args.kind, "tweedie"), True),
    }
    print(f"T = {args.steps}, {args.kind} schedule, exact denoiser, {args.samples} chains per cell\n")
    print("| reverse step | " + " | ".join(f"width ratio at {w}" for w in WIDTHS) + " | "
          + " | ".join(f"mean error / gap, rare mass at gap {g}" for g in GAPS) + " | "
          + " | ".join(f"mass gain at a fair coin, gap {g}" for g in GAPS) + " |")
    print("|---" * (1 + len(WIDTHS) + 2 * len(GAPS)) + "|")
    for name, (schedule, adaptive) in rows.items():
        cells = []
        for width in WIDTHS:
            u = run_chain(schedule, lambda x, ab: _gaussian_moments(x, ab, width), args.samples, adaptive)
            cells.append(f"{u.std().item() / width:.3f}")
        for gap in GAPS:
            u = run_chain(schedule, lambda x, ab: _atom_moments(x, ab, gap), args.samples, adaptive)
            cells.append(f"{u.mean().item() / gap:+.4f}, {low_mass(u, gap, RARE):.3f}")
        for gap in GAPS:
            cells.append(f"{mass_gain(schedule, gap, adaptive, args.samples):.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    print(f"\n(truth: width ratio 1, mean error 0, rare mass {RARE:.3f}, mass gain 1)")
    steps = [args.steps - 1 - k for k in range(min(3, args.steps))] + ([args.steps // 2] if args.steps > 6 else [])
    print(f"\nMass of a fair coin moved per unit error of the noise prediction at one step (beta-tilde steps; step "
          f"{args.steps} is the first reverse step):\n")
    print("| betas clipped at | alpha_bar_T | " + " | ".join(f"step {t + 1}, gap {g}" for t in steps for g in (1.0, 3.0)) + " |")
    print("|---" * (2 + 2 * len(steps)) + "|")
    for max_beta in (0.999, 0.95):
        schedule = NoiseSchedule(args.steps, args.kind, max_beta=max_beta)
        cells = [f"{step_sensitivity(schedule, g, t, args.samples):.2f}" for t in steps for g in (1.0, 3.0)]
        print(f"| {max_beta}{' (default)' if max_beta == 0.999 else ''} | {schedule.alphas_cumprod[-1].item():.1e} | "
              + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
