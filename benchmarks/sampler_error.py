"""The reverse chain's own error: the T-step sampler run with the *exact* denoiser of a known law.

No network and no bootstrap: x-hat_0 = E[x_0 | x_t] in closed form, for a Gaussian return law (the chain's width
against the law's) and for a law of two atoms, 90% and 10%, one gap apart (a rare loss, as `rare_loss_chain`
of the known-Q benchmark has): the chain's mean error in gaps and the mass it puts near the rare atom (0.10). Any
error printed here is the sampler's, which a learned critic inherits and eq. 11's bootstrap carries on. Widths and
gaps are in normaliser units (the space the chain runs in).

Rows: the reverse steps of ``NoiseSchedule(reverse_variance=)`` with a fixed variance (``posterior``: DDPM's
beta-tilde, the default; ``beta``; ``ddim``: DDIM's deterministic step) and ``exact adaptive``: the Gaussian step
with the exact Var[x_0 | x_t] (what ``tweedie`` and ``learned`` estimate from the network).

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


def _atom_moments(x: torch.Tensor, ab: torch.Tensor, gap: float) -> tuple[torch.Tensor, torch.Tensor]:
    """E and Var of x_0 given x_t for atoms at +0.1 gap (90%) and -0.9 gap (10%): mean 0."""
    atoms = torch.tensor([RARE * gap, -(1 - RARE) * gap], dtype=x.dtype)
    log_prior = torch.tensor([1 - RARE, RARE], dtype=x.dtype).log()
    weights = (log_prior - (x[:, None] - ab.sqrt() * atoms) ** 2 / (2 * (1 - ab))).softmax(-1)
    mean = (weights * atoms).sum(-1)
    return mean, (weights * atoms**2).sum(-1) - mean**2


def run_chain(schedule: NoiseSchedule, moments, samples: int, adaptive: bool, seed: int = 0) -> torch.Tensor:
    """u_0 of the reverse chain whose x-hat_0 (and, ``adaptive``, Var[x_0 | x_t]) are ``moments(x_t, ab_t)``."""
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(samples, dtype=torch.float64, generator=generator)
    alphas_cumprod = schedule.alphas_cumprod.double()
    for t in reversed(range(schedule.num_steps)):
        x0, x0_variance = moments(x, alphas_cumprod[t])
        noise = torch.randn(samples, dtype=torch.float64, generator=generator)
        x = schedule.posterior_step(x0, x, t, noise, x0_variance if adaptive else None)
    return x


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--kind", default="cosine")
    parser.add_argument("--samples", type=int, default=200_000)
    args = parser.parse_args()
    rows = {
        "posterior (default)": (NoiseSchedule(args.steps, args.kind), False),
        "beta": (NoiseSchedule(args.steps, args.kind, "beta"), False),
        "ddim": (NoiseSchedule(args.steps, args.kind, "ddim"), False),
        "exact adaptive": (NoiseSchedule(args.steps, args.kind, "tweedie"), True),
    }
    print(f"T = {args.steps}, {args.kind} schedule, exact denoiser, {args.samples} chains per cell\n")
    print("| reverse step | " + " | ".join(f"width ratio at {w}" for w in WIDTHS) + " | "
          + " | ".join(f"mean error / gap, rare mass at gap {g}" for g in GAPS) + " |")
    print("|---" * (1 + len(WIDTHS) + len(GAPS)) + "|")
    for name, (schedule, adaptive) in rows.items():
        cells = []
        for width in WIDTHS:
            u = run_chain(schedule, lambda x, ab: _gaussian_moments(x, ab, width), args.samples, adaptive)
            cells.append(f"{u.std().item() / width:.3f}")
        for gap in GAPS:
            u = run_chain(schedule, lambda x, ab: _atom_moments(x, ab, gap), args.samples, adaptive)
            rare = (u < -0.4 * gap).double().mean().item()  # nearer the rare atom than the common one
            cells.append(f"{u.mean().item() / gap:+.4f}, {rare:.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    print(f"\n(truth: width ratio 1, mean error 0, rare mass {RARE:.3f})")


if __name__ == "__main__":
    main()
