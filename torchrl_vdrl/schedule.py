"""The DDPM variance schedule and every coefficient derived from it (paper sec. 2.3, eqs. 3-6).

The three kinds follow Diffusion-QL (Wang et al., 2023), the DDPM-side ancestor the paper's
diffusion baselines share; the paper's Figure 2 compares exactly these three:

- ``"linear"``: beta_t evenly spaced from 1e-4 to 2e-2 (Ho et al., 2020).
- ``"cosine"``: alpha_bar(t) = cos^2(((t / T) + s) / (1 + s) * pi / 2) with s = 0.008, betas clipped
  at 0.999 (Nichol & Dhariwal, 2021; ``max_beta``). The paper's default.
- ``"vp"``: the discretised variance-preserving SDE with beta_min = 0.1, beta_max = 10 (Song et al., 2021).

Time indices are 0-based: index ``t`` in ``[0, T)`` stands for the paper's step ``t + 1``.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from ._checks import check_count

SCHEDULE_KINDS = ("linear", "cosine", "vp")
# sigma_t^2 of the reverse step: DDPM's two choices, the posterior's beta-tilde_t (its lower bound) or beta_t (its upper),
# or beta-tilde_t plus coef1_t^2 Var[x_0 | x_t] (posterior_step), with Var[x_0 | x_t] learned by a second denoiser output
# ("learned", Bao et al., 2022) or read from the denoiser's slope in x_t ("tweedie", Tweedie's second-order formula),
# or none at all: DDIM's deterministic step ("ddim", eta = 0), whose mean keeps the forward marginals without noise
REVERSE_VARIANCES = ("posterior", "beta", "learned", "tweedie", "ddim")
# The reverse variances whose sigma_t depends on the element (Var[x_0 | x_t]), not on the step alone
ADAPTIVE_VARIANCES = ("learned", "tweedie")


def _betas(num_steps: int, kind: str, max_beta: float = 0.999) -> torch.Tensor:
    t = torch.arange(1, num_steps + 1, dtype=torch.float64)
    if kind == "linear":
        betas = torch.linspace(1e-4, 2e-2, num_steps, dtype=torch.float64)
    elif kind == "cosine":
        s = 0.008
        x = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
        alpha_bar = torch.cos((x + s) / (1 + s) * math.pi / 2) ** 2
        alpha_bar = alpha_bar / alpha_bar[0]
        betas = 1 - alpha_bar[1:] / alpha_bar[:-1]
    elif kind == "vp":
        b_min, b_max = 0.1, 10.0
        betas = 1 - torch.exp(-b_min / num_steps - 0.5 * (b_max - b_min) * (2 * t - 1) / num_steps**2)
    else:
        raise ValueError(f"Unknown noise schedule kind {kind!r}; allowed kinds are {SCHEDULE_KINDS}.")
    return betas.clamp(0.0, max_beta)


class NoiseSchedule(nn.Module):
    """Betas of a ``num_steps``-step DDPM and the coefficients of its forward and reverse processes.

    ``reverse_variance`` sets sigma_t^2 of the reverse steps: ``"posterior"`` (beta-tilde_t, DDPM's and Diffusion-QL's
    choice, the default) or ``"beta"`` (beta_t, DDPM's other choice; ours, an ablation: at T = 10 the first
    under-disperses and the second over-disperses a fitted return law, and eq. 11's bootstrap compounds either), or
    ``"learned"`` or ``"tweedie"`` (ours, ablations): the variance of x_{t-1} given x_t itself, beta-tilde_t +
    coef1_t^2 v_t with v_t = Var[x_0 | x_t], exact for a Gaussian return law at any T; their last step draws noise
    too (``noise_draws`` = T + 1). ``"learned"``: v_t is a second denoiser output (``DenoisingMLP(learned_variance=
    True)``) fitted to the squared x_0 error, the optimal Gaussian step of Bao et al. (2022, "Estimating the optimal
    covariance with imperfect mean"), which counts the fit's own error as width; ``"tweedie"``: v_t from the slope of
    the noise prediction in x_t (:meth:`tweedie_x0_variance`), no parameter and no loss term. ``"ddim"`` (ours, an
    ablation): DDIM's deterministic step (Song et al., 2021, eta = 0) for the same eq. 10 denoiser, x_{t-1} =
    sqrt(ab_{t-1}) x-hat_0 + sqrt(1 - ab_{t-1}) eps-hat with eps-hat the noise implied by (x_t, x-hat_0): the chain's
    only randomness is x_T. With an exact denoiser at T = 10 it misplaces the mean of a skewed law (a 10% atom) by
    less than half as much as beta-tilde steps do, but trained through eq. 11 it is a pessimist (the min of two critics'
    deterministic maps of one x_T: 11-22% low on the known-Q chains; see ``docs/policy_evaluation.md``).

    Every coefficient is a float32 buffer of shape ``[num_steps]``, computed once in float64:

    - ``betas``, ``alphas`` (= 1 - beta), ``alphas_cumprod`` (alpha_bar_t), ``alphas_cumprod_prev``;
    - ``sqrt_alphas_cumprod``, ``sqrt_one_minus_alphas_cumprod``: the forward marginal q(x_t | x_0) (eq. 6);
    - ``sqrt_recip_alphas_cumprod``, ``sqrt_recipm1_alphas_cumprod``: x_0 predicted from (x_t, eps);
    - ``posterior_mean_coef1``, ``posterior_mean_coef2``, ``posterior_variance``,
      ``posterior_log_variance_clipped``: the Gaussian q(x_{t-1} | x_t, x_0) the reverse step follows
      (eq. 4, with Sigma fixed to the posterior variance, as in DDPM and Diffusion-QL).

    Args:
        num_steps: the number of diffusion steps T (the paper uses 10). Must be >= 1.
        kind: ``"linear"``, ``"cosine"`` (default, the paper's choice) or ``"vp"``.
        reverse_variance: sigma_t^2 of the reverse steps (above).
        max_beta: the clip of the betas, in (0, 1): 0.999, Nichol & Dhariwal's for the cosine schedule, by default (the
            linear and vp schedules' betas stay below it at T = 10). For the cosine schedule at T = 10 it sets the last
            beta and so alpha_bar_T = 2.4e-5: the first reverse step then reads x-hat_0 from the noise prediction through sqrt((1 - alpha_bar_T) / alpha_bar_T) = 204, and its mean moves by 32 of its standard
            deviations per unit error of eps_theta, where every other step's moves by 1-2. With an exact denoiser the
            chain's law is the same at 0.95 (x_T's prior still N(0, 1) to within sqrt(alpha_bar_T) = 0.035 of the noised
            data's mean), but a fitted one's error at that step shifts the mass between the modes of a return law
            7-12 times as much as the same error at any other step at 0.999, at most 1.6 times at 0.95
            (``benchmarks/sampler_error.py``).

    Examples:
        >>> schedule = NoiseSchedule(10, "cosine")
        >>> schedule.alphas_cumprod.shape
        torch.Size([10])
        >>> bool(schedule.alphas_cumprod[-1] < 1e-3)
        True
    """

    def __init__(self, num_steps: int = 10, kind: str = "cosine", reverse_variance: str = "posterior",
                 max_beta: float = 0.999) -> None:
        super().__init__()
        check_count("num_steps", num_steps)
        if not 0 < max_beta < 1:
            raise ValueError(f"max_beta={max_beta!r} is not allowed: the betas' clip must lie in (0, 1) (0.999 by default).")
        if kind not in SCHEDULE_KINDS:
            raise ValueError(f"Unknown noise schedule kind {kind!r}; allowed kinds are {SCHEDULE_KINDS}.")
        if reverse_variance not in REVERSE_VARIANCES:
            raise ValueError(f"Unknown reverse_variance {reverse_variance!r}; allowed are {REVERSE_VARIANCES}.")
        self.num_steps = num_steps
        self.kind = kind
        self.max_beta = max_beta
        self.reverse_variance = reverse_variance
        self.learned_variance = reverse_variance == "learned"
        # sigma_t from Var[x_0 | x_t] per element (learned or tweedie) rather than a constant per step
        self.adaptive_variance = reverse_variance in ADAPTIVE_VARIANCES
        # One draw for x_T and one per noisy reverse step: DDPM's last step adds none, an adaptive variance's does,
        # and DDIM's chain adds none at all (x_T alone).
        self.noise_draws = num_steps + 1 if self.adaptive_variance else 1 if reverse_variance == "ddim" else num_steps

        betas = _betas(num_steps, kind, max_beta)
        alphas = 1 - betas
        alphas_cumprod = torch.cumprod(alphas, 0)
        alphas_cumprod_prev = torch.cat([alphas_cumprod.new_ones(1), alphas_cumprod[:-1]])
        posterior_variance = betas * (1 - alphas_cumprod_prev) / (1 - alphas_cumprod)
        coefficients = {
            "betas": betas,
            "alphas": alphas,
            "alphas_cumprod": alphas_cumprod,
            "alphas_cumprod_prev": alphas_cumprod_prev,
            "sqrt_alphas_cumprod": alphas_cumprod.sqrt(),
            "sqrt_one_minus_alphas_cumprod": (1 - alphas_cumprod).sqrt(),
            "sqrt_recip_alphas_cumprod": alphas_cumprod.rsqrt(),
            "sqrt_recipm1_alphas_cumprod": (1 / alphas_cumprod - 1).sqrt(),
            "posterior_variance": posterior_variance,
            # The first posterior variance is 0; clip its log like DDPM so exp(0.5 log var) stays finite.
            "posterior_log_variance_clipped": posterior_variance.clamp_min(1e-20).log(),
            "posterior_mean_coef1": betas * alphas_cumprod_prev.sqrt() / (1 - alphas_cumprod),
            "posterior_mean_coef2": (1 - alphas_cumprod_prev) * alphas.sqrt() / (1 - alphas_cumprod),
        }
        for name, value in coefficients.items():
            self.register_buffer(name, value.float())
        # log Var[x_0 | x_t] for N(0, 1) data: the learned variance's prior, as eps_theta's prior term is eps's. Not in
        # the state dict (a constant of the schedule), so that checkpoints of earlier versions still load.
        self.register_buffer("log_one_minus_alphas_cumprod", (1 - alphas_cumprod).log().float(), persistent=False)
        # The reverse chain runs a Python loop over t: plain floats, computed once in float64, spare it
        # a tensor indexing and a broadcast per coefficient and step (and are constants to torch.compile).
        # (sqrt(ab_t), sqrt((1 - ab_t) / ab_t), the step's coefficients of x_0 and of x_t, sigma_t)
        self.reverse_coefficients: list[tuple[float, float, float, float, float]] = [
            (
                alphas_cumprod[t].sqrt().item(),
                ((1 - alphas_cumprod[t]) / alphas_cumprod[t]).sqrt().item(),
                *self._step_mean_coefficients(coefficients, t),
                self._reverse_std(coefficients, t),
            )
            for t in range(num_steps)
        ]
        self.reverse_variances: list[float] = posterior_variance.tolist()  # beta-tilde_t, the learned variance's floor

    def deterministic(self) -> NoiseSchedule:
        """The same betas with DDIM's deterministic steps (``reverse_variance="ddim"``): the chain a trained eq. 10
        denoiser defines without its noise, the discretised probability-flow map from x_T to x_0. In one dimension
        that map is monotone (paths of a probability-flow ODE do not cross), so it carries each quantile of x_T's
        N(0, 1) to the same quantile of the law the denoiser learned: x_T = 0 lands on its median."""
        return NoiseSchedule(self.num_steps, self.kind, "ddim", self.max_beta).to(self.betas.device)

    def _step_mean_coefficients(self, coefficients: dict[str, torch.Tensor], t: int) -> tuple[float, float]:
        """The reverse step's mean as c_0 x-hat_0 + c_t x_t: the posterior's (eq. 4), or DDIM's (eta = 0), which puts
        x-hat_0 at the noise level of step t - 1 along the noise eps-hat = (x_t - sqrt(ab_t) x-hat_0) / sqrt(1 - ab_t)
        it implies (the last step, ab_{t-1} = 1, returns x-hat_0 in both)."""
        if self.reverse_variance != "ddim":
            return coefficients["posterior_mean_coef1"][t].item(), coefficients["posterior_mean_coef2"][t].item()
        ab, ab_prev = coefficients["alphas_cumprod"][t], coefficients["alphas_cumprod_prev"][t]
        along_noise = ((1 - ab_prev) / (1 - ab)).sqrt()
        return (ab_prev.sqrt() - ab.sqrt() * along_noise).item(), along_noise.item()

    def _reverse_std(self, coefficients: dict[str, torch.Tensor], t: int) -> float:
        """sigma_t of reverse step t (none at the last, t = 0). DDPM (Ho et al., sec. 3.2) allows beta-tilde_t, exact for a
        point x_0, or beta_t, exact for x_0 ~ N(0, 1): with a model fitted imperfectly and T = 10 steps the first
        under-disperses (on a return law of 0.17 normaliser units, 0.65 of its width fitted offline; see the README)."""
        if t == 0 or self.reverse_variance == "ddim":
            return 0.0
        if self.reverse_variance == "beta":
            return coefficients["betas"][t].sqrt().item()
        return (0.5 * coefficients["posterior_log_variance_clipped"][t]).exp().item()

    def x0_log_variance(self, output: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        """log Var[x_0 | x_t] from the denoiser's variance output at step index ``t``: log(1 - alpha_bar_t) + output, so
        that an output layer at zero gives N(0, 1) data's exact value (and an untrained critic samples N(0, 1))."""
        return output + self.log_one_minus_alphas_cumprod[t]

    def tweedie_x0_variance(self, slope: torch.Tensor, t: int) -> torch.Tensor:
        """Var[x_0 | x_t] at step index ``t`` from ``slope`` = d residual / d x_t, the slope of the denoiser's output
        (eps_theta = sqrt(1 - ab_t) x_t + residual, see ``DiffusionCritic.noise_prediction``) in x_t.

        Tweedie's formulas for x_t = sqrt(ab) x_0 + sqrt(1 - ab) eps give E[x_0 | x_t] from the score and Var[x_0 | x_t] =
        (1 - ab) / ab (1 + (1 - ab) d^2 log p(x_t) / dx_t^2), and the noise prediction is -sqrt(1 - ab) times the score:
        Var[x_0 | x_t] = (1 - ab) (1 - sqrt(1 - ab) / ab * slope). A residual of zero gives N(0, 1) data's 1 - ab. Clamped
        to [0, 1 - ab], as the learned variance is (see ``DiffusionCritic.reverse_chain``)."""
        ab = self.reverse_coefficients[t][0] ** 2
        return ((1 - ab) * (1 - (1 - ab) ** 0.5 / ab * slope)).clamp(0.0, 1 - ab)

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Draws x_t ~ q(x_t | x_0) (eq. 6): sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps."""
        return self.sqrt_alphas_cumprod[t] * x0 + self.sqrt_one_minus_alphas_cumprod[t] * noise

    def predict_start(self, x_t: torch.Tensor, t: int, eps: torch.Tensor) -> torch.Tensor:
        """x_0 implied by x_t and the predicted noise eps at step index t."""
        return self.sqrt_recip_alphas_cumprod[t] * x_t - self.sqrt_recipm1_alphas_cumprod[t] * eps

    def step_noise(self, noise: torch.Tensor, t: int) -> torch.Tensor | None:
        """The draw that reverse step ``t`` adds, from a chain's ``noise`` (``[noise_draws, ...]``, ``noise[0]`` its
        x_T): ``noise[t]``, or ``None`` where the step adds none (DDPM's last step, every DDIM step); an adaptive
        variance's last step adds one too, the chain's last draw ``noise[T]``."""
        if self.adaptive_variance:
            return noise[t] if t else noise[self.num_steps]
        return noise[t] if self.reverse_coefficients[t][4] else None  # a fixed sigma_t: noise only where it is > 0

    def posterior_step(
        self,
        x0: torch.Tensor,
        x_t: torch.Tensor,
        t: int,
        noise: torch.Tensor | None,
        x0_variance: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One reverse step (eq. 4): a draw of x_{t-1} ~ q(x_{t-1} | x_t, x_0); without ``x0_variance`` the last step adds
        no noise (with ``reverse_variance="ddim"`` no step does: DDIM's mean, see :meth:`_step_mean_coefficients`).

        With ``x0_variance`` (an adaptive ``reverse_variance``; v = Var[x_0 | x_t], broadcast against ``x0``) the step
        draws from the Gaussian with the mean and variance of x_{t-1} given x_t: x_{t-1} given (x_t, x_0) is
        N(coef1 x_0 + coef2 x_t, beta-tilde_t), so by total variance its variance given x_t alone is beta-tilde_t +
        coef1_t^2 v, the last step (beta-tilde = 0, coef1 = 1) included. For v <= 1 - alpha_bar_t (N(0, 1) data's value)
        that lies between DDPM's two choices, beta-tilde_t and beta_t."""
        _, _, coef1, coef2, sigma = self.reverse_coefficients[t]
        mean = torch.add(x0 * coef1, x_t, alpha=coef2)
        if x0_variance is not None:
            # clamp_min: a zero variance at the last step would make the square root's gradient infinite
            std = (x0_variance * coef1**2 + self.reverse_variances[t]).clamp_min(1e-12).sqrt()
            return mean.addcmul_(std, noise)
        return mean if sigma == 0.0 else mean.add_(noise, alpha=sigma)

    def extra_repr(self) -> str:
        return (f"num_steps={self.num_steps}, kind={self.kind!r}, reverse_variance={self.reverse_variance!r}, "
                f"max_beta={self.max_beta}")
