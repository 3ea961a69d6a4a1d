"""The known-Q MDPs (closed forms checked against their own Bellman equations) and fast policy-evaluation
checks of the diffusion critic on them."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_vdrl.known_q import MDPS, BimodalChain, LinearQuadraticMDP, PolicyEvaluation, SelfLoopChain, _curvature_ratio


@pytest.mark.parametrize("name", list(MDPS))
def test_closed_form_q_satisfies_the_bellman_equation(name):
    mdp = MDPS[name]()
    data = mdp.sample(512, torch.Generator().manual_seed(0))
    next_td = data["next"].clone()
    next_action = mdp.policy()(next_td)["action"]
    alive = (~data["next", "terminated"]).squeeze(-1)
    reward = data["next", "reward"]
    if isinstance(mdp, BimodalChain):  # a reward holds one toss of the coin: check the atoms of the return
        atoms = mdp.return_atoms(data["observation"], data["action"])
        next_atoms = mdp.return_atoms(data["next", "observation"], next_action)
        assert (atoms[~alive] - reward[~alive]).abs().min(-1).values.max() < 1e-5  # the last reward is an atom
        torch.testing.assert_close(atoms[alive], reward[alive] + mdp.gamma * next_atoms[alive])
    else:  # Q(s, a) = r + gamma E_{a' ~ pi} Q(s', a'): the expectation by Monte Carlo for a stochastic policy
        draws = 4000 if mdp.policy_std > 0 else 1
        next_obs = data["next", "observation"].expand(draws, *data["next", "observation"].shape)
        next_actions = mdp.policy()(TensorDict(observation=next_obs, batch_size=next_obs.shape[:-1]))["action"]
        next_q = mdp.q(next_obs.reshape(-1, next_obs.shape[-1]), next_actions.reshape(-1, mdp.action_dim))
        q = mdp.q(data["observation"], data["action"])
        target = reward.squeeze(-1) + mdp.gamma * alive * next_q.view(draws, -1).mean(0)
        torch.testing.assert_close(q, target, rtol=1e-5, atol=2e-2 if draws > 1 else 1e-4)


@pytest.mark.parametrize("name, low", [("bimodal_chain", 0.5), ("rare_loss_chain", 0.1)])
def test_coin_chains_pay_the_lower_atom_with_its_probability_and_q_is_the_weighted_mean(name, low):
    mdp = MDPS[name]()
    data = mdp.sample(20_000, torch.Generator().manual_seed(1))
    last = data["next", "terminated"].squeeze(-1)
    atoms = mdp.return_atoms(data["observation"][last], data["action"][last])
    paid_low = (data["next", "reward"][last].squeeze(-1) - atoms[:, 0]).abs() < 1e-5
    assert abs(paid_low.float().mean().item() - low) < 0.02  # ~6 600 tosses: 4 standard errors at p = 0.1
    q = mdp.q(data["observation"], data["action"])
    all_atoms = mdp.return_atoms(data["observation"], data["action"])
    torch.testing.assert_close(q, low * all_atoms[:, 0] + (1 - low) * all_atoms[:, 1])
    if low != 0.5:  # the skew: the mean lies below the median (the upper atom) by 2 c p
        torch.testing.assert_close(all_atoms[:, 1] - q, 2 * mdp.c * low * mdp.gamma ** (mdp._split(data["observation"])[0] - 1).float())
    with pytest.raises(ValueError, match="low_probability must lie in \\(0, 1\\), got 1.0"):
        BimodalChain(low_probability=1.0)


@pytest.mark.parametrize("name", list(MDPS))
def test_action_gradient_is_the_derivative_of_q(name):
    mdp = MDPS[name]()
    observation, action = mdp.grid()
    action = action.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(mdp.q(observation, action).sum(), action)
    torch.testing.assert_close(mdp.dq_da(observation, action.detach()), grad, rtol=1e-4, atol=1e-4)


def test_self_loop_value_is_one_over_one_minus_gamma():
    mdp = SelfLoopChain(num_states=5, gamma=0.9)
    loop = torch.ones(1, 1)
    assert mdp.q(loop, torch.zeros(1, 1)).item() == pytest.approx(1 + 0.9 * 10.0)
    lq = LinearQuadraticMDP()
    assert lq.q(torch.tensor([[0.0, 0.0, 1.0]]), torch.zeros(1, 1)).item() == 0.0  # the origin costs nothing


PREVIOUS = {"denoiser": {"location_head": False}, "loss": {"coupling": "independent"}}  # before issue #10


@pytest.mark.parametrize(
    "mdp, previous_below",
    [(SelfLoopChain(num_states=5, gamma=0.9), -0.10), (LinearQuadraticMDP(horizon=5, gamma=0.9), -0.25)],
    ids=["self_loop_chain", "linear_quadratic"],
)
def test_sampled_mean_estimates_the_value_it_is_trained_on(mdp, previous_below):
    """400 critic-only updates on identical batches: the default critic's mean is within 7% of the true Q on
    the grid (the regression critic: within ~2-7% here); without the location head and with independent draws
    (the code before issue #10) the estimates still sit 10-40% below."""
    run = PolicyEvaluation(mdp, {"default": {}, "previous": PREVIOUS}, num_cells=(64, 64), lr=1e-3, tau=0.1,
                           batch_size=128, seed=0)
    final = run.run(400, 400)[-1]
    assert abs(final["default"]["relative_bias"]) < 0.07
    assert final["previous"]["relative_bias"] < previous_below


@pytest.mark.parametrize("name", sorted(MDPS))
def test_curvature_ratio_is_one_for_the_true_q_and_scales_with_the_concavity(name):
    mdp = MDPS[name]()
    observation, action = mdp.grid()
    assert _curvature_ratio(mdp.q, mdp, observation, action) == pytest.approx(1.0, abs=1e-3)
    doubled = lambda o, a: 2 * mdp.q(o, a) + o.sum(-1)  # twice the curvature; a term without a adds none
    assert _curvature_ratio(doubled, mdp, observation, action) == pytest.approx(2.0, abs=2e-3)


def test_diffusion_curvature_uses_common_random_numbers():
    """The untrained critic samples N(0, 1) around the normaliser's mean whatever the action (zero-initialised
    output layers): on the same chain noise at a - h, a, a + h its second difference is exactly 0, where fresh
    noise per call would give ~spread / h^2 = 100x the true curvature. One update makes it depend on a."""
    run = PolicyEvaluation(SelfLoopChain(num_states=4), {"vdrl": {}}, num_cells=(16, 16), batch_size=32, seed=0)
    assert run.measure()["vdrl"]["curvature"] == 0.0
    run.run(20, 20)
    assert run.measure()["vdrl"]["curvature"] != 0.0


def test_mean_pessimism_is_the_min_over_the_critics_of_their_sample_means():
    """Untrained critics all sample the same law around the normaliser's mean (zero-initialised output layers). With
    independent draws eq. 11's min of one draw each sits sigma / sqrt(pi) below the mean (sigma the sample spread), and the min of the critics'
    16-draw means a quarter of that (their noise falls as 1 / sqrt(16)); on shared chain noise both are exactly 0."""
    variants = {"shared": {}, "independent": {"loss": {"coupling": "independent"}}}
    figures = PolicyEvaluation(SelfLoopChain(num_states=4), variants, num_cells=(16, 16), batch_size=32, seed=0,
                               num_samples=16).measure()
    assert figures["shared"]["pessimism"] == figures["shared"]["mean_pessimism"] == 0.0
    independent = figures["independent"]
    assert independent["pessimism"] == pytest.approx(-independent["spread"] / torch.pi**0.5, rel=0.1)
    assert independent["mean_pessimism"] / independent["pessimism"] == pytest.approx(0.25, abs=0.06)


def test_supervised_control_fits_the_true_q_on_the_same_batches():
    """The control regresses the true Q of each batch: its error falls far below its untrained error (which is
    about mean |Q|), and it is scored with the critics' own figures; it is a name the variants cannot take."""
    run = PolicyEvaluation(LinearQuadraticMDP(), {}, num_cells=(64, 64), batch_size=128, seed=0, lr=3e-3)
    before = run.measure()["supervised"]
    assert sorted(before) == ["bias", "curvature", "grad_error", "mae", "relative_bias"]
    run.run(600, 600)
    after = run.measure()["supervised"]
    assert after["mae"] < 0.1 * before["mae"]
    assert abs(after["relative_bias"]) < 0.03
    with pytest.raises(ValueError, match="'supervised' names a baseline"):
        PolicyEvaluation(LinearQuadraticMDP(), {"supervised": {}})


def test_a_variant_can_take_its_own_learning_rate():
    """``"lr"`` in a variant sets that diffusion critic's Adam rate only: the baselines and the other variants keep the
    run's, and the key does not reach the loss's constructor."""
    run = PolicyEvaluation(SelfLoopChain(num_states=4), {"slow": {}, "fast": {"lr": 1e-2}}, num_cells=(16, 16),
                           batch_size=32, lr=1e-4)
    rates = {name: trained.optimizer.param_groups[0]["lr"] for name, trained in run.diffusion.items()}
    assert rates == {"slow": 1e-4, "fast": 1e-2}
    assert run.regression.optimizer.param_groups[0]["lr"] == 1e-4


def test_clipped_target_prices_a_rare_loss_at_the_huber_location_not_the_mean():
    """One terminal step paying x_hi, or x_hi - 10 with probability 0.1 (no bootstrap): the mean is x_hi - 1, the Huber
    location at b = 1 x_hi - 0.11. A critic clipping its targets to +-1 around its own chain lands on the latter, 0.89
    above Q (0.85 / 0.77 measured at 400 updates, seeds 0 / 1), where the regression critic on the same batches is
    within 0.15 of Q: the bounded loss weighs the rare loss at a tenth of its size (docs/results.md, fifteenth session)."""
    mdp = BimodalChain(horizon=1, gap=5.0, low_probability=0.1)
    clipped = {"loss": {"target_clip": 1.0, "target_clip_centre": "chain"}}
    run = PolicyEvaluation(mdp, {"clipped": clipped}, num_cells=(64, 64), lr=1e-3, tau=0.1, batch_size=128, seed=0,
                           num_samples=32)
    final = run.run(400, 400)[-1]
    assert 0.6 < final["clipped"]["bias"] < 1.1
    assert abs(final["regression"]["bias"]) < 0.3


def test_eq11_fixed_point_with_independent_draws_is_the_coin_chains_risk_averse_law():
    """The min of two independent fair coins is the low one with probability 3/4, of two such draws 15/16: from
    k steps to go the fixed point lies gamma^(k-1) c E[X_k] below Q^pi, E[X_2] = -1/2, E[X_3] = -7/8 (k = 1 does
    not bootstrap). One draw, k = 0 (the mean) leave Q^pi."""
    mdp = BimodalChain()
    observation, action = mdp.grid()
    steps = mdp._split(observation)[0]
    gap = mdp.independent_selection_q(observation, action) - mdp.q(observation, action)
    expected = torch.tensor([0.0, -0.5, -7 / 8])[steps - 1] * mdp.c * mdp.gamma ** (steps - 1).float()
    torch.testing.assert_close(gap, expected, atol=1e-5, rtol=0)
    for kwargs in ({"num_critics": 1}, {"pessimism": 0.0}):
        torch.testing.assert_close(mdp.independent_selection_q(observation, action, **kwargs), mdp.q(observation, action))
    with pytest.raises(ValueError, match="num_critics must be an integer >= 1, got 0"):
        mdp.independent_selection_q(observation, action, num_critics=0)
    with pytest.raises(ValueError, match="pessimism must be a finite number >= 0, got -1"):
        mdp.independent_selection_q(observation, action, pessimism=-1)


def test_eq11_fixed_point_on_the_self_loop_chain_matches_the_operator_applied_to_sampled_returns():
    """The population dynamics against eq. 11's operator run on sampled returns, as a tree: a draw of the selection
    S_m made at state m is r(m, a') + gamma sel(N fresh draws of S_(m + 1)), 12 levels deep (gamma^12 of the rest
    left at Q^pi: 1e-4 here), N = 2, k = 1.5, a short chain with a wide policy. Its Monte-Carlo mean has a standard
    error the test measures; the fixed point must lie within 4 of them, and 20 of them below Q^pi."""
    mdp = SelfLoopChain(num_states=4, gamma=0.5, policy_std=0.8)
    g = torch.Generator().manual_seed(0)
    n, depth, pessimism = 2_000, 12, 1.5

    def reward(state: int, shape: tuple[int, ...]) -> torch.Tensor:
        a = mdp.policy_std * torch.randn(*shape, generator=g, dtype=torch.float64)
        return (state + 1) / mdp.n - 0.5 * a.square()

    means, errors = {}, {}
    for root in range(1, mdp.n):  # the states a transition bootstraps from
        states = [min(root + level, mdp.n - 1) for level in range(depth + 1)]
        draws = reward(states[-1], (2**depth, n)) + mdp.gamma * mdp.values[min(states[-1] + 1, mdp.n - 1)]
        for level in range(depth - 1, -1, -1):
            pairs = draws.view(2**level, 2, n)
            mean = pairs.mean(1)
            draws = reward(states[level], (2**level, n)) + mdp.gamma * (mean - pessimism * (mean - pairs.min(1).values))
        means[root], errors[root] = draws.mean(), draws.std() / n**0.5
    observation, action = mdp.grid()
    following = (mdp._index(observation) + 1).clamp_max(mdp.n - 1).tolist()
    q = mdp.q(observation, action).double()
    sampled = q - mdp.gamma * torch.stack([mdp.values[m] - means[m] for m in following])
    tolerance = 4 * mdp.gamma * torch.stack([errors[m] for m in following])
    exact = mdp.independent_selection_q(observation, action, num_critics=2, pessimism=pessimism).double()
    assert ((exact - sampled).abs() <= tolerance).all(), (exact - sampled).abs().max()
    assert ((q - exact) > 5 * tolerance).all()  # far from Q^pi: the check above is not trivially met


def test_eq11_fixed_point_on_the_self_loop_chain_is_below_q_pi_by_the_policys_spread():
    """Under the benchmark's Gaussian policy (std 0.5) the min of two draws takes p off every target and the loop
    compounds it: the fixed point a third of mean |Q| below Q^pi, the same within 0.5% from seed to seed. A
    deterministic policy (a point return), one draw, or k = 0 leave Q^pi."""
    mdp = MDPS["self_loop_chain_noisy_policy"]()
    observation, action = mdp.grid()
    q = mdp.q(observation, action)
    biases = [((mdp.independent_selection_q(observation, action, seed=seed) - q).mean() / q.abs().mean()).item()
              for seed in (0, 1)]
    assert -0.35 < biases[0] < -0.30 and abs(biases[0] - biases[1]) < 0.005, biases
    for kwargs in ({"num_critics": 1}, {"pessimism": 0.0}):
        torch.testing.assert_close(mdp.independent_selection_q(observation, action, particles=1024, **kwargs), q)
    point = MDPS["self_loop_chain"]()
    torch.testing.assert_close(point.independent_selection_q(observation, action, particles=1024),
                               point.q(observation, action))
    with pytest.raises(ValueError, match="num_critics must be an integer >= 1, got 0"):
        mdp.independent_selection_q(observation, action, num_critics=0)


def test_eq11_fixed_point_matches_the_operator_applied_to_sampled_returns():
    """The enumeration against eq. 11's operator run on sampled returns (rare-loss coin, k = 2.5, N = 3): X_k is the
    selection mean - k (mean - min) over N fresh independent draws of X_(k-1), X_1 the coin. Its Monte-Carlo mean
    has a standard error the test measures; the exact Q must lie within 4 of them at every step."""
    mdp = MDPS["rare_loss_chain"]()
    g = torch.Generator().manual_seed(0)

    def sample(steps: int, n: int) -> torch.Tensor:
        if steps == 1:
            return torch.where(torch.rand(n, generator=g) < mdp.low_probability, -1.0, 1.0).double()
        draws = torch.stack([sample(steps - 1, n) for _ in range(3)])
        mean = draws.mean(0)
        return mean - 2.5 * (mean - draws.min(0).values)

    draws = [sample(k, 500_000) for k in range(1, mdp.horizon + 1)]
    means = torch.stack([x.mean() for x in draws])
    standard_errors = torch.stack([x.std() / x.numel() ** 0.5 for x in draws])
    observation, action = mdp.grid()
    steps = mdp._split(observation)[0]
    scale = mdp.c * mdp.gamma ** (steps - 1).double()
    sampled = mdp.q(observation, action).double() + (means[steps - 1] - (1 - 2 * mdp.low_probability)) * scale
    exact = mdp.independent_selection_q(observation, action, num_critics=3, pessimism=2.5).double()
    assert (exact - mdp.q(observation, action)).min() < -5  # far from Q^pi: the check below is not trivially met
    assert ((exact - sampled).abs() <= 4 * standard_errors[steps - 1] * scale + 1e-4).all(), (exact - sampled).abs().max()
