"""Eq. 10's gradient noise, and how fast a critic fits when it is lowered: antithetic pairs against plain draws.

Eq. 10's gradient carries noise even where the critic fits its targets exactly: for the noise prediction's N(0, 1)
prior, the error eps_theta - eps has a term ab_t * eps whatever the fit, so each sample's gradient on the location
is its signal ab_t (1 - ab_t) (y - m) plus noise of size ab_t^1.5 (1 - ab_t)^0.5 |eps|. Adam divides every step by the
gradient's root mean square, so this noise slows the fit while it is far from its targets (the diffusion critic's
transient on the known-Q MDPs is three times the regression critic's, ``docs/policy_evaluation.md``). Scoring each
draw (t, eps) also at -eps (``VDRLLoss(antithetic_noise=True)``) keeps eq. 10's expectation and cancels the part of
the gradient that is odd in eps; two *independent* draws, at the same cost, halve the variance at best.

No bootstrap: the critic (the known-Q benchmark's, 2x256) is fitted on targets drawn from the *true* return law of
a known-Q MDP (``torchrl_vdrl.known_q``), with the same batches and initialisation for each of the three ways of
drawing eq. 10's noise. Printed: the trace of the gradient's covariance over 48 draws of the noise at a few points of
the plain fit (relative to the plain draw's), and the fit's mean absolute error on the MDP's grid (16 return samples
per critic, % of mean |Q|) over updates.

    python benchmarks/denoising_noise.py [--mdps linear_quadratic linear_quadratic_noisy_policy] [--updates 2000]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_vdrl.ensemble import ensemble_denoising_loss, ensemble_sample  # noqa: E402
from torchrl_vdrl.known_q import MDPS, KnownQMDP, make_diffusion_loss  # noqa: E402

DRAWS = ("plain", "antithetic", "two independent")
BATCH = 256


def _true_returns(mdp: KnownQMDP, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """One draw of the true return at each (s, a): Q where the return is a point, else one of the MDP's two atoms."""
    atoms = mdp.return_atoms(observation, action)
    if atoms is None:
        return mdp.q(observation, action).reshape(-1, 1)
    low = torch.rand(observation.shape[0]) < mdp.low_probability
    return torch.where(low, atoms[..., 0], atoms[..., 1]).reshape(-1, 1)


def _loss(critic, params, observation, action, target, draw: str) -> torch.Tensor:
    """Eq. 10 on one batch, summed over the critics, with its noise drawn one of the ``DRAWS`` ways."""
    n = params.batch_size[0]

    def eq10(antithetic: bool = False) -> torch.Tensor:
        t, eps = torch.randint(0, critic.num_steps, (n, BATCH)), torch.randn(n, BATCH, 1)
        return ensemble_denoising_loss(critic, params, observation, action, target, t=t, noise=eps,
                                       antithetic=antithetic).sum(0).mean()

    if draw == "two independent":
        return 0.5 * (eq10() + eq10())
    return eq10(antithetic=draw == "antithetic")


def gradient_noise(critic, params, observation, action, target, draw: str, repeats: int = 48) -> float:
    """Trace of the covariance of eq. 10's gradient over ``repeats`` draws of (t, eps), at fixed weights and batch."""
    leaves = [v for v in params.values(True, True) if v.requires_grad]
    grads = torch.stack([
        torch.cat([g.flatten() for g in torch.autograd.grad(_loss(critic, params, observation, action, target, draw),
                                                             leaves)])
        for _ in range(repeats)
    ])
    return (grads - grads.mean(0)).square().sum(1).mean().item()


def fit(mdp_name: str, draw: str, updates: int, every: int, probes: set[int], seed: int = 0) -> tuple[list, dict]:
    """The offline fit with one way of drawing eq. 10's noise: MAE (% of mean |Q|) every ``every`` updates, and the
    gradient noise of all three ways at the ``probes`` (measured on the plain fit only)."""
    mdp = MDPS[mdp_name]()
    torch.manual_seed(seed)
    loss = make_diffusion_loss(mdp)
    critic, params = loss.critic, loss.value_network_params
    optimiser = torch.optim.Adam([v for v in params.values(True, True) if v.requires_grad], lr=3e-4)
    batches = torch.Generator().manual_seed(seed + 1)
    grid_observation, grid_action = mdp.grid()
    q = mdp.q(grid_observation, grid_action).reshape(-1)
    curve, noise = [], {}
    for update in range(updates + 1):
        batch = mdp.sample(BATCH, batches)
        observation, action = batch["observation"], batch["action"]
        target = _true_returns(mdp, observation, action)
        critic.normalizer.update_(target)
        if draw == "plain" and update in probes:
            state = torch.get_rng_state()
            noise[update] = {d: gradient_noise(critic, params, observation, action, target, d) for d in DRAWS}
            torch.set_rng_state(state)
        if update == updates:
            break
        optimiser.zero_grad()
        _loss(critic, params, observation, action, target, draw).backward()
        optimiser.step()
        if (update + 1) % every == 0:
            with torch.no_grad():
                z = ensemble_sample(critic, params.detach(), grid_observation, grid_action, 16)[..., 0].mean((0, 1))
            curve.append(100 * ((z - q).abs().mean() / q.abs().mean()).item())
    return curve, noise


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mdps", nargs="+", default=["linear_quadratic", "linear_quadratic_noisy_policy"],
                        choices=list(MDPS))
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.updates < 8:
        parser.error(f"--updates {args.updates} is too few: at least 8 (the MAE is printed every updates / 8).")
    from tqdm import tqdm

    torch.set_num_threads(1)
    every = args.updates // 8
    probes = {0, every, 3 * every, args.updates}
    for mdp_name in args.mdps:
        runs = {draw: fit(mdp_name, draw, args.updates, every, probes, args.seed)
                for draw in tqdm(DRAWS, desc=mdp_name)}
        noise = runs["plain"][1]
        print(f"\n{mdp_name}, seed {args.seed}: gradient noise (trace of the covariance over 48 draws) relative to a "
              "plain draw's, at points of the plain fit")
        print("| updates | plain | antithetic | two independent |\n|---|---|---|---|")
        for update in sorted(noise):
            row = noise[update]
            print(f"| {update} | 1 ({row['plain']:.3g}) | {row['antithetic'] / row['plain']:.2f} | "
                  f"{row['two independent'] / row['plain']:.2f} |")
        print(f"\nmean absolute error on the grid, % of mean |Q|, every {every} updates")
        print("| draw | " + " | ".join(str(every * (i + 1)) for i in range(8)) + " |\n|---|" + "---|" * 8)
        for draw in DRAWS:
            print(f"| {draw} | " + " | ".join(f"{v:.2f}" for v in runs[draw][0]) + " |")


if __name__ == "__main__":
    main()
