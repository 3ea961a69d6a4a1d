"""How large eq. 11's TD errors are on a VDRL run's own replay buffer, and which of them a bound would move.

    python benchmarks/td_errors.py outputs/InvertedPendulum/vdrl/seed0_<time> 2000 4000 6000
    python benchmarks/td_errors.py <run dir> 4000 --batch 4096 --xi 3

For each checkpoint: a uniform batch from its replay buffer, eq. 11's sampled target y at each transition (the run's
own target critics and its eq. 11 policy; one target per transition whatever ``targets_per_transition``), and for each critic i its centre c_i(s, a), the reverse chain run without
noise (what ``algo.target_clip_centre=chain`` clips around), and its per-state spread sigma_i(s, a), the std of 16
return draws. The TD error is e = y - c_i(s, a), in raw return units. Printed per checkpoint:

- ``|e| p50 / p90 / p99``: how heavy the errors' tail is;
- ``sigma``: the batch mean of sigma_i(s, a), what DSAC-T's bound is made of (b = xi * its running mean, xi = 3);
- ``beyond 1``: the share of errors with |e| > 1, what a fixed bound at one return unit moves (``algo.target_clip=1``,
  TorchRL's Huber loss at 1 for SAC), split into ``above`` (windfalls, y > c + 1) and ``below`` (losses);
- ``beyond xi sigma``: the same for DSAC-T's bound, b = xi * sigma;
- ``terminal``: the share of terminating transitions among the 1% largest errors, against the batch's;
- ``min's pessimism: shared / independent``: E[mean_i Z_i - min_i Z_i] over one draw per target critic at (s', a'),
  a' from the target policy, with the critics' chains on shared noise (what eq. 11's min takes off the target under
  ``algo.coupling=shared``: the critics' disagreement) and on independent noise (the disagreement and ~0.56 of the
  spread), 16 draws each; their ratio is the ``algo.pessimism`` at which shared draws take as much off as independent
  ones.

Writes ``<run dir>/td_errors.json``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_vdrl.ensemble import ensemble_sample  # noqa: E402
from torchrl_vdrl.factories import load_trained  # noqa: E402


def td_error_figures(error: torch.Tensor, sigma: torch.Tensor, terminated: torch.Tensor, bound: float = 1.0,
                     xi: float = 3.0) -> dict[str, float]:
    """Figures of TD errors ``error`` (``[N, B]``: critic, transition; y - c_i), the critics' spreads ``sigma`` (same
    shape) and the transitions' ``terminated`` flags (``[B]``) against a fixed ``bound`` and DSAC-T's xi * mean sigma."""
    size = error.abs()
    p50, p90, p99 = torch.quantile(size.flatten(), torch.tensor([0.5, 0.9, 0.99])).tolist()
    scale_bound = xi * sigma.mean().item()
    largest = size.amax(0)  # per transition, over the critics
    top = largest >= torch.quantile(largest, 0.99)
    figures = {"p50": p50, "p90": p90, "p99": p99, "sigma": sigma.mean().item(), "xi_sigma": scale_bound,
               "top_terminal": terminated[top].float().mean().item(), "terminal": terminated.float().mean().item()}
    for name, b in (("one", bound), ("xi_sigma", scale_bound)):
        figures[f"above_{name}"] = (error > b).float().mean().item()
        figures[f"below_{name}"] = (error < -b).float().mean().item()
    return figures


@torch.no_grad()
def selection_pessimism(loss, batch, repeats: int = 16) -> dict[str, float]:
    """E[mean_i Z_i - min_i Z_i] of eq. 11's draws at (s', a'), in raw return units, for each chain coupling: what the
    min (``pessimism=1``) takes off the target under it. The draws are the loss's own: a' from its eq. 11 policy
    (``target_policy``), each Z_i the mean of ``target_samples`` draws of target critic i with its statistics."""
    selection = loss.sample_selection
    next_action, _ = selection.next_action(batch, loss.next_action_params)
    observation = batch["next", selection.value_network.in_keys[0]]
    k = selection.num_samples
    figures = {}
    for coupling in ("shared", "independent"):
        z = ensemble_sample(loss.critic, loss.target_value_network_params, observation, next_action, repeats * k,
                            target=selection.target_statistics, coupling=coupling, randomness=loss.vmap_randomness)
        z = z.unflatten(1, (repeats, k)).mean(2)  # [N, repeats, B, 1]: each Z_i as eq. 11 takes it
        figures[f"pessimism_{coupling}"] = (z.mean(0) - z.min(0).values).mean().item()
    return figures


def measure(cfg, run_dir: Path, step: int, args) -> dict[str, float]:
    if cfg.algo.name != "vdrl":
        raise SystemExit(f"{run_dir} is a {cfg.algo.name} run: this benchmark reads VDRL's diffusion critics.")
    torch.manual_seed(args.seed)
    loss, _, buffer = load_trained(cfg, run_dir, step)
    batch = buffer[torch.randint(len(buffer), (args.batch,))]
    with torch.no_grad():
        # Eq. 11's target as VDRLLoss.value_loss draws it (one per transition, before any target_clip).
        target = loss.draw_targets(batch.select(*loss.sample_selection.in_keys, strict=False).copy())
        independent = loss.sample_selection.selection == "independent"  # then [N, B, 1]: one target per critic
        y, _ = loss._prepared_target(target.get(loss.tensor_keys.value_target), independent, None, "the target return")
        observation, action = batch["observation"], batch["action"]
        centre = loss._chain_centre(observation, action)  # [N, B, 1]
        draws = ensemble_sample(loss.critic, loss.value_network_params.detach(), observation, action, 16,
                                coupling=loss.coupling, randomness=loss.vmap_randomness)  # [N, 16, B, 1]
    error = (y - centre).squeeze(-1)
    figures = td_error_figures(error, draws.std(1).squeeze(-1), batch["next", "terminated"].reshape(-1),
                               xi=args.xi)
    return {"scale": loss.return_normalizer.scale.item(), **figures, **selection_pessimism(loss, batch)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("steps", type=int, nargs="+", help="checkpoints (frames) to measure")
    parser.add_argument("--batch", type=int, default=2048)
    parser.add_argument("--xi", type=float, default=3.0, help="DSAC-T's bound in running critic sigmas")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cfg = OmegaConf.load(args.run_dir / "config.yaml")
    rows = {}
    print(f"| frames | \\|e\\| p50 / p90 / p99 | sigma | beyond 1: above / below | beyond {args.xi:g} sigma: above / below "
          f"| terminal: top 1% / all | min's pessimism: shared / independent |")
    print("|---|---|---|---|---|---|---|")
    for step in args.steps:
        r = rows[step] = measure(cfg, args.run_dir, step, args)
        print(f"| {step} | {r['p50']:.2f} / {r['p90']:.2f} / {r['p99']:.2f} | {r['sigma']:.2f} | "
              f"{r['above_one']:.3f} / {r['below_one']:.3f} | {r['above_xi_sigma']:.3f} / {r['below_xi_sigma']:.3f} | "
              f"{r['top_terminal']:.2f} / {r['terminal']:.3f} | {r['pessimism_shared']:.3f} / "
              f"{r['pessimism_independent']:.3f} |", flush=True)
    (args.run_dir / "td_errors.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
