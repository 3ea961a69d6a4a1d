import math

import pytest
import torch

from torchrl_vdrl import NoiseSchedule
from torchrl_vdrl.schedule import _betas


def test_linear_betas_are_evenly_spaced():
    schedule = NoiseSchedule(10, "linear")
    torch.testing.assert_close(schedule.betas, torch.linspace(1e-4, 2e-2, 10))
    torch.testing.assert_close(schedule.alphas_cumprod, torch.cumprod(1 - schedule.betas, 0))


def test_cosine_alpha_bar_matches_closed_form():
    T, s = 10, 0.008
    schedule = NoiseSchedule(T, "cosine")
    f = lambda t: math.cos((t / T + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    expected = torch.tensor([f(t) / f(0) for t in range(1, T)])
    # every step but the last, whose beta is clipped at 0.999
    torch.testing.assert_close(schedule.alphas_cumprod[:-1], expected, rtol=1e-5, atol=1e-7)
    assert schedule.betas[-1].item() == pytest.approx(0.999)


def test_vp_alpha_bar_matches_closed_form():
    T = 10
    schedule = NoiseSchedule(T, "vp")
    # log alpha_bar_t = -sum_{k<=t} (b_min / T + (b_max - b_min) (2k - 1) / (2 T^2)) = -(b_min t / T + 4.95 t^2 / T^2)
    t = torch.arange(1, T + 1, dtype=torch.float64)
    expected = torch.exp(-(0.1 * t / T + 0.5 * 9.9 * t**2 / T**2))
    torch.testing.assert_close(schedule.alphas_cumprod, expected.float())


@pytest.mark.parametrize("kind", ["linear", "cosine", "vp"])
def test_posterior_coefficients(kind):
    sch = NoiseSchedule(7, kind)
    ab, ab_prev, beta = sch.alphas_cumprod, sch.alphas_cumprod_prev, sch.betas
    torch.testing.assert_close(ab_prev[1:], ab[:-1])
    assert ab_prev[0] == 1
    torch.testing.assert_close(sch.posterior_variance, beta * (1 - ab_prev) / (1 - ab))
    # the posterior mean of x_{t-1} given x_0 and x_t = sqrt(ab) x_0 (no noise) is sqrt(ab_prev) x_0
    x0 = torch.randn(7)
    mean = sch.posterior_mean_coef1 * x0 + sch.posterior_mean_coef2 * (ab.sqrt() * x0)
    torch.testing.assert_close(mean, ab_prev.sqrt() * x0, rtol=1e-4, atol=1e-5)


def test_predict_start_inverts_q_sample():
    sch = NoiseSchedule(10, "cosine")
    x0, eps = torch.randn(5, 1), torch.randn(5, 1)
    for t in range(9):  # the last step of the cosine schedule has alpha_bar ~ 2e-5: ill-conditioned in float32
        x_t = sch.q_sample(x0, torch.full((5, 1), t), eps)
        torch.testing.assert_close(sch.predict_start(x_t, t, eps), x0, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("bad", [0, -3, 2.5, True])
def test_bad_num_steps(bad):
    with pytest.raises(ValueError, match="num_steps"):
        NoiseSchedule(bad)


def test_unknown_kind_lists_allowed():
    with pytest.raises(ValueError, match="'quadratic'.*linear.*cosine.*vp"):
        NoiseSchedule(10, "quadratic")


@pytest.mark.parametrize("kind", ["linear", "cosine", "vp"])
def test_reverse_variance_is_beta_tilde_or_beta(kind):
    posterior, beta = NoiseSchedule(10, kind), NoiseSchedule(10, kind, reverse_variance="beta")
    for t in range(10):
        expected_posterior = posterior.posterior_variance[t].sqrt().item() if t else 0.0
        expected_beta = beta.betas[t].sqrt().item() if t else 0.0  # the last step adds no noise either way
        assert math.isclose(posterior.reverse_coefficients[t][4], expected_posterior, rel_tol=1e-5, abs_tol=1e-7)
        assert math.isclose(beta.reverse_coefficients[t][4], expected_beta, rel_tol=1e-5, abs_tol=1e-7)
        assert posterior.reverse_coefficients[t][:4] == beta.reverse_coefficients[t][:4]  # the mean is the same
    assert beta.reverse_coefficients[1][4] > posterior.reverse_coefficients[1][4]
    with pytest.raises(ValueError, match="reverse_variance 'tilde'.*posterior.*beta.*ddim"):
        NoiseSchedule(10, reverse_variance="tilde")


@pytest.mark.parametrize("kind", ["linear", "cosine", "vp"])
def test_adaptive_reverse_variance_is_beta_tilde_plus_the_x0_uncertainty(kind):
    schedule, posterior = NoiseSchedule(10, kind, reverse_variance="learned"), NoiseSchedule(10, kind)
    assert schedule.noise_draws == 11 and posterior.noise_draws == 10  # the learned variance's last step draws noise
    x0, x_t, noise = torch.randn(6), torch.randn(6), torch.randn(6)
    v = torch.randn(6).exp()
    for t in range(10):
        beta_tilde = schedule.posterior_variance[t].double() if t else 0.0
        coef1 = schedule.posterior_mean_coef1[t].double()
        mean = posterior.posterior_step(x0, x_t, t, torch.zeros(6))  # the mean is DDPM's
        step = schedule.posterior_step(x0, x_t, t, noise, v)
        expected = mean.double() + (beta_tilde + coef1**2 * v.double()).sqrt() * noise
        torch.testing.assert_close(step.double(), expected, rtol=1e-5, atol=1e-6)
        # An offset of zero is N(0, 1) data's Var[x_0 | x_t] = 1 - alpha_bar_t, for which sigma_t^2 is beta_t exactly.
        prior = schedule.x0_log_variance(torch.zeros(1), t).exp()
        torch.testing.assert_close(prior, 1 - schedule.alphas_cumprod[t : t + 1], rtol=1e-5, atol=1e-7)
        sigma2 = beta_tilde + coef1**2 * prior.double()
        torch.testing.assert_close(sigma2, schedule.betas[t : t + 1].double(), rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("kind", ["linear", "cosine", "vp"])
def test_ddim_step_moves_x0_to_the_previous_noise_level_along_the_implied_noise(kind):
    schedule = NoiseSchedule(10, kind, reverse_variance="ddim")
    assert schedule.noise_draws == 1 and not schedule.adaptive_variance  # x_T alone
    x0, x_t = torch.randn(6, dtype=torch.float64), torch.randn(6, dtype=torch.float64)
    alphas_cumprod = torch.cumprod(1 - _betas(10, kind), 0)  # float64: 1 - ab_t of the linear kind's first steps is 1e-4
    for t in range(10):
        ab, ab_prev = alphas_cumprod[t], (alphas_cumprod[t - 1] if t else torch.tensor(1.0, dtype=torch.float64))
        eps = (x_t - ab.sqrt() * x0) / (1 - ab).sqrt()
        expected = ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps
        step = schedule.posterior_step(x0, x_t, t, torch.randn(6, dtype=torch.float64))  # the noise is not used
        torch.testing.assert_close(step, expected, rtol=1e-5, atol=1e-6)
        assert schedule.reverse_coefficients[t][4] == 0.0
    torch.testing.assert_close(schedule.posterior_step(x0, x_t, 0, None), x0, rtol=1e-6, atol=1e-7)  # the last step


def test_step_noise_hands_each_reverse_step_its_own_draw():
    """Step t adds noise[t]; DDPM's last step and every DDIM step add none; an adaptive variance's last step adds the
    chain's last draw, noise[T] (noise[0] is x_T, never a step's)."""
    noise = torch.arange(11.0)

    def draws(schedule: NoiseSchedule) -> list[float | None]:
        return [None if (d := schedule.step_noise(noise, t)) is None else d.item() for t in range(10)]

    assert draws(NoiseSchedule(10)) == [None, *range(1, 10)]
    assert draws(NoiseSchedule(10, reverse_variance="beta")) == [None, *range(1, 10)]
    assert draws(NoiseSchedule(10, reverse_variance="ddim")) == [None] * 10
    assert draws(NoiseSchedule(10, reverse_variance="learned")) == [10, *range(1, 10)]
    assert draws(NoiseSchedule(10, reverse_variance="tweedie")) == [10, *range(1, 10)]


def test_tweedie_x0_variance_reads_the_variance_from_the_residuals_slope():
    schedule = NoiseSchedule(10, reverse_variance="tweedie")
    assert schedule.noise_draws == 11 and schedule.adaptive_variance and not schedule.learned_variance
    for t in range(10):
        ab = schedule.alphas_cumprod[t].double()
        for s2 in (0.01, 0.3, 1.0):  # N(0, s2) data: eps_theta = sqrt(1 - ab) x_t / (ab s2 + 1 - ab), exactly
            slope = (1 - ab).sqrt() * (1 / (ab * s2 + 1 - ab) - 1)
            expected = s2 * (1 - ab) / (ab * s2 + 1 - ab)
            got = schedule.tweedie_x0_variance(slope.reshape(1), t).double()
            torch.testing.assert_close(got, expected.reshape(1), rtol=2e-3, atol=1e-7)
        # A zero slope is N(0, 1) data's value; slopes outside [0, 1 - ab]'s preimage are clamped to its ends.
        torch.testing.assert_close(schedule.tweedie_x0_variance(torch.zeros(1), t).double(), (1 - ab).reshape(1))
        torch.testing.assert_close(schedule.tweedie_x0_variance(torch.tensor([-50.0]), t).double(), (1 - ab).reshape(1))
        assert schedule.tweedie_x0_variance(torch.tensor([1e4]), t).item() == 0.0


def test_the_learned_variances_prior_is_not_in_the_state_dict():
    # A derived constant: keeping it out of the state dict lets checkpoints written before it existed load.
    schedule = NoiseSchedule(10, reverse_variance="learned")
    assert "log_one_minus_alphas_cumprod" not in schedule.state_dict()
    assert set(schedule.state_dict()) == set(NoiseSchedule(10).state_dict())
    NoiseSchedule(10, reverse_variance="learned").load_state_dict(NoiseSchedule(10).state_dict())  # strict
    assert schedule.double().log_one_minus_alphas_cumprod.dtype == torch.float64  # still a buffer: moves with the module


@pytest.mark.parametrize("kind", ["linear", "cosine", "vp"])
def test_deterministic_schedule_keeps_the_betas_and_takes_ddims_steps(kind):
    schedule = NoiseSchedule(6, kind, reverse_variance="tweedie", max_beta=0.95)
    ddim = schedule.deterministic()
    assert (ddim.num_steps, ddim.kind, ddim.max_beta, ddim.reverse_variance) == (6, kind, 0.95, "ddim")
    torch.testing.assert_close(ddim.betas, schedule.betas, rtol=0, atol=0)
    assert ddim.noise_draws == 1 and all(step[4] == 0.0 for step in ddim.reverse_coefficients)  # x_T is all it draws
