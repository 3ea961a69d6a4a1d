import pytest
import torch
from tensordict import TensorDict

from torchrl_vdrl import SampleSelectionTarget
from torchrl_vdrl.ensemble import ensemble_location, ensemble_sample

from .conftest import make_batch, make_critic, make_deterministic_actor


@pytest.fixture
def setup():
    critics = [make_critic() for _ in range(2)]
    for critic in critics:  # a non-trivial critic: random output layer, spread-out normaliser
        for p in critic.denoiser.body[-1].parameters():
            torch.nn.init.normal_(p, std=0.5)
        critic.normalizer.update_(torch.randn(64, 1) * 10 + 50)
        # the target statistics lag the online ones (as after Polyak averaging): a test can tell which is used
        critic.normalizer.target_loc.sub_(20.0)
        critic.normalizer.target_var.mul_(4.0)
    params = TensorDict.from_modules(*[c.denoiser for c in critics])
    return critics, params, make_deterministic_actor()


def _target(setup, selection, data, seed=1):
    critics, params, actor = setup
    torch.manual_seed(seed)
    out = SampleSelectionTarget(actor, critics[0], selection=selection)(data.clone(), value_params=params)
    return out["value_target"]


def test_min_is_never_above_mean_for_the_same_noise(setup):
    data = make_batch(64)
    low, mean = _target(setup, "min", data), _target(setup, "mean", data)
    assert low.shape == mean.shape == (64, 1)
    assert (low <= mean + 1e-5).all() and (low < mean - 1e-3).any()


def test_min_target_is_reward_plus_discounted_smallest_sample(setup):
    critics, params, actor = setup
    data = make_batch(32)
    target = _target(setup, "min", data, seed=3)
    torch.manual_seed(3)
    next_action = actor(data["next"].clone())["action"]
    samples = ensemble_sample(critics[0], params, data["next", "observation"], next_action, target=True, coupling="shared")[:, 0]
    torch.testing.assert_close(target, data["next", "reward"] + 0.99 * samples.min(0).values)


def test_independent_gives_one_target_per_critic(setup):
    data = make_batch(32)
    independent = _target(setup, "independent", data)
    assert independent.shape == (32, 2, 1)
    torch.testing.assert_close(independent.min(-2).values, _target(setup, "min", data))


def test_terminal_states_do_not_bootstrap_but_truncated_ones_do(setup):
    data = make_batch(32)
    data["next", "terminated"][:16] = True
    data["next", "done"][:] = True  # the second half is truncated, not terminated
    target = _target(setup, "min", data)
    torch.testing.assert_close(target[:16], data["next", "reward"][:16])
    alive = data.clone()
    alive["next", "terminated"][:] = False
    alive["next", "done"][:] = False
    torch.testing.assert_close(target[16:], _target(setup, "min", alive)[16:])


def test_next_action_comes_from_the_given_actor_params(setup):
    critics, params, actor = setup
    data = make_batch(16)
    zero_actor = TensorDict.from_module(actor).apply(torch.zeros_like)
    torch.manual_seed(5)
    target = SampleSelectionTarget(actor, critics[0])(data.clone(), value_params=params, actor_params=zero_actor)
    torch.manual_seed(5)
    samples = ensemble_sample(critics[0], params, data["next", "observation"], torch.zeros(16, 2), target=True, coupling="shared")[:, 0]
    torch.testing.assert_close(target["value_target"], data["next", "reward"] + 0.99 * samples.min(0).values)


def test_target_critics_denormalise_with_the_target_statistics(setup):
    """The regression test of the -1e18 runaway: target weights are de-normalised with the statistics they
    were trained under (the Polyak-averaged ones), unless told otherwise."""
    critics, params, actor = setup
    data = make_batch(16)
    torch.manual_seed(6)
    lagged = SampleSelectionTarget(actor, critics[0])(data.clone(), value_params=params)["value_target"]
    torch.manual_seed(6)
    online = SampleSelectionTarget(actor, critics[0], target_statistics=False)(data.clone(), value_params=params)["value_target"]
    normalizer = critics[0].normalizer
    # the same normalised samples, mapped back with each set of statistics
    raw_lagged = (lagged - data["next", "reward"]) / 0.99
    raw_online = (online - data["next", "reward"]) / 0.99
    torch.testing.assert_close((raw_lagged - normalizer.target_loc) / normalizer.target_scale,
                               (raw_online - normalizer.loc) / normalizer.scale, rtol=1e-4, atol=1e-4)
    assert (raw_lagged - raw_online).abs().mean() > 5


def test_unknown_selection_lists_allowed(setup):
    critics, _, actor = setup
    with pytest.raises(ValueError, match="'max'.*min.*mean.*independent"):
        SampleSelectionTarget(actor, critics[0], selection="max")


def _spread_critics(scale):
    """Two identical untrained critics: each samples about N(50, (0.8 scale)^2) (see test_critic)."""
    critic = make_critic()
    critic.normalizer.update_(torch.tensor([[50.0 - scale], [50.0 + scale]]))
    params = TensorDict.from_modules(critic.denoiser, critic.denoiser)
    return critic, params


@pytest.mark.parametrize("coupling", ["shared", "independent"])
def test_pessimism_of_the_min_follows_the_spread_only_for_independent_draws(coupling):
    """E[min] - E[mean] of eq. 11's target over two critics with the same distribution: about -0.56 of the
    samples' spread for independent draws (it shrinks with the spread), zero for shared chain noise."""
    data = make_batch(4000)
    data["next", "reward"].zero_()
    gaps = []
    for scale in (10.0, 2.0):
        critic, params = _spread_critics(scale)
        target = SampleSelectionTarget(make_deterministic_actor(), critic, coupling=coupling, selection="min")
        mean = SampleSelectionTarget(make_deterministic_actor(), critic, coupling=coupling, selection="mean")
        torch.manual_seed(0)
        low = target(data.clone(), value_params=params)["value_target"]
        torch.manual_seed(0)
        average = mean(data.clone(), value_params=params)["value_target"]
        spread = 0.99 * critic.sample(torch.randn(4000, 3), torch.randn(4000, 2)).std()
        gaps.append(((low - average).mean() / spread).item())
    if coupling == "shared":
        assert gaps == [0.0, 0.0]
    else:
        # two independent draws of one distribution: E[min] = mean - sigma / sqrt(pi) for Gaussians, so the
        # pessimism in return units is proportional to the spread (here 10 and 2)
        for gap in gaps:
            assert gap == pytest.approx(-1 / torch.pi**0.5, abs=0.06)


@pytest.mark.parametrize("pessimism", [0.0, 2.5, 4.0])
def test_pessimism_scales_the_min_about_the_critics_mean_draw_for_draw(setup, pessimism):
    """y's next value is mean - k (mean - min) of the same draws: 0 gives selection='mean', 1 eq. 11's min."""
    critics, params, actor = setup
    data = make_batch(64)

    def target(**kwargs):
        torch.manual_seed(5)
        return SampleSelectionTarget(actor, critics[0], **kwargs)(data.clone(), value_params=params)["value_target"]

    low, mean, scaled = target(), target(selection="mean"), target(pessimism=pessimism)
    assert (mean - low).min() >= 0 and (mean - low).max() > 1.0  # the critics disagree: the scale has a lever
    torch.testing.assert_close(scaled, mean - pessimism * (mean - low), rtol=1e-5, atol=1e-4)
    assert target(pessimism=1.0).equal(low)  # the default is eq. 11's min itself


def test_pessimism_scales_the_expected_value_target_on_the_locations_too(setup):
    """The location regression's target (``location_target_key``) takes the same k about the locations' mean."""
    critics, _, actor = setup
    for critic in critics:  # locations that differ between the critics (they start at zero)
        torch.nn.init.normal_(critic.denoiser.location_net[-1].weight, std=0.5)
    params = TensorDict.from_modules(*[c.denoiser for c in critics])
    data = make_batch(16)
    out = SampleSelectionTarget(actor, critics[0], pessimism=4.0, location_target_key="location_target")(
        data.clone(), value_params=params)
    next_action = actor(data["next"].clone())["action"]
    location = ensemble_location(critics[0], params, data["next", "observation"], next_action, target=True)
    mean = location.mean(0)
    expected = data["next", "reward"] + 0.99 * (mean - 4.0 * (mean - location.min(0).values))
    torch.testing.assert_close(out["location_target"], expected)
    assert (location.max(0).values - location.min(0).values).min() > 1e-3  # the critics' locations differ


@pytest.mark.parametrize("coupling", ["shared", "independent"])
def test_pessimism_scales_only_the_critics_disagreement_with_shared_noise(coupling):
    """Two critics with one law: with shared chain noise their samples agree, so no k takes anything off the target;
    with independent draws k multiplies the min's ~0.56 sigma."""
    critic, params = _spread_critics(10.0)
    data = make_batch(4000)
    data["next", "reward"].zero_()
    gaps = {}
    for k in (1.0, 3.0):
        target = SampleSelectionTarget(make_deterministic_actor(), critic, coupling=coupling, pessimism=k)
        mean = SampleSelectionTarget(make_deterministic_actor(), critic, coupling=coupling, selection="mean")
        torch.manual_seed(0)
        low = target(data.clone(), value_params=params)["value_target"]
        torch.manual_seed(0)
        gaps[k] = (mean(data.clone(), value_params=params)["value_target"] - low).mean().item()
    if coupling == "shared":
        assert gaps == {1.0: 0.0, 3.0: 0.0}
    else:
        assert gaps[1.0] > 2.0 and gaps[3.0] == pytest.approx(3 * gaps[1.0], rel=1e-4)


@pytest.mark.parametrize("kwargs, match", [
    ({"pessimism": -0.5}, "pessimism must be a finite number >= 0, got -0.5"),
    ({"pessimism": float("nan")}, "pessimism must be a finite number >= 0, got nan"),
    ({"pessimism": True}, "pessimism must be a finite number >= 0, got True"),
    ({"pessimism": float("inf")}, "pessimism must be a finite number >= 0, got inf"),
    ({"pessimism": 2.0, "selection": "mean"}, "pessimism=2.0 scales eq. 11's min and needs selection='min', got 'mean'"),
])
def test_bad_pessimism_is_refused_with_what_is_allowed(setup, kwargs, match):
    critics, _, actor = setup
    with pytest.raises(ValueError, match=match):
        SampleSelectionTarget(actor, critics[0], **kwargs)


def test_shared_noise_gives_each_member_its_own_exact_draw():
    """Coupling changes the joint law only: member i's shared-noise sample is critic i's own chain on that noise."""
    critics = [make_critic() for _ in range(2)]
    for critic in critics:
        torch.nn.init.normal_(critic.denoiser.body[-1].weight, std=0.5)
    critics[1].normalizer.load_state_dict(critics[0].normalizer.state_dict())
    params = TensorDict.from_modules(*[c.denoiser for c in critics])
    obs, act = torch.randn(8, 3), torch.randn(8, 2)
    torch.manual_seed(4)
    shared = ensemble_sample(critics[0], params, obs, act, 2, coupling="shared")
    torch.manual_seed(4)
    noise = torch.randn(1, critics[0].num_steps, 2, 8, 1)[0]
    for i, critic in enumerate(critics):
        torch.testing.assert_close(shared[i], critic.sample(obs, act, 2, noise=noise), rtol=1e-5, atol=1e-4)
    assert not torch.allclose(shared[0], shared[1])
    with pytest.raises(ValueError, match="'paired'.*shared.*independent"):
        ensemble_sample(critics[0], params, obs, act, coupling="paired")


def test_target_samples_average_each_critics_draws_before_the_selection(setup):
    # The mean of K draws per target critic, then eq. 11's min: on the same networks the target keeps its mean,
    # its noise across calls falls by ~sqrt(K), and with K draws it is exactly the min over critics of their K-means.
    critics, params, actor = setup
    data = make_batch(64)

    def target(num_samples, seed):
        torch.manual_seed(seed)
        module = SampleSelectionTarget(actor, critics[0], selection="mean", num_samples=num_samples)
        return module(data.clone(), value_params=params)["value_target"]

    one = torch.stack([target(1, seed) for seed in range(40)])
    many = torch.stack([target(16, seed) for seed in range(40)])
    assert many.std(0).mean() < 0.4 * one.std(0).mean()  # 1 / sqrt(16) = 0.25 expected
    standard_error = one.std(0) / 40**0.5  # per element, of the 40-call mean of single draws
    assert ((many.mean(0) - one.mean(0)).abs() < 4 * standard_error).all()

    torch.manual_seed(5)
    module = SampleSelectionTarget(actor, critics[0], selection="min", num_samples=4)
    got = module(data.clone(), value_params=params)["value_target"]
    torch.manual_seed(5)
    next_action = actor(data["next"].clone())["action"]
    samples = ensemble_sample(critics[0], params, data["next", "observation"], next_action, 4, target=True, coupling="shared")
    torch.testing.assert_close(got, data["next", "reward"] + 0.99 * samples.mean(1).min(0).values)
    with pytest.raises(ValueError, match="num_samples"):
        SampleSelectionTarget(actor, critics[0], num_samples=0)


def test_lower_mean_bootstraps_from_one_fresh_draw_of_the_critic_whose_mean_is_lower(setup):
    """DSAC-T's twin selection: draw 0 of the critic whose mean over draws 1..K is lower, the draws coupled."""
    critics, params, actor = setup
    data = make_batch(64)
    torch.manual_seed(7)
    got = SampleSelectionTarget(actor, critics[0], selection="lower_mean", num_samples=4)(data.clone(), value_params=params)
    torch.manual_seed(7)
    next_action = actor(data["next"].clone())["action"]
    draws = ensemble_sample(critics[0], params, data["next", "observation"], next_action, 5, target=True, coupling="shared")
    lower = draws[:, 1:].mean(1).argmin(0)  # [64, 1]
    assert 0 < lower.float().mean() < 1  # each critic is the lower one somewhere
    chosen = torch.where(lower == 0, draws[0, 0], draws[1, 0])
    torch.testing.assert_close(got["value_target"], data["next", "reward"] + 0.99 * chosen)
    with pytest.raises(ValueError, match="num_samples=1, allowed: 2 or more"):
        SampleSelectionTarget(actor, critics[0], selection="lower_mean")


def test_lower_mean_takes_the_critics_disagreement_off_the_target_not_the_crossings_of_their_draws(setup):
    """Over many calls the target's mean is the lower critic's mean, where eq. 11's min of single draws sits lower
    still: it also takes the lower of two coupled draws wherever the critics' chains cross. And it keeps a single
    draw's spread."""
    critics, params, actor = setup
    data = make_batch(256)
    data["next", "reward"].zero_()
    calls = 100

    def targets(selection, num_samples):
        module = SampleSelectionTarget(actor, critics[0], selection=selection, num_samples=num_samples)
        torch.manual_seed(11)
        with torch.no_grad():
            return torch.stack([module(data.clone(), value_params=params)["value_target"] for _ in range(calls)])

    def standard_error(values):  # of the mean over calls and states, from the spread over calls at each state
        return (values.var(0).mean() / values[0].numel() / calls) ** 0.5

    torch.manual_seed(12)
    with torch.no_grad():
        next_action = actor(data["next"].clone())["action"]
        draws = 0.99 * ensemble_sample(critics[0], params, data["next", "observation"], next_action, 1000, target=True,
                                       coupling="shared")
    lower_of_means, mean_of_min = draws.mean(1).min(0).values.mean(), draws.min(0).values.mean()
    lower_mean, sample_min, single = targets("lower_mean", 8), targets("min", 1), targets("mean", 1)
    errors = standard_error(lower_mean), standard_error(sample_min)
    assert lower_of_means - mean_of_min > 4 * sum(errors)  # the crossings' share is measurable here
    assert (lower_mean.mean() - lower_of_means).abs() < 4 * errors[0]
    assert (sample_min.mean() - mean_of_min).abs() < 4 * errors[1]
    assert lower_mean.std(0).mean() > 0.8 * single.std(0).mean()  # no narrower than one draw of a critic
