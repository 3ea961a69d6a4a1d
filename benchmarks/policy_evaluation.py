"""Does the diffusion critic estimate the value it is trained on? Critic-only training on MDPs whose Q is known.

    python benchmarks/policy_evaluation.py                         # 4 MDPs x 3 seeds (~3 h on 2 cores)
    python benchmarks/policy_evaluation.py --seeds 0 --variants default mean no_location independent previous
    python benchmarks/policy_evaluation.py --mdps bimodal_chain --updates-scale 0.25 --out /tmp/pe

On each MDP of ``torchrl_vdrl.known_q`` (linear-quadratic with a horizon and a chain with a self-loop, each under a
deterministic and under a Gaussian policy, and a chain whose last reward is a fair coin), the VDRL critics of every
``--variants`` entry and a regression twin critic (TorchRL's ``TD3Loss``: clipped double Q, L2, the same 2x256 Mish
nets) are trained through their real value losses on the *same* batches of off-policy transitions, evaluating a
fixed policy, beside a supervised control (the same MLP regressed on the true Q of each batch). Printed and plotted
over updates: the bias and mean absolute error of Q_est on a grid, the per-backup residual E[Z(s, a)] - E[y(s, a)],
the sample spread, the action-gradient error, the curvature in a against the true one (what sets a Gaussian actor's
width), the min-of-samples pessimism E[min] - E[mean] of the targets (and of the critics' means), and, on the coin
chain, the mass at each of the two true return atoms. At the end, every figure is checked against the targets of
issue #10 (the thresholds below ``VARIANTS``). A variant whose operator is not centred on Q^pi (eq. 11 read literally, one
independent draw per target critic, on a stochastic return: the min of iid samples lies below their law's mean) is
also checked against that operator's own fixed point (``operator_fixed_point``: exact on the coin chains, up to a
Monte-Carlo error of ~0.1% on the self-loop chains): whether
the critic estimates the value it is trained on, apart from what the equation asks of it. Results go to ``<out>/results.json`` (a finished (MDP, seed) is not run again),
``<out>/report.md`` and ``<out>/*.png``.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


@dataclass(frozen=True)
class Budget:
    updates: int
    every: int
    tau: float
    samples: int = 16  # return samples per critic behind each estimate


# Updates and Polyak rate per MDP: enough for the regression critic to settle. Values reach their fixed point
# over about 1 / ((1 - gamma_eff) tau) updates (the self-loop: 1 000 updates per e-fold at tau = 0.1), so the
# paper's tau = 0.005 would need 4x (20x on the chains) as many updates for the same fixed point; the
# per-backup errors this benchmark measures do not depend on it (``--tau`` sets one rate for all). The coin
# chain's estimates average 64 samples: its return is two atoms 4 apart, so 16 leave a Monte-Carlo error of
# ~1% of mean |Q| in the bias. The chains get 18 000 updates: the diffusion critic approaches their fixed point
# from below, overshoots it by ~1.5% at 6 000 updates and relaxes onto it over the next ~10 000 (+1.28% at
# 9 000, +0.11% at 15 000, +0.01% at 18 000, seed 0), where the regression critic approaches from below only.
# The linear-quadratic MDP under a Gaussian policy gets 12 000: every TD critic overshoots upward there (the
# diffusion critic to +13% of mean |Q| at ~2 000 updates) and the diffusion critic takes ~8 000 updates to come back,
# the regression critic ~3 000; at the old 4 000 the default was +9% on its way down (2026-12-18).
BUDGETS = {
    "linear_quadratic": Budget(updates=8_000, every=1_000, tau=0.02),
    "linear_quadratic_noisy_policy": Budget(updates=12_000, every=750, tau=0.02),
    "self_loop_chain": Budget(updates=18_000, every=3_000, tau=0.1),
    "self_loop_chain_noisy_policy": Budget(updates=18_000, every=3_000, tau=0.1),
    "bimodal_chain": Budget(updates=4_000, every=500, tau=0.02, samples=64),
    "rare_loss_chain": Budget(updates=4_000, every=500, tau=0.02, samples=64),
}
VARIANTS = {
    "default": {},  # VDRLLoss and DiffusionCritic defaults: eq. 11 min, shared chain noise
    "mean": {"loss": {"selection": "mean"}},  # no sample selection
    # one draw of the target critic whose mean over 4 (8) further coupled draws is lower (DSAC-T's twin selection)
    "lower_mean4": {"loss": {"selection": "lower_mean", "target_samples": 4}},
    "lower_mean8": {"loss": {"selection": "lower_mean", "target_samples": 8}},
    "denoise_shared": {"loss": {"denoising_coupling": "shared"}},  # eq. 10's (t, epsilon) shared by the critics
    "antithetic": {"loss": {"antithetic_noise": True}},  # eq. 10's epsilon paired with -epsilon (antithetic variates)
    "no_location": {"denoiser": {"location_head": False}},  # the denoiser without its location m(s, a)
    "independent": {"loss": {"coupling": "independent"}},  # separate chain noise per critic
    # eq. 11's min scaled 4x about the critics' mean (TOP's tunable pessimism): with shared noise, 4x their disagreement
    "pessimism4": {"loss": {"pessimism": 4.0}},
    "pessimism2.5": {"loss": {"pessimism": 2.5}},  # the same at k = 2.5 (the linear estimate's k for 5% on the coin chain)
    "previous": {"denoiser": {"location_head": False}, "loss": {"coupling": "independent"}},  # before issue #10
    "anchored": {"critic": {"location_regression": 1.0}},  # eq. 10 plus the location's squared error
    "anchored_w01": {"critic": {"location_regression": 0.1}},  # the same at w = 0.1 (the InvertedPendulum runs' weight)
    # and each critic's eq. 11 target clipped to +-1 raw return unit around its location (DSAC-T's bounded TD error)
    "clipped": {"critic": {"location_regression": 0.1}, "loss": {"target_clip": 1.0}},
    "clipped_w1": {"critic": {"location_regression": 1.0}, "loss": {"target_clip": 1.0}},  # the same at w = 1
    "clipped_w1_b3": {"critic": {"location_regression": 1.0}, "loss": {"target_clip": 3.0}},  # and a bound of 3
    # the same clip at b = 1 centred on each critic's noiseless reverse chain, its own mean estimate: no location regression
    "clipped_chain": {"loss": {"target_clip": 1.0, "target_clip_centre": "chain"}},
    "clipped_chain_b3": {"loss": {"target_clip": 3.0, "target_clip_centre": "chain"}},
    # and bounded from above only (target_clip_side="above"): windfalls clipped, losses fitted in full
    "clipped_chain_above": {"loss": {"target_clip": 1.0, "target_clip_centre": "chain", "target_clip_side": "above"}},
    "clipped_chain_above_b3": {"loss": {"target_clip": 3.0, "target_clip_centre": "chain", "target_clip_side": "above"}},
    "targets8": {"loss": {"targets_per_transition": 8}},  # 8 eq. 11 targets per transition, each an eq. 10 term
    "target_samples8": {"loss": {"target_samples": 8}},  # each target critic's draw the mean of 8 (leaves eq. 11)
    "location_init": {"denoiser": {"location_init": "default"}},  # m(s, a)'s output layer at PyTorch's init, not zero
    # m(s, a) regressed on eq. 11's bootstrap of the target critics' locations (DSAC-T's expected value), not on eq. 10
    "expected": {"critic": {"location_regression": 1.0, "detach_location": True}, "loss": {"location_target": "expected"}},
    "expected_w01": {"critic": {"location_regression": 0.1}, "loss": {"location_target": "expected"}},  # eq. 10 reaches m too
    "anchored_expected": {"critic": {"location_regression": 1.0}, "loss": {"location_target": "expected"}},  # w = 1, eq. 10 on m
    "detached": {"critic": {"location_regression": 1.0, "detach_location": True}},  # m regressed on eq. 11's sample alone
    "beta_variance": {"critic": {"reverse_variance": "beta"}},  # reverse steps with sigma_t^2 = beta_t, not beta-tilde_t
    # eq. 11 read literally on the wider sampler: does a critic that keeps more of the return's width head for its fixed point?
    "independent_beta": {"critic": {"reverse_variance": "beta"}, "loss": {"coupling": "independent"}},
    "expected_beta": {"critic": {"location_regression": 1.0, "detach_location": True, "reverse_variance": "beta"},
                      "loss": {"location_target": "expected"}},
    # sigma_t^2 = beta-tilde_t + coef1_t^2 Var[x_0 | x_t], the variance a second denoiser output learns (Bao et al., 2022)
    "learned_variance": {"critic": {"reverse_variance": "learned"}},
    "expected_learned": {"critic": {"location_regression": 1.0, "detach_location": True, "reverse_variance": "learned"},
                         "loss": {"location_target": "expected"}},
    # the same with Var[x_0 | x_t] from the residual's slope in x_t (Tweedie's formula): no parameter, no loss term
    "tweedie_variance": {"critic": {"reverse_variance": "tweedie"}},
    "ddim": {"critic": {"reverse_variance": "ddim"}},  # DDIM's deterministic reverse step (eta = 0) on the same denoiser
    "steps20": {"critic": {"steps": 20}},  # T = 20 diffusion steps (the paper's sec. 5.4 ablation), not 10
    "max_beta095": {"critic": {"max_beta": 0.95}},  # the cosine schedule's betas clipped at 0.95, not 0.999
    "tweedie_max_beta095": {"critic": {"reverse_variance": "tweedie", "max_beta": 0.95}},  # the two sampler fixes together
    "prior01": {"critic": {"prior_std": 0.1}},  # an untrained critic samples N(0, 0.1^2) around m(s, a), not N(0, 1)
    "prior03": {"critic": {"prior_std": 0.3}},  # the same with N(0, 0.3^2)
    "critic_lr_1e3": {"lr": 1e-3},  # the diffusion critic at Adam 1e-3 (the regression critic keeps 3e-4)
    "expected_tweedie": {"critic": {"location_regression": 1.0, "detach_location": True, "reverse_variance": "tweedie"},
                         "loss": {"location_target": "expected"}},
}
# Issue #10's targets, mean over seeds, checked twice: on the final measurement, and on the *settled* estimate
# (each seed's mean over the measurements of the run's last quarter), which a critic whose estimate fluctuates
# between measurements (the coin chain's: +-5% of mean |Q| from one measurement to the next) needs for a bias
# that is not one draw of that fluctuation.
RELATIVE_BIAS_DEFAULT, RELATIVE_BIAS_MEAN, REGRESSION_WITHIN = 0.05, 0.02, 0.02
MODE_MASS, BETWEEN_MASS = 0.3, 0.2


def run_one(mdp_name: str, seed: int, variants: list[str], budget: Budget, cells: list[int]) -> dict:
    import torch

    from torchrl_vdrl.known_q import MDPS, PolicyEvaluation

    torch.set_num_threads(1)
    start = time.perf_counter()
    run = PolicyEvaluation(MDPS[mdp_name](), {v: VARIANTS[v] for v in variants}, num_cells=cells, tau=budget.tau,
                           seed=seed, num_samples=budget.samples)
    history = run.run(budget.updates, budget.every)
    return {"mdp": mdp_name, "seed": seed, "tau": budget.tau, "seconds": time.perf_counter() - start, "history": history,
            "mean_abs_q": run.true_q.abs().mean().item(), "low_probability": run.mdp.low_probability}


def _signature(result: dict) -> tuple:
    """What makes two stored runs the same experiment."""
    return result["mdp"], result["seed"], result["tau"], result["history"][-1]["step"], tuple(result["variants"])


def _mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def _final(results: list[dict], mdp: str, critic: str, key: str) -> list[float]:
    return [r["history"][-1][critic][key] for r in results
            if r["mdp"] == mdp and key in r["history"][-1].get(critic, {})]


def _settled(results: list[dict], mdp: str, critic: str, key: str) -> list[float]:
    """Per seed, the mean of ``key`` over the measurements of the run's last quarter."""
    values = []
    for r in results:
        if r["mdp"] == mdp and key in r["history"][-1].get(critic, {}):
            start = 0.75 * r["history"][-1]["step"]
            values.append(statistics.fmean(h[critic][key] for h in r["history"] if h["step"] > start))
    return values


# Beside the VDRL variants: the regression twin critic, and the supervised control (the same MLP regressed on the
# true Q: a fitting transient of the network itself, such as the curvature overshoot, shows there too).
BASELINES = ("regression", "supervised")
COLUMNS = ["relative_bias", "bias", "mae", "residual", "spread", "pessimism", "mean_pessimism", "grad_error", "curvature", "mode_low", "mode_high", "between"]


@functools.cache  # the report and the plot ask for the same (MDP, variant)
def operator_fixed_point(mdp_name: str, variant: str) -> float | None:
    """Where eq. 11's operator, as the variant draws it, puts Q_est: its fixed point's bias in mean |Q|.

    0 for shared chain noise or ``selection="mean"`` (identical critics then bootstrap from their common law, whose
    fixed point is Q^pi); with independent draws, the fixed point of the min of independent samples, below Q^pi by
    the equation's own risk aversion: exact on the coin chains (``BimodalChain.independent_selection_q``), by
    population dynamics on the self-loop chains (``SelfLoopChain.independent_selection_q``, the Gaussian policy's
    spread). None where it is not known: the linear-quadratic MDP under a Gaussian policy, or a variant whose target
    or loss differs from eq. 10-11 in more than the draws' coupling and the pessimism k. The sampler's settings
    (reverse variance, steps, beta clip) change how the critic draws its law, not the operator, so they keep it.
    """
    from torchrl_vdrl.known_q import MDPS

    config = VARIANTS[variant]
    loss = config.get("loss", {})
    if (set(config) - {"loss", "denoiser", "critic"} or set(loss) - {"coupling", "pessimism", "selection"}
            or set(config.get("critic", {})) - {"reverse_variance", "steps", "max_beta"}):
        return None
    selection, pessimism = loss.get("selection", "min"), loss.get("pessimism", 1.0)
    if selection not in ("min", "mean"):
        return None
    if selection == "mean" or pessimism == 0 or loss.get("coupling", "shared") == "shared":
        return 0.0
    mdp = MDPS[mdp_name]()
    if not hasattr(mdp, "independent_selection_q"):
        return None if getattr(mdp, "policy_std", 0.0) > 0 else 0.0  # a point-mass return is its own fixed point
    observation, action = mdp.grid()
    q = mdp.q(observation, action)
    fixed = mdp.independent_selection_q(observation, action, num_critics=2, pessimism=pessimism)
    return ((fixed - q).mean() / q.abs().mean()).item()


def report(results: list[dict], variants: list[str]) -> tuple[str, list[str]]:
    """Markdown tables of the final figures (mean ± std over seeds), the settled bias, and the target checks."""
    lines, checks = [], []
    for mdp in sorted({r["mdp"] for r in results}):
        seeds = sorted(r["seed"] for r in results if r["mdp"] == mdp)
        first = results[[r["mdp"] for r in results].index(mdp)]
        fixed_points = {v: operator_fixed_point(mdp, v) for v in variants}
        header = [*COLUMNS, "settled relative_bias", "eq. 11's fixed point"]
        lines += [f"\n### {mdp} ({len(seeds)} seeds, {first['history'][-1]['step']} updates, tau {first['tau']})\n",
                  "| critic | " + " | ".join(header) + " |", "|---" * (len(header) + 1) + "|"]
        for critic in [*variants, *BASELINES]:
            if not _final(results, mdp, critic, "relative_bias"):
                continue  # a baseline the stored runs predate
            cells = []
            for values in [*(_final(results, mdp, critic, key) for key in COLUMNS), _settled(results, mdp, critic, "relative_bias")]:
                cells.append("" if not values else "{:+.3f} ± {:.3f}".format(*_mean_std(values)))
            fixed = fixed_points.get(critic)
            cells.append("" if fixed is None else f"{fixed:+.3f}")
            lines.append(f"| {critic} | " + " | ".join(cells) + " |")
        for when, figures in (("final", _final), ("settled", _settled)):
            regression = abs(statistics.fmean(figures(results, mdp, "regression", "relative_bias")))

            def check(name: str, ok: bool, text: str) -> None:
                checks.append(f"[{'PASS' if ok else 'FAIL'}] {mdp} ({when}): {name}: {text}")

            if "default" in variants:
                default = statistics.fmean(figures(results, mdp, "default", "relative_bias"))
                check("|bias| default <= regression", abs(default) <= regression, f"{abs(default):.2%} vs {regression:.2%}")
                if regression <= REGRESSION_WITHIN:
                    check(f"|bias| default <= {RELATIVE_BIAS_DEFAULT:.0%}", abs(default) <= RELATIVE_BIAS_DEFAULT, f"{abs(default):.2%}")
                else:
                    checks.append(f"[----] {mdp} ({when}): the regression critic is {regression:.2%} off (> {REGRESSION_WITHIN:.0%}): "
                                  "no 5% target here")
                if when == "final" and _final(results, mdp, "default", "mode_low"):
                    low, high, between = (statistics.fmean(_final(results, mdp, "default", k)) for k in ("mode_low", "mode_high", "between"))
                    # MODE_MASS of a fair coin's atom (0.5), in proportion for an unfair one
                    p = first.get("low_probability", 0.5)
                    need = (MODE_MASS * p / 0.5, MODE_MASS * (1 - p) / 0.5)
                    check("both modes", low >= need[0] and high >= need[1] and between <= BETWEEN_MASS,
                          f"mass {low:.2f} / {high:.2f} at the atoms, {between:.2f} between "
                          f"(>= {need[0]:.2f} / {need[1]:.2f}, <= {BETWEEN_MASS})")
            for variant, fixed in fixed_points.items():
                # independent draws: is Q_est where its own equation puts it (below Q^pi on a spread return, at Q^pi on a point)?
                independent = VARIANTS[variant].get("loss", {}).get("coupling") == "independent"
                if independent and fixed is not None and figures(results, mdp, variant, "relative_bias"):
                    bias = statistics.fmean(figures(results, mdp, variant, "relative_bias"))
                    check(f"|bias of {variant} against eq. 11's own fixed point| <= {RELATIVE_BIAS_DEFAULT:.0%}",
                          abs(bias - fixed) <= RELATIVE_BIAS_DEFAULT,
                          f"{bias:+.2%} of mean |Q|, the fixed point {fixed:+.2%}: {bias - fixed:+.2%} from it")
            if "mean" in variants and regression <= REGRESSION_WITHIN:
                mean = statistics.fmean(figures(results, mdp, "mean", "relative_bias"))
                check(f"|bias| selection=mean <= {RELATIVE_BIAS_MEAN:.0%}", abs(mean) <= RELATIVE_BIAS_MEAN, f"{abs(mean):.2%}")
    return "\n".join(lines), checks


def plot(results: list[dict], variants: list[str], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    panels = [("relative_bias", "bias / mean |Q|"), ("spread", "sample spread"), ("pessimism", "E[min] - E[mean] of targets"),
              ("residual", "E[Z] - E[y] per backup"), ("curvature", "d2Q_est/da2 / d2Q/da2")]
    for mdp in sorted({r["mdp"] for r in results}):
        runs = [r for r in results if r["mdp"] == mdp]
        fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
        for ax, (key, title) in zip(axes, panels):
            for critic in [*variants, *BASELINES]:
                if key not in runs[0]["history"][-1].get(critic, {}):
                    continue
                steps = [h["step"] for h in runs[0]["history"]]
                curves = [[h[critic][key] for h in r["history"]] for r in runs]
                mean = [statistics.fmean(c) for c in zip(*curves)]
                std = [statistics.pstdev(c) for c in zip(*curves)]
                line, = ax.plot(steps, mean, label=critic)
                ax.fill_between(steps, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)],
                                color=line.get_color(), alpha=0.2)
                fixed = operator_fixed_point(mdp, critic) if key == "relative_bias" and critic in VARIANTS else None
                if fixed:  # where the variant's own operator puts Q_est (dashed, in its colour)
                    ax.axhline(fixed, color=line.get_color(), ls="--", lw=1, label=f"{critic}: eq. 11's fixed point")
            ax.axhline(1 if key == "curvature" else 0, color="k", lw=0.5)
            ax.set_title(title)
            ax.set_xlabel("updates")
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{mdp}: critic-only training, mean ± std over {len(runs)} seeds")
        fig.tight_layout()
        path = out / f"{mdp}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def main() -> None:
    from torchrl_vdrl.known_q import MDPS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mdps", nargs="+", default=list(BUDGETS), choices=list(MDPS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--variants", nargs="+", default=["default", "mean", "previous"], choices=list(VARIANTS))
    parser.add_argument("--tau", type=float, default=None, help="one Polyak rate for every MDP (default: BUDGETS)")
    parser.add_argument("--updates-scale", type=float, default=1.0, help="multiplies every MDP's update budget")
    parser.add_argument("--cells", nargs="+", type=int, default=[256, 256])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "policy_evaluation")
    args = parser.parse_args()

    from tqdm import tqdm

    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "results.json"
    done = json.loads(store.read_text()) if store.exists() else []
    budgets = {}
    for mdp in args.mdps:
        b = BUDGETS[mdp]
        budgets[mdp] = Budget(int(b.updates * args.updates_scale), max(1, int(b.every * args.updates_scale)),
                              b.tau if args.tau is None else args.tau, b.samples)
    wanted = {(m, s, budgets[m].tau, budgets[m].updates, tuple(args.variants)) for m in args.mdps for s in args.seeds}
    # The longest runs first, so that the pool's last minutes are not one run on one core.
    todo = sorted(wanted - {_signature(r) for r in done}, key=lambda job: (-job[3], job))
    print(f"{len(todo)} runs to do ({len(args.mdps) * len(args.seeds) - len(todo)} already in {store})", flush=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with ProcessPoolExecutor(args.jobs) as pool, tqdm(total=len(todo), unit="run") as bar:
        futures = {}
        for mdp, seed, *_ in todo:
            futures[pool.submit(run_one, mdp, seed, args.variants, budgets[mdp], args.cells)] = (mdp, seed)
        for future in as_completed(futures):
            result = {**future.result(), "variants": args.variants}
            done.append(result)
            store.write_text(json.dumps(done))
            bar.write(f"{result['mdp']} seed {result['seed']}: {result['seconds'] / 60:.1f} min")
            bar.update()
    results = [r for r in done if _signature(r) in wanted]
    tables, checks = report(results, args.variants)
    paths = plot(results, args.variants, args.out)
    rates = ", ".join(f"{m} {budgets[m].tau}" for m in args.mdps)
    text = (f"# Known-Q policy evaluation (cells {args.cells}; tau: {rates})\n\nFinal measurement, mean ± std over seeds; "
            "settled: each seed's mean over the measurements of its last quarter."
            f"{tables}\n\n## Targets\n\n" + "\n".join(f"- {c}" for c in checks) + "\n\n"
            + "\n".join(f"![{p.stem}]({p.name})" for p in paths) + "\n")
    (args.out / "report.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
