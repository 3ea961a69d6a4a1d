"""The benchmarks' own bookkeeping: the figures they report must be computed from the right measurements."""
from types import ModuleType

import pytest
import torch
from tensordict import TensorDict

from .conftest import ROOT, load_script


def load_benchmark(name: str) -> ModuleType:
    return load_script(ROOT / "benchmarks" / f"{name}.py", f"benchmark_{name}")


def _run(mdp: str, seed: int, biases: list[float], every: int = 100) -> dict:
    history = [{"step": every * (i + 1), "default": {"relative_bias": b}, "regression": {"relative_bias": -b / 10}}
               for i, b in enumerate(biases)]
    return {"mdp": mdp, "seed": seed, "tau": 0.1, "history": history, "variants": ["default"]}


def test_settled_bias_is_the_mean_of_the_last_quarter_per_seed():
    benchmark = load_benchmark("policy_evaluation")
    # Eight measurements: the last quarter is the last two; a transient before them must not count.
    results = [_run("chain", 0, [-0.5, -0.2, 0.1, 0.0, 0.0, 0.0, 0.02, 0.04]),
               _run("chain", 1, [-0.5, -0.2, 0.1, 0.0, 0.0, 0.0, -0.01, 0.05]), _run("other", 0, [9.0] * 8)]
    assert benchmark._settled(results, "chain", "default", "relative_bias") == pytest.approx([0.03, 0.02])
    assert benchmark._final(results, "chain", "default", "relative_bias") == pytest.approx([0.04, 0.05])
    _, checks = benchmark.report(results[:2], ["default"])
    settled = [c for c in checks if "chain (settled): |bias| default <= 5%" in c]
    assert settled == ["[PASS] chain (settled): |bias| default <= 5%: 2.50%"]
    final_vs_regression = [c for c in checks if "chain (final): |bias| default <= regression" in c]
    assert final_vs_regression == ["[FAIL] chain (final): |bias| default <= regression: 4.50% vs 0.45%"]


def test_steps_to_termination_counts_back_from_each_termination_only():
    critic_quality = load_benchmark("critic_quality")
    # Episode A terminates at index 3, episode B is truncated at index 5, episode C has not ended.
    done = torch.tensor([0, 0, 0, 1, 0, 1, 0, 0], dtype=torch.bool)
    terminated = torch.tensor([0, 0, 0, 1, 0, 0, 0, 0], dtype=torch.bool)
    transitions = TensorDict({"next": {"done": done.unsqueeze(-1), "terminated": terminated.unsqueeze(-1)}}, [8])
    steps = critic_quality.steps_to_termination(transitions).tolist()
    assert steps[:4] == [3, 2, 1, 0]
    assert all(s >= 1 << 30 for s in steps[4:])


def test_profile_figures_compare_the_critics_action_profile_with_the_truths():
    critic_quality = load_benchmark("critic_quality")
    truth = torch.tensor([[0.0, 1.0, 2.0], [5.0, 4.0, 3.0]])
    # Twice the truth's profile, shifted by +1: right ranking, twice the amplitude, greedy choice exact.
    estimate = 2 * (truth - truth.mean(1, keepdim=True)) + truth.mean(1, keepdim=True) + 1
    figures = critic_quality.profile_figures(estimate, truth)
    assert figures["bias"] == pytest.approx(1.0)
    assert figures["rank_corr"] == pytest.approx(1.0, abs=1e-6)
    assert figures["profile_slope"] == pytest.approx(2.0)
    assert figures["greedy_regret"] == 0.0
    assert (figures["range"], figures["true_range"]) == pytest.approx((4.0, 2.0))
    flipped = critic_quality.profile_figures(estimate.flip(1), truth)  # the profile reversed in a: ranked wrong
    assert flipped["rank_corr"] == pytest.approx(-1.0, abs=1e-6) and flipped["greedy_regret"] == pytest.approx(2.0)
    assert flipped["end_sign"] == 0.0 and flipped["range"] == pytest.approx(4.0)


def test_td_error_figures_split_the_errors_a_bound_moves_by_side():
    td_errors = load_benchmark("td_errors")
    # 100 transitions, errors -49.5 .. +49.5 in steps of 1 for critic 0 and half of them for critic 1, except a windfall
    # of 60 for critic 1 alone at transition 50; spreads 1 and 3 (mean 2), so DSAC-T's bound at xi = 2 is 4.
    base = torch.arange(100, dtype=torch.float32) - 49.5
    error = torch.stack([base.flip(0), 0.5 * base.flip(0)])
    error[1, 50] = 60.0
    sigma = torch.stack([torch.full((100,), 1.0), torch.full((100,), 3.0)])
    terminated = torch.zeros(100, dtype=torch.bool)
    terminated[[0, 50]] = True
    figures = td_errors.td_error_figures(error, sigma, terminated, bound=2.0, xi=2.0)
    assert figures["sigma"] == pytest.approx(2.0) and figures["xi_sigma"] == pytest.approx(4.0)
    # |e| > 2: critic 0 has 48 per side, critic 1 (half the error) 46, and its windfall one more above.
    assert figures["above_one"] == pytest.approx(0.475) and figures["below_one"] == pytest.approx(0.47)
    # |e| > 4: 46 and 42 per side, and the windfall.
    assert figures["above_xi_sigma"] == pytest.approx(0.445) and figures["below_xi_sigma"] == pytest.approx(0.44)
    everything = error.abs().flatten()
    assert figures["p90"] == pytest.approx(torch.quantile(everything, 0.9).item())
    assert figures["p50"] == pytest.approx(torch.quantile(everything, 0.5).item())
    # The 1% largest transitions by their larger critic's error: transition 50 alone (60; the next are 49.5), which
    # terminates; by critic 0's error, the smaller or the mean it would be transitions 0 and 99, one terminating.
    assert figures["top_terminal"] == 1.0 and figures["terminal"] == pytest.approx(0.02)
    one_sided = td_errors.td_error_figures(error.clamp_min(0), sigma, terminated)
    assert one_sided["below_one"] == 0.0 and one_sided["above_one"] > 0.4


def test_sampler_error_reference_row_is_exact_and_the_default_under_disperses():
    # The benchmark's "exact adaptive" row is the control that makes its other rows the sampler's error: with the
    # exact Var[x_0 | x_t] the chain reproduces a narrow Gaussian law; DDPM's beta-tilde steps keep ~0.6 of its width.
    from torchrl_vdrl import NoiseSchedule

    bench = load_benchmark("sampler_error")
    gaussian = lambda x, ab: bench._gaussian_moments(x, ab, 0.17)  # noqa: E731
    exact = bench.run_chain(NoiseSchedule(10, reverse_variance="tweedie"), gaussian, 40_000, adaptive=True)
    default = bench.run_chain(NoiseSchedule(10), gaussian, 40_000, adaptive=False)
    assert abs(exact.std().item() / 0.17 - 1) < 0.02 and abs(exact.mean().item()) < 0.005
    assert 0.55 < default.std().item() / 0.17 < 0.67
    mean, variance = bench._atom_moments(torch.tensor([-50.0, 50.0], dtype=torch.float64), torch.tensor(1.0 - 1e-9,
                                         dtype=torch.float64), 1.0)  # x_t far beyond each atom: x_0 is that atom
    torch.testing.assert_close(mean, torch.tensor([-0.9, 0.1], dtype=torch.float64))
    assert variance.abs().max() < 1e-9


def test_ddim_misplaces_a_rare_atoms_mean_less_than_beta_tilde_steps_with_an_exact_denoiser():
    # A 10% atom one normaliser unit below a 90% one (mean 0): even with the exact denoiser the T = 10 chain of
    # beta-tilde steps keeps too little of the rare atom and runs high; DDIM's deterministic step less than half as much.
    from torchrl_vdrl import NoiseSchedule

    bench = load_benchmark("sampler_error")
    atoms = lambda x, ab: bench._atom_moments(x, ab, 1.0)  # noqa: E731  (atoms at +0.1 and -0.9)
    posterior = bench.run_chain(NoiseSchedule(10), atoms, 100_000, adaptive=False)
    ddim = bench.run_chain(NoiseSchedule(10, reverse_variance="ddim"), atoms, 100_000, adaptive=False)
    assert posterior.mean() > 0.025 and bench.low_mass(posterior, 1.0, bench.RARE) < 0.075
    assert 0 < ddim.mean() < 0.5 * posterior.mean() and bench.low_mass(ddim, 1.0, bench.RARE) > 0.08


def test_beta_tilde_steps_sharpen_a_near_even_two_atom_law_and_the_exact_step_does_not():
    # Around a fair coin one normaliser unit wide the 10-step chain of beta-tilde steps moves ~1.16 of any imbalance
    # in the law's input mass to its output (the likelier atom gains), beta steps ~0.85 (toward an even split); the
    # exact Var[x_0 | x_t] step passes it through unchanged. Common random numbers keep the difference precise.
    from torchrl_vdrl import NoiseSchedule

    bench = load_benchmark("sampler_error")
    assert bench.mass_gain(NoiseSchedule(10), 1.0, adaptive=False, samples=100_000) > 1.1
    assert bench.mass_gain(NoiseSchedule(10, reverse_variance="beta"), 1.0, adaptive=False, samples=100_000) < 0.9
    exact = bench.mass_gain(NoiseSchedule(10, reverse_variance="tweedie"), 1.0, adaptive=True, samples=100_000)
    assert abs(exact - 1) < 0.04
    fair = bench.run_chain(NoiseSchedule(10), lambda x, ab: bench._atom_moments(x, ab, 1.0, 0.5), 100_000, False)
    assert abs(bench.low_mass(fair, 1.0, 0.5) - 0.5) < 0.01  # an even split stays even: the gain is about imbalance


def test_the_first_reverse_step_amplifies_a_denoising_error_unless_the_betas_are_clipped_lower():
    # With the cosine betas clipped at 0.999 (alpha_bar_T = 2.4e-5) an error of the noise prediction at the first reverse
    # step moves ~4 of a fair coin's mass per unit (gap 3) where the same error one step later moves ~0.35; clipped at
    # 0.95 the two are alike, and the exact denoiser's law is the same under both schedules.
    from torchrl_vdrl import NoiseSchedule

    bench = load_benchmark("sampler_error")
    default, clipped = NoiseSchedule(10), NoiseSchedule(10, max_beta=0.95)
    first, second = (bench.step_sensitivity(default, 3.0, t, 50_000) for t in (9, 8))
    assert first > 3.0 and first > 8 * second > 0
    first, second = (bench.step_sensitivity(clipped, 3.0, t, 50_000) for t in (9, 8))
    assert 0 < first < 2 * second
    laws = [bench.run_chain(s, lambda x, ab: bench._atom_moments(x, ab, 3.0), 50_000, False) for s in (default, clipped)]
    assert abs(bench.low_mass(laws[0], 3.0, bench.RARE) - bench.low_mass(laws[1], 3.0, bench.RARE)) < 0.003
    assert abs(laws[0].mean() - laws[1].mean()) < 0.01
    with pytest.raises(ValueError, match="max_beta=1.0 is not allowed.*\\(0, 1\\)"):
        NoiseSchedule(10, max_beta=1.0)


def test_denoising_noise_benchmark_measures_less_gradient_noise_with_antithetic_pairs():
    # The benchmark's own figure on a fresh known-Q critic and a batch of true returns: antithetic pairs well below
    # the half that two independent draws reach, and the three ways of drawing give losses of one scale.
    from torchrl_vdrl.known_q import MDPS, make_diffusion_loss

    bench = load_benchmark("denoising_noise")
    mdp = MDPS["linear_quadratic"]()
    torch.manual_seed(0)
    loss = make_diffusion_loss(mdp, (32, 32))
    batch = mdp.sample(bench.BATCH)
    target = bench._true_returns(mdp, batch["observation"], batch["action"])
    loss.critic.normalizer.update_(target)
    args = (loss.critic, loss.value_network_params, batch["observation"], batch["action"], target)
    noise = {draw: bench.gradient_noise(*args, draw, repeats=32) for draw in bench.DRAWS}
    assert noise["antithetic"] < 0.35 * noise["plain"]
    assert 0.3 * noise["plain"] < noise["two independent"] < 0.8 * noise["plain"]


def test_a_trained_run_loads_with_its_checkpoint_weights_and_buffer(tiny_run):
    """What the diagnostics read a run from (``load_trained``): the loss holds the checkpoint's weights, not a fresh
    initialisation, and the buffer its transitions; ``td_errors.measure`` reads them end to end."""
    from argparse import Namespace

    from omegaconf import OmegaConf

    from torchrl_vdrl.checkpoint import checkpoint_dir, read_state
    from torchrl_vdrl.factories import load_trained

    cfg = OmegaConf.load(tiny_run.dir / "config.yaml")
    loss, actor, buffer = load_trained(cfg, tiny_run.dir, 400)
    saved = read_state(checkpoint_dir(tiny_run.dir) / "step_000000000400")["loss"]
    restored = loss.state_dict()
    assert saved.keys() == restored.keys()
    assert all(torch.equal(restored[key], value) for key, value in saved.items())
    assert len(buffer) == 400 and buffer[torch.arange(400)]["next", "reward"].abs().sum() > 0
    assert actor.spec["action"].shape[-1] == loss.critic.denoiser.action_dim
    figures = load_benchmark("td_errors").measure(cfg, tiny_run.dir, 400, Namespace(seed=0, batch=64, xi=3.0))
    assert all(torch.isfinite(torch.tensor(value)) for value in figures.values()) and figures["sigma"] > 0
    assert figures["pessimism_independent"] > figures["pessimism_shared"] > 0  # trained critics disagree a little
    # Target critics made identical: on shared noise their draws agree (nothing off), independent ones still differ.
    target = loss.target_value_network_params
    for key, value in target.items(True, True):
        value.data[1] = value.data[0]
    twins = load_benchmark("td_errors").selection_pessimism(loss, buffer[torch.arange(64)])
    assert twins["pessimism_shared"] == 0 and twins["pessimism_independent"] > 0.5 * figures["pessimism_independent"]


def test_report_checks_independent_draws_against_eq11s_own_fixed_point_not_q():
    benchmark = load_benchmark("policy_evaluation")
    assert benchmark.operator_fixed_point("bimodal_chain", "default") == 0.0  # shared noise: Q^pi
    assert benchmark.operator_fixed_point("bimodal_chain", "mean") == 0.0
    assert benchmark.operator_fixed_point("bimodal_chain", "lower_mean4") is None  # not eq. 11's operator
    assert benchmark.operator_fixed_point("linear_quadratic", "independent") == 0.0  # a point-mass return
    assert benchmark.operator_fixed_point("linear_quadratic_noisy_policy", "independent") is None
    assert benchmark.operator_fixed_point("self_loop_chain", "independent") == 0.0  # computed: nothing to select
    loop = benchmark.operator_fixed_point("self_loop_chain_noisy_policy", "independent")
    assert loop == pytest.approx(-0.329, abs=3e-3)  # the policy's spread, selected at every step of the loop
    assert benchmark.operator_fixed_point("self_loop_chain_noisy_policy", "independent_beta") == loop  # the sampler's
    assert benchmark.operator_fixed_point("self_loop_chain_noisy_policy", "beta_variance") == 0.0  # shared noise
    assert benchmark.operator_fixed_point("bimodal_chain", "anchored") is None  # eq. 10 with a regression term
    coin = benchmark.operator_fixed_point("bimodal_chain", "independent")
    assert coin == pytest.approx(-0.237, abs=1e-3)  # (0 - 0.99 - 1.715) / 3 of a mean |Q| of 3.80
    assert benchmark.operator_fixed_point("bimodal_chain", "pessimism4") == 0.0  # k scales shared draws' disagreement
    history = [{"step": 100 * (i + 1), "independent": {"relative_bias": b}, "regression": {"relative_bias": 0.001}}
               for i, b in enumerate([-0.10, -0.20, -0.22, -0.23, -0.24, -0.24, -0.25, -0.24])]
    results = [{"mdp": "bimodal_chain", "seed": 0, "tau": 0.1, "history": history, "variants": ["independent"]}]
    tables, checks = benchmark.report(results, ["independent"])
    fixed = [c for c in checks if "against eq. 11's own fixed point" in c]
    assert fixed == [
        "[PASS] bimodal_chain (final): |bias of independent against eq. 11's own fixed point| <= 5%: "
        "-24.00% of mean |Q|, the fixed point -23.73%: -0.27% from it",
        "[PASS] bimodal_chain (settled): |bias of independent against eq. 11's own fixed point| <= 5%: "
        "-24.50% of mean |Q|, the fixed point -23.73%: -0.77% from it",
    ]
    row = next(line for line in tables.splitlines() if line.startswith("| independent |"))
    assert row.endswith("| -0.245 ± 0.000 | -0.237 |")  # settled bias, then the fixed point's
    history[-1]["independent"]["relative_bias"] = 0.0  # at Q^pi: 23.7% above where the equation puts it
    assert [c for c in benchmark.report(results, ["independent"])[1] if "own fixed point" in c][0].startswith(
        "[FAIL] bimodal_chain (final)")
    # on a point-mass return eq. 11's fixed point is Q^pi itself: independent draws are checked against 0 there
    point = [{**results[0], "mdp": "linear_quadratic"}]
    assert [c for c in benchmark.report(point, ["independent"])[1] if "own fixed point" in c] == [
        "[PASS] linear_quadratic (final): |bias of independent against eq. 11's own fixed point| <= 5%: "
        "+0.00% of mean |Q|, the fixed point +0.00%: +0.00% from it",
        "[FAIL] linear_quadratic (settled): |bias of independent against eq. 11's own fixed point| <= 5%: "
        "-12.50% of mean |Q|, the fixed point +0.00%: -12.50% from it",  # the last quarter: -0.25, 0
    ]
