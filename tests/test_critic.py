import pytest
import torch
from tensordict import TensorDict

from torchrl_vdrl import DenoisingMLP, DiffusionCritic, NoiseSchedule, ReturnNormalizer
from torchrl_vdrl.ensemble import ensemble_denoising_loss

from .conftest import make_critic


def test_shapes_and_forward():
    critic = make_critic()
    td = critic(TensorDict(observation=torch.randn(4, 5, 3), action=torch.randn(4, 5, 2), batch_size=[4, 5]))
    assert td["return_sample"].shape == (4, 5, 1)
    assert critic.sample(torch.randn(4, 3), torch.randn(4, 2), num_samples=6).shape == (6, 4, 1)
    assert critic.denoising_loss(torch.randn(4, 3), torch.randn(4, 2), torch.randn(4, 1)).shape == (4,)


def test_sample_is_differentiable_in_action():
    critic = make_critic()
    for p in critic.denoiser.body[-1].parameters():  # leave the zero initialisation: make Z depend on a
        torch.nn.init.normal_(p, std=0.1)
    action = torch.randn(4, 2, requires_grad=True)
    critic.sample(torch.randn(4, 3), action, 3).sum().backward()
    assert action.grad is not None and action.grad.abs().sum() > 0


def test_untrained_critic_samples_standard_normal_around_running_mean():
    critic = make_critic()
    critic.normalizer.update_(torch.tensor([[90.0], [110.0]]))  # loc 100, scale 10
    z = critic.sample(torch.randn(4000, 3), torch.randn(4000, 2))
    assert z.mean().item() == pytest.approx(100, abs=1.0)
    # DDPM's reverse variance beta-tilde is exact for a point mass, not for N(0, 1): with T = 10 the chain
    # under-disperses a standard normal by ~20%. Never over-dispersed: that is what keeps bootstrapping stable.
    assert 7.0 < z.std().item() < 10.0


@pytest.mark.parametrize("prior_std", [0.1, 0.3, 1.0])
def test_prior_term_is_the_exact_noise_prediction_and_x0_of_gaussian_data(prior_std):
    """For x_0 ~ N(0, s^2), E[eps | x_t] and E[x_0 | x_t] are linear in x_t: their slopes, regressed on draws of the
    forward process, are the prior's k_t (the untrained noise prediction) and w_t (the weight of x_t in its x_0)."""
    critic = DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10), prior_std=prior_std)
    torch.manual_seed(0)
    ab = critic.schedule.alphas_cumprod
    x0 = prior_std * torch.randn(1_000_000, 1)
    eps = torch.randn_like(x0)
    for t in range(critic.num_steps):
        x_t = ab[t].sqrt() * x0 + (1 - ab[t]).sqrt() * eps
        slope_eps = (eps * x_t).sum() / x_t.square().sum()
        slope_x0 = (x0 * x_t).sum() / x_t.square().sum()
        assert critic.prior_slope[t].item() == pytest.approx(slope_eps.item(), rel=0.02, abs=4e-3)
        assert critic.x0_weights[t] == pytest.approx(slope_x0.item(), rel=0.02, abs=4e-3)
        zero = torch.zeros_like(x_t)  # an untrained residual
        noise_prediction = critic.noise_prediction(x_t, torch.full((len(x_t), 1), t), zero)
        torch.testing.assert_close(noise_prediction, critic.prior_slope[t] * x_t)


def test_untrained_critic_with_a_narrow_prior_samples_a_narrow_law():
    """prior_std = s: an untrained critic's samples spread by about s target standard deviations (the 10-step chain
    under-disperses any Gaussian law: 0.84 of N(0, 1)'s width, ~0.5 of N(0, 0.1^2)'s), centred as the default's."""
    widths = {}
    for prior_std in (1.0, 0.3, 0.1):
        critic = DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10), prior_std=prior_std)
        critic.normalizer.update_(torch.tensor([[90.0], [110.0]]))  # loc 100, scale 10
        torch.manual_seed(1)
        z = critic.sample(torch.randn(8000, 3), torch.randn(8000, 2))
        assert z.mean().item() == pytest.approx(100, abs=0.3)
        widths[prior_std] = z.std().item() / 10
    assert 0.75 < widths[1.0] < 0.9
    assert 0.4 * 0.3 < widths[0.3] < 0.3 and 0.3 * 0.1 < widths[0.1] < 0.1
    assert widths[0.1] < 0.1 * widths[1.0] < widths[0.3]


@pytest.mark.parametrize("prior_std", [0, -1.0, float("nan"), float("inf"), True, "0.1"])
def test_bad_prior_std_names_the_value(prior_std):
    with pytest.raises(ValueError, match="prior_std must be a finite number > 0"):
        DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10), prior_std=prior_std)


def test_narrow_prior_needs_a_constant_reverse_variance():
    with pytest.raises(ValueError, match="prior_std=0.1 needs a reverse variance that is a constant per step, not 'tweedie'"):
        DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10, reverse_variance="tweedie"), prior_std=0.1)
    DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10, reverse_variance="beta"), prior_std=0.1)  # accepted


def test_location_head_shifts_the_samples_and_centres_the_loss():
    """With m(s, a) = c everywhere, a sample is the location-free chain's sample plus c (normalised units),
    and eq. 10 sees y - c: the same loss as the location-free critic on targets shifted by -c scale."""
    torch.manual_seed(0)
    with_head = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(10))
    without = DiffusionCritic(DenoisingMLP(3, 2, (16, 16), location_head=False), NoiseSchedule(10))
    without.load_state_dict({k: v for k, v in with_head.state_dict().items() if "location_net" not in k})
    torch.nn.init.normal_(with_head.denoiser.body[-1].weight, std=0.5)
    without.denoiser.body[-1].weight.data.copy_(with_head.denoiser.body[-1].weight)
    for critic in (with_head, without):
        critic.normalizer.update_(torch.tensor([[90.0], [110.0]]))  # loc 100, scale 10
    torch.nn.init.constant_(with_head.denoiser.location_net[-1].bias, 2.0)
    obs, act, noise = torch.randn(6, 3), torch.randn(6, 2), torch.randn(10, 3, 6, 1)
    torch.testing.assert_close(with_head.sample(obs, act, 3, noise=noise), without.sample(obs, act, 3, noise=noise) + 20.0)
    target, t, eps = torch.randn(6, 1) * 10 + 100, torch.randint(0, 10, (6,)), torch.randn(6, 1)
    torch.testing.assert_close(
        with_head.denoising_loss(obs, act, target, t=t, noise=eps, update_normalizer=False),
        without.denoising_loss(obs, act, target - 20.0, t=t, noise=eps, update_normalizer=False),
    )
    with_head.denoising_loss(obs, act, target).sum().backward()
    assert with_head.denoiser.location_net[-1].bias.grad.abs() > 0  # eq. 10 trains the location too
    assert without.denoiser.location(obs, act) is None


@pytest.mark.parametrize("location_init", ["zero", "default"])
def test_location_init_sets_the_locations_start_and_whether_its_hidden_layers_learn_at_once(location_init):
    """"zero": m(s, a) = 0 at start and eq. 10's first gradient reaches only m's output layer (a zero layer
    passes none back); "default": m starts non-zero and the first gradient reaches every layer of m. The
    residual net starts at zero output either way (the prior of critic.py), and a reset keeps the choice."""
    torch.manual_seed(0)
    critic = DiffusionCritic(DenoisingMLP(3, 2, (16, 16), location_init=location_init), NoiseSchedule(10))
    critic.denoiser.reset_parameters()
    obs, act = torch.randn(8, 3), torch.randn(8, 2)
    location = critic.denoiser.location(obs, act)
    assert (location.abs().max() == 0) == (location_init == "zero")
    assert critic.denoiser.body[-1].weight.abs().max() == 0
    critic.denoising_loss(obs, act, torch.randn(8, 1) + 3.0).sum().backward()
    head = critic.denoiser.location_net
    assert head[-1].weight.grad.abs().max() > 0
    assert (head[0].weight.grad.abs().max() > 0) == (location_init == "default")
    with pytest.raises(ValueError, match="location_init must be one of .*'zero', 'default'.*got 'normal'"):
        DenoisingMLP(3, 2, location_init="normal")


def test_location_regression_adds_the_locations_squared_error_and_trains_only_the_location():
    """Eq. 10 plus w (y - m(s, a))^2, per element; the added term's gradient reaches the location head and
    nothing else, and w = 0 leaves eq. 10 alone."""
    torch.manual_seed(0)
    plain = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(10))
    torch.nn.init.normal_(plain.denoiser.location_net[-1].weight, std=0.5)  # a location that depends on (s, a)
    plain.normalizer.update_(torch.tensor([[90.0], [110.0]]))  # loc 100, scale 10
    anchored = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(10), location_regression=0.5)
    anchored.load_state_dict(plain.state_dict())
    obs, act = torch.randn(6, 3), torch.randn(6, 2)
    target, t, eps = torch.randn(6, 1) * 10 + 100, torch.randint(0, 10, (6,)), torch.randn(6, 1)
    kwargs = dict(t=t, noise=eps, update_normalizer=False)
    u = (target - 100) / 10 - anchored.denoiser.location(obs, act)
    torch.testing.assert_close(
        anchored.denoising_loss(obs, act, target, **kwargs),
        plain.denoising_loss(obs, act, target, **kwargs) + 0.5 * u.squeeze(-1).square(),
    )
    with_term = anchored.denoising_loss(obs, act, target, **kwargs).sum()
    anchored.location_regression = 0.0
    extra = with_term - anchored.denoising_loss(obs, act, target, **kwargs).sum()
    for name, param in anchored.denoiser.named_parameters():
        (grad,) = torch.autograd.grad(extra, param, retain_graph=True, allow_unused=True)
        moved = grad is not None and grad.abs().sum() > 0
        assert moved == name.startswith("location_net"), name
    with pytest.raises(ValueError, match="location_regression=1.0 needs a denoiser with a location head"):
        DiffusionCritic(DenoisingMLP(3, 2, location_head=False), NoiseSchedule(10), location_regression=1.0)
    with pytest.raises(ValueError, match="location_regression must be >= 0, got -1"):
        DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10), location_regression=-1)


@pytest.mark.parametrize("path", ["critic", "ensemble"])
def test_detach_location_keeps_eq_10_off_the_location_and_leaves_the_values(path):
    """With ``detach_location`` the loss has the same value; eq. 10's gradient no longer reaches the location head
    (only the regression term's does), and the residual net's gradient is unchanged; on the single critic and on
    the batched ensemble path the loss uses."""
    torch.manual_seed(0)
    critics = {}
    for detach in (False, True):
        critic = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(10), location_regression=0.5,
                                 detach_location=detach)
        if detach:
            critic.load_state_dict(critics[False].state_dict())
        else:
            torch.nn.init.normal_(critic.denoiser.location_net[-1].weight, std=0.5)
            torch.nn.init.normal_(critic.denoiser.body[-1].weight, std=0.5)
            critic.normalizer.update_(torch.tensor([[90.0], [110.0]]))
        critics[detach] = critic
    obs, act = torch.randn(6, 3), torch.randn(6, 2)
    target, t, eps = torch.randn(6, 1) * 10 + 100, torch.randint(0, 10, (6,)), torch.randn(6, 1)

    def loss_and_grads(critic, weight):
        critic.location_regression = weight
        if path == "critic":
            loss = critic.denoising_loss(obs, act, target, t=t, noise=eps, update_normalizer=False).sum()
            params = dict(critic.denoiser.named_parameters())
        else:
            stacked = TensorDict.from_module(critic.denoiser).data.expand(1).clone().requires_grad_(True)
            loss = ensemble_denoising_loss(critic, stacked, obs, act, target, t=t.unsqueeze(0), noise=eps.unsqueeze(0)).sum()
            params = {".".join(k): v for k, v in stacked.items(True, True)}
        grads = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
        critic.location_regression = 0.5
        return loss, {k: torch.zeros_like(p) if g is None else g for (k, p), g in zip(params.items(), grads)}

    loss, grads = loss_and_grads(critics[False], 0.5)
    loss_detached, grads_detached = loss_and_grads(critics[True], 0.5)
    torch.testing.assert_close(loss_detached, loss)
    _, eq10_only = loss_and_grads(critics[True], 1e-12)  # (0 would turn the term off, not the detach)
    for name, grad in eq10_only.items():
        if name.startswith("location_net"):
            assert grad.abs().max() < 1e-9, name  # eq. 10 does not reach m(s, a)
            assert grads[name].abs().sum() > 0, name  # it does without the detach
        elif grads[name].abs().sum() > 0:
            torch.testing.assert_close(grads_detached[name], grads[name])  # the residual net learns as before
    with pytest.raises(ValueError, match="detach_location=True needs location_regression > 0"):
        DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10), detach_location=True)


def test_location_regression_makes_the_location_the_conditional_mean():
    """Fitting a two-atom return whose mean depends on s: with the term the location converges to the mean
    (measured: max error 0.037 against 0.069 from eq. 10 alone, which does not identify m), and the samples
    still keep both atoms."""
    torch.manual_seed(0)

    def draw(n):
        s = torch.rand(n, 1) * 2 - 1
        return s, torch.zeros(n, 1), 2 * s + 1.0 * (torch.randint(0, 2, (n, 1)).float() * 2 - 1)

    fitted = {}
    for weight in (0.0, 1.0):
        critic = DiffusionCritic(DenoisingMLP(1, 1, (64, 64)), NoiseSchedule(10), location_regression=weight,
                                 normalizer=ReturnNormalizer(enabled=False))
        optimizer = torch.optim.Adam(critic.parameters(), 2e-3)
        for _ in range(600):
            loss = critic.denoising_loss(*draw(256)).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        s = torch.linspace(-0.8, 0.8, 9).unsqueeze(-1)
        with torch.no_grad():
            fitted[weight] = (critic.denoiser.location(s, torch.zeros_like(s)) - 2 * s).abs().max().item()
            z = critic.sample(torch.full((2000, 1), 0.5), torch.zeros(2000, 1))[0].squeeze(-1)
        if weight:
            assert ((z - 0.0).abs() < 0.4).float().mean() > 0.3 and ((z - 2.0).abs() < 0.4).float().mean() > 0.3
    assert fitted[1.0] < 0.05 and fitted[1.0] < fitted[0.0], fitted


def test_normalizer_pools_batches_exactly_during_warm_up():
    norm = ReturnNormalizer(momentum=0.01)
    a, b = torch.randn(64, 1) * 3 + 7, torch.randn(64, 1) * 0.5 - 2
    norm.update_(a)
    norm.update_(b)
    both = torch.cat([a, b])
    torch.testing.assert_close(norm.loc, both.mean())
    torch.testing.assert_close(norm.var, both.var(correction=0))
    torch.testing.assert_close(norm.denormalize(norm.normalize(both)), both)


def test_disabled_normalizer_is_identity():
    norm = ReturnNormalizer(enabled=False)
    norm.update_(torch.full((8, 1), 1000.0))
    x = torch.randn(5)
    assert torch.equal(norm.normalize(x), x) and torch.equal(norm.denormalize(x), x)


def test_fits_bimodal_conditional_distribution_at_scale_500():
    """Two modes 200 apart around ~500, each shifted by the state: a Gaussian critic puts ~45% of its
    mass between the modes; the diffusion critic must put almost none there."""
    critic = DiffusionCritic(DenoisingMLP(1, 1, (128, 128)), NoiseSchedule(10))
    optimizer = torch.optim.Adam(critic.parameters(), 2e-3)

    def draw(n):
        s, a = torch.rand(n, 1) * 2 - 1, torch.rand(n, 1) * 2 - 1
        mode = torch.randint(0, 2, (n, 1)).float() * 2 - 1
        return s, a, 500 + 100 * mode + 20 * s + 5 * torch.randn(n, 1)

    for _ in range(2000):
        loss = critic.denoising_loss(*draw(256)).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        for s_value in (-0.5, 0.5):
            z = critic.sample(torch.full((2000, 1), s_value), torch.rand(2000, 1) * 2 - 1)[0].squeeze(-1)
            low, high = 400 + 20 * s_value, 600 + 20 * s_value
            assert ((z - low).abs() < 30).float().mean() > 0.35
            assert ((z - high).abs() < 30).float().mean() > 0.35
            assert ((z > low + 40) & (z < high - 40)).float().mean() < 0.08
            assert z.mean().item() == pytest.approx(500 + 20 * s_value, abs=25)


def test_bad_shapes_name_the_problem():
    critic = make_critic()
    with pytest.raises(ValueError, match="observation_dim=3"):
        critic.sample(torch.randn(4, 5), torch.randn(4, 2))
    with pytest.raises(ValueError, match="action_dim=2"):
        critic.sample(torch.randn(4, 3), torch.randn(4, 1))
    with pytest.raises(ValueError, match="batch shape"):
        critic.sample(torch.randn(4, 3), torch.randn(5, 2))
    with pytest.raises(ValueError, match="target_return"):
        critic.denoising_loss(torch.randn(4, 3), torch.randn(4, 2), torch.randn(4))
    with pytest.raises(ValueError, match="num_samples"):
        critic.sample(torch.randn(4, 3), torch.randn(4, 2), num_samples=0)


def test_target_statistics_are_set_by_the_first_batch_then_left_to_the_target_updater():
    norm = ReturnNormalizer(momentum=0.5)
    norm.update_(torch.full((4, 1), 10.0))
    assert norm.target_loc.item() == norm.loc.item() == 10.0  # the first batch sets both
    norm.update_(torch.full((4, 1), 30.0))
    assert norm.loc.item() == 20.0 and norm.target_loc.item() == 10.0  # later ones move only the online statistics
    assert not norm.loc.requires_grad and norm.statistics["loc"].requires_grad  # a target updater's source, read detached
    assert not list(norm.parameters())  # buffers: no optimiser sees them
    x = torch.randn(5)
    torch.testing.assert_close(norm.denormalize(x, target=True), x * norm.target_scale + norm.target_loc)


def _fitted_spread(reverse_variance: str, sigma: float = 0.3) -> float:
    """Eq. 10 on fixed targets f(s, a) + sigma eps (no bootstrap), a 2x64 critic; its samples' mean std at fresh (s, a)."""
    torch.manual_seed(0)
    critic = DiffusionCritic(
        DenoisingMLP(2, 1, (64, 64), learned_variance=reverse_variance == "learned"),
        NoiseSchedule(10, reverse_variance=reverse_variance),
    )
    optimizer = torch.optim.Adam(critic.parameters(), 1e-3)
    for _ in range(600):
        s, a = torch.rand(256, 2) * 2 - 1, torch.rand(256, 1) * 2 - 1
        y = 3 * s[:, :1] + s[:, 1:] ** 2 - a**2 + sigma * torch.randn(256, 1)
        optimizer.zero_grad()
        critic.denoising_loss(s, a, y).mean().backward()
        optimizer.step()
    with torch.no_grad():
        s, a = torch.rand(256, 2) * 2 - 1, torch.rand(256, 1) * 2 - 1
        return critic.sample(s, a, 64).std(0).mean().item()


def test_beta_and_tweedie_reverse_variances_keep_the_width_of_a_narrow_return_law():
    # A return spread of 0.3 is ~0.17 of the normaliser's scale here: with beta-tilde steps the 10-step chain fits
    # well under it (0.18-0.19 measured), with beta steps close to it (0.31-0.32).
    assert _fitted_spread("posterior") < 0.75 * 0.3
    assert abs(_fitted_spread("beta") - 0.3) < 0.15 * 0.3
    # Var[x_0 | x_t] from the residual's slope: 0.299 measured (the learned second output: 0.333, the fit's own error
    # counted as width).
    assert abs(_fitted_spread("tweedie") - 0.3) < 0.05 * 0.3


class _ExactGaussianDenoiser:
    """The exact outputs for N(0, s^2) data, for ``reverse_chain`` (features carry the step index): the noise residual
    E[eps | x_t] - sqrt(1 - ab_t) x_t and the log-variance offset log Var[x_0 | x_t] - log(1 - ab_t)."""

    def __init__(self, schedule: NoiseSchedule, s: float) -> None:
        self.schedule, self.s2 = schedule, s * s

    def denoise(self, x, features):
        ab = self.schedule.alphas_cumprod[int(features[0, 0].item())].double()
        denominator = ab * self.s2 + 1 - ab
        residual = (1 - ab).sqrt() * x * (1 / denominator - 1)
        offset = torch.full_like(x, torch.log(self.s2 / denominator).item())
        return torch.cat([residual, offset], -1)


@pytest.mark.parametrize("s", [0.05, 0.2, 0.6])
def test_adaptive_variance_chain_reproduces_a_gaussian_law_at_ten_steps(s):
    # With the exact mean and Var[x_0 | x_t] (a second output, or the slope of the exact residual in x_t), ten Gaussian
    # steps are exact for Gaussian data: the width is the law's. DDPM's beta-tilde steps with the same exact mean give
    # 0.28 / 0.66 / 0.80 of it (its last step adds no noise).
    torch.manual_seed(0)
    results = {}
    for variance in ("learned", "tweedie", "posterior"):
        schedule = NoiseSchedule(10, reverse_variance=variance)
        denoiser = DenoisingMLP(3, 2, (8,), learned_variance=variance == "learned")
        critic = DiffusionCritic(denoiser, schedule, clip_denoised=None)
        exact = _ExactGaussianDenoiser(schedule, s)
        if variance != "learned":  # the same mean without the variance output
            exact_mean = exact
            exact = type("Mean", (), {"denoise": lambda self, x, f: exact_mean.denoise(x, f)[..., :1]})()
        noise = torch.randn(schedule.noise_draws, 40_000, 1, dtype=torch.float64)
        steps = torch.arange(10, dtype=torch.float64).view(10, 1, 1)
        z = critic.reverse_chain(exact, torch.zeros(40_000, 1, dtype=torch.float64), steps, noise)
        results[variance] = z.std().item() / s
        assert abs(z.mean().item()) < 0.02 * s + 1e-3
    assert results["learned"] == pytest.approx(1.0, abs=0.02)
    assert results["tweedie"] == pytest.approx(1.0, abs=0.02)
    assert results["posterior"] < 0.85


class _ExactMixtureDenoiser:
    """The exact noise residual E[eps | x_t] - sqrt(1 - ab_t) x_t for a mixture of two Gaussians of width 0.2: 0.7 at
    +0.5 and 0.3 at -1 (mean 0.05, median 0.387), for ``reverse_chain`` (features carry the step index)."""

    weights, means, width = torch.tensor([0.7, 0.3], dtype=torch.float64), torch.tensor([0.5, -1.0], dtype=torch.float64), 0.2

    def __init__(self, schedule: NoiseSchedule) -> None:
        self.schedule = schedule

    def denoise(self, x, features):
        ab = self.schedule.alphas_cumprod[int(features.flatten()[0].item())].double()
        variance = ab * self.width**2 + 1 - ab  # of x_t given the component
        responsibility = (self.weights.log() - (x - ab.sqrt() * self.means) ** 2 / (2 * variance)).softmax(-1)
        x0 = (responsibility * (self.means + ab.sqrt() * self.width**2 * (x - ab.sqrt() * self.means) / variance)).sum(-1, True)
        return (x - ab.sqrt() * x0) / (1 - ab).sqrt() - (1 - ab).sqrt() * x

    def quantile(self, q: float) -> float:
        low, high = -3.0, 3.0
        for _ in range(60):  # bisection on the mixture's distribution function
            middle = (low + high) / 2
            cdf = (self.weights * 0.5 * (1 + torch.erf((middle - self.means) / (self.width * 2**0.5)))).sum().item()
            low, high = (middle, high) if cdf < q else (low, middle)
        return middle


def test_the_deterministic_chain_carries_x_T_quantiles_onto_the_laws_quantiles():
    # actor_value="median" reads the learned law's median as DDIM's chain from x_T = 0: in one dimension the
    # probability-flow map is monotone, so N(0, 1)'s quantiles land on the law's. With the exact denoiser of a skewed
    # mixture, ten cosine steps put x_T = 0 at 0.401 (median 0.387, mean 0.05); DDPM's chain without its noise at 0.453.
    schedule = NoiseSchedule(10)
    critic = DiffusionCritic(DenoisingMLP(3, 2, (8,)), schedule, clip_denoised=None)
    exact = _ExactMixtureDenoiser(schedule)
    steps, condition = torch.arange(10, dtype=torch.float64).view(10, 1, 1), torch.zeros(1, 1, dtype=torch.float64)
    ddim = schedule.deterministic()
    for q, tolerance in ((0.5, 0.03), (0.75, 0.05), (0.25, 0.1)):
        x_T = torch.full((1, 1, 1), 2**0.5 * torch.erfinv(torch.tensor(2 * q - 1.0)).item(), dtype=torch.float64)
        z = critic.reverse_chain(exact, condition, steps, x_T, schedule=ddim).item()
        assert abs(z - exact.quantile(q)) < tolerance, (q, z, exact.quantile(q))
    median = critic.reverse_chain(exact, condition, steps, torch.zeros(1, 1, 1, dtype=torch.float64), schedule=ddim).item()
    assert abs(median - 0.05) > 0.3  # not the mean
    noiseless = critic.reverse_chain(exact, condition, steps, torch.zeros(10, 1, 1, dtype=torch.float64)).item()
    assert abs(median - exact.quantile(0.5)) < 0.5 * abs(noiseless - exact.quantile(0.5))


def test_a_chains_schedule_must_keep_the_critics_betas_and_variance_output():
    critic = DiffusionCritic(DenoisingMLP(3, 2, (8,)), NoiseSchedule(10))
    observation, action = torch.randn(4, 3), torch.randn(4, 2)
    torch.testing.assert_close(  # the critic's own schedule, passed or not, is the same chain
        critic.sample(observation, action, noise=torch.zeros(10, 1, 4, 1), schedule=critic.schedule),
        critic.sample(observation, action, noise=torch.zeros(10, 1, 4, 1)))
    for other in (NoiseSchedule(5, reverse_variance="ddim"), NoiseSchedule(10, "linear", reverse_variance="ddim"),
                  NoiseSchedule(10, reverse_variance="ddim", max_beta=0.95)):
        with pytest.raises(ValueError, match="other betas than the critic's"):
            critic.sample(observation, action, schedule=other)
    with pytest.raises(ValueError, match="reverse_variance='learned' does not fit a critic with reverse_variance='posterior'"):
        critic.sample(observation, action, schedule=NoiseSchedule(10, reverse_variance="learned"))


def test_learned_variance_needs_a_denoiser_with_a_variance_output():
    with pytest.raises(ValueError, match="reverse_variance='learned'.*with a variance output"):
        DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10, reverse_variance="learned"))
    with pytest.raises(ValueError, match="reverse_variance='posterior'.*without a variance output"):
        DiffusionCritic(DenoisingMLP(3, 2, learned_variance=True), NoiseSchedule(10))


@pytest.mark.parametrize("variance", ["learned", "tweedie"])
def test_untrained_adaptive_variance_critic_samples_exactly_standard_normal(variance):
    # At a zero output layer both give N(0, 1) data's Var[x_0 | x_t], so sigma_t^2 = beta_t and the last step is noisy:
    # an untrained critic samples N(0, 1) around the running mean, not the ~0.8 of it that beta-tilde steps give.
    torch.manual_seed(0)
    learned = variance == "learned"
    denoiser = DenoisingMLP(3, 2, (32, 32), learned_variance=learned)
    critic = DiffusionCritic(denoiser, NoiseSchedule(10, reverse_variance=variance))
    critic.normalizer.update_(torch.tensor([[90.0], [110.0]]))  # loc 100, scale 10
    observation, action = torch.randn(12_000, 3), torch.randn(12_000, 2)  # the std's standard error: 0.65%
    z = critic.sample(observation, action)
    assert z.mean().item() == pytest.approx(100, abs=0.3)
    assert z.std().item() == pytest.approx(10.0, rel=0.02)
    if learned:  # a variance output above N(0, 1) data's is capped there in the chain: sigma_t^2 never exceeds beta_t
        torch.nn.init.constant_(critic.denoiser.body[-1].bias[1:], 5.0)
        assert critic.sample(observation, action).std().item() == pytest.approx(10.0, rel=0.02)


def test_learned_variance_term_leaves_the_residual_output_and_the_location_alone():
    """The variance term's gradient: 0.5 (1 - e^2 / v) on the variance output, nothing on the noise residual (whose
    gradient stays eq. 10's) or on the chain's variable u (the location's path)."""
    torch.manual_seed(0)
    critic = DiffusionCritic(DenoisingMLP(3, 2, learned_variance=True), NoiseSchedule(10, reverse_variance="learned"))
    t = torch.randint(0, 10, (64, 1))
    x_t, noise, u = torch.randn(64, 1), torch.randn(64, 1), torch.randn(64, 1, requires_grad=True)
    output = torch.randn(64, 2, requires_grad=True)
    loss = critic.denoising_terms(x_t, t, output, noise, u, u)
    grad_output, grad_u = torch.autograd.grad(loss.sum(), [output, u], allow_unused=True)
    schedule = critic.schedule
    eps = schedule.sqrt_one_minus_alphas_cumprod[t] * x_t + output[:, :1]
    torch.testing.assert_close(grad_output[:, :1], 2 * (eps - noise).detach())
    e = u - critic.clip(schedule.predict_start(x_t, t, eps))
    v = schedule.x0_log_variance(output[:, 1:], t).exp()
    torch.testing.assert_close(grad_output[:, 1:], (0.5 * (1 - e.square() / v)).detach())
    assert grad_u is None or grad_u.abs().max() == 0


def test_tweedie_chain_gradient_in_the_action_matches_finite_differences():
    # The noise scale now depends on the action through the residual's slope (a jvp inside the chain): eq. 13's
    # gradient must carry that term too. Float64, fixed chain noise, central differences.
    torch.manual_seed(0)
    critic = DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(10, reverse_variance="tweedie")).double()
    torch.nn.init.normal_(critic.denoiser.body[-1].weight, std=0.3)
    torch.nn.init.normal_(critic.denoiser.input_layer.weight, std=3.0)  # a residual with a slope in x_t worth measuring
    observation = torch.randn(4, 3, dtype=torch.float64)
    action = torch.randn(4, 2, dtype=torch.float64, requires_grad=True)
    noise = torch.randn(critic.noise_draws, 2, 4, 1, dtype=torch.float64)
    grad = torch.autograd.grad(critic.sample(observation, action, 2, noise=noise).sum(), action)[0]
    numeric = torch.zeros_like(action)
    with torch.no_grad():
        for index in range(action.numel()):
            step = torch.zeros_like(action).view(-1)
            step[index] = 1e-5
            step = step.view_as(action)
            numeric.view(-1)[index] = (
                critic.sample(observation, action + step, 2, noise=noise).sum()
                - critic.sample(observation, action - step, 2, noise=noise).sum()
            ) / 2e-5
    torch.testing.assert_close(grad, numeric, rtol=1e-5, atol=1e-7)
    assert grad.abs().max() > 1e-3


@pytest.mark.parametrize("activation", [torch.nn.Mish, torch.nn.GELU])
def test_denoise_with_slope_is_the_jvp_of_denoise(activation):
    torch.manual_seed(0)
    denoiser = DenoisingMLP(3, 2, (16, 16), activation=activation)
    torch.nn.init.normal_(denoiser.body[-1].weight, std=0.3)
    action = torch.randn(7, 2, requires_grad=True)
    features = denoiser.condition(torch.randn(7, 3), action) + denoiser.time_features(torch.randint(0, 10, (7,)))
    x = torch.randn(7, 1)
    output, slope = denoiser.denoise_with_slope(x, features)
    expected, expected_slope = torch.func.jvp(lambda x_t: denoiser.denoise(x_t, features), (x,), (torch.ones_like(x),))
    torch.testing.assert_close(output, expected)
    torch.testing.assert_close(slope, expected_slope)
    assert slope.abs().max() > 1e-3
    grads = torch.autograd.grad((output + slope.square()).sum(), action, retain_graph=True)  # as eq. 13 needs
    expected_grads = torch.autograd.grad((expected + expected_slope.square()).sum(), action)
    torch.testing.assert_close(grads[0], expected_grads[0], rtol=1e-4, atol=1e-6)


def test_smooth_l1_noise_loss_is_eq_10_below_one_and_linear_beyond():
    torch.manual_seed(0)
    critics = {kind: DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(10), noise_loss=kind)
               for kind in ("l2", "smooth_l1")}
    critics["smooth_l1"].load_state_dict(critics["l2"].state_dict())
    obs, act = torch.randn(64, 3), torch.randn(64, 2)
    target, t, noise = torch.randn(64, 1) * 3, torch.randint(0, 10, (64,)), torch.randn(64, 1)
    losses = {kind: critic.denoising_loss(obs, act, target, t=t, noise=noise, update_normalizer=False)
              for kind, critic in critics.items()}
    error = losses["l2"].sqrt()  # |eps_theta - eps|: eq. 10's term is its square
    assert (error < 1).any() and (error > 2).any()  # both regimes are exercised
    torch.testing.assert_close(losses["smooth_l1"], torch.where(error < 1, error.square(), 2 * error - 1))
    with pytest.raises(ValueError, match="'huber'.*l2.*smooth_l1"):
        DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10), noise_loss="huber")


def test_smooth_l1_location_loss_is_sacs_huber_in_raw_return_units():
    critics = {kind: DiffusionCritic(DenoisingMLP(3, 2, (16, 16)), NoiseSchedule(10), location_regression=0.5,
                                     location_loss=kind) for kind in ("l2", "smooth_l1")}
    for critic in critics.values():
        critic.normalizer.update_(torch.tensor([[30.0], [70.0]]))  # scale 20: one return unit is 0.05 normalised
    error = torch.tensor([[0.01], [0.04], [0.5], [-2.0]])  # raw 0.2, 0.8, 10, -40
    denoising = torch.zeros(4)
    l2, huber = (critics[kind].loss_terms(denoising, error) for kind in ("l2", "smooth_l1"))
    torch.testing.assert_close(l2, 0.5 * error.squeeze(-1).square())
    raw = 20 * error.squeeze(-1).abs()
    torch.testing.assert_close(huber, 0.5 * torch.where(raw < 1, raw.square(), 2 * raw - 1) / 400)
    torch.testing.assert_close(huber[:2], l2[:2])  # below one return unit: the squared error
    with pytest.raises(ValueError, match="location_loss='smooth_l1' needs location_regression > 0"):
        DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10), location_loss="smooth_l1")
    with pytest.raises(ValueError, match="'huber'.*l2.*smooth_l1"):
        DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10), location_regression=0.5, location_loss="huber")


def test_noiseless_chain_ends_at_the_mean_of_a_learned_symmetric_law():
    # target_clip_centre="chain" centres the clip on the chain run from x_T = 0 without noise: for a symmetric law it
    # is the critic's mean estimate, as close to f(s, a) as a 64-draw Monte-Carlo mean (0.08-0.10 measured, the MC
    # mean 0.11-0.12) and far closer than one draw (0.65-0.67), which would carry the law's own spread into the clip.
    torch.manual_seed(0)
    critic = DiffusionCritic(DenoisingMLP(2, 1, (64, 64)), NoiseSchedule(10))
    optimizer = torch.optim.Adam(critic.parameters(), 1e-3)

    def f(s, a):
        return 3 * s[:, :1] + s[:, 1:] ** 2 - a**2

    for _ in range(600):
        s, a = torch.rand(256, 2) * 2 - 1, torch.rand(256, 1) * 2 - 1
        optimizer.zero_grad()
        critic.denoising_loss(s, a, f(s, a) + torch.randn(256, 1)).mean().backward()
        optimizer.step()
    with torch.no_grad():
        s, a = torch.rand(512, 2) * 2 - 1, torch.rand(512, 1) * 2 - 1
        centre = critic.sample(s, a, noise=torch.zeros(critic.noise_draws, 1, 512, 1))[0]
        draws = critic.sample(s, a, 64)
    centre_error = (centre - f(s, a)).abs().mean()
    assert centre_error < 0.15
    assert centre_error < 0.25 * (draws[0] - f(s, a)).abs().mean()
    assert centre_error < 1.2 * (draws.mean(0) - f(s, a)).abs().mean()
