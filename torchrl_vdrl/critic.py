"""The diffusion value distribution Z_theta(. | s, a): reverse-chain sampling (eq. 4) and the
denoising loss (eq. 10).

A return sample is drawn by starting from x_T ~ N(0, 1) and applying T reverse steps
x_{t-1} ~ N(mu_theta(x_t, t, s, a), sigma_t^2) whose mean is the DDPM posterior mean around the x_0
implied by the predicted noise. The chain runs in the normalised space of ``ReturnNormalizer`` and the
result is mapped back to raw returns, so the critic works on returns of any scale.

The noise predictor is parametrised (the paper says only "an MLP"; both choices are ours, measured on
MDPs with known Q, ``benchmarks/policy_evaluation.py``):

    eps_theta(x_t, t, s, a) = sqrt(1 - ab_t) u_t + r_theta(u_t, t, s, a),   u_t = x_t - sqrt(ab_t) m_theta(s, a)

- the **prior term** sqrt(1 - ab_t) u_t is the exact noise prediction for N(0, 1) data, so an untrained
  critic (r_theta's output layer at zero) samples a standard normal instead of noise amplified by
  1 / sqrt(ab_T) (see :meth:`DiffusionCritic.noise_prediction`); ``prior_std=s`` makes it N(0, s^2)'s, an
  ablation: a narrower start, and a steeper slope in u_t for the residual to cancel wherever the law is wider;
- the **location** m_theta(s, a) (``DenoisingMLP(location_head=True)``) centres the diffusion on a learned
  function of (s, a) alone: the chain runs on u = x - m, and a sample is m + u. Eq. 10 is unchanged (it is
  the same noise-prediction loss for this eps_theta). Without it, the MLP must learn the mean as a
  product of a step-dependent slope and (s, a); at T = 10 it falls back on copying x_t, whose noise at
  the last step (sqrt(1 - ab_1) = 0.17 for the cosine schedule) becomes sample spread, and its estimates
  shrink toward the normaliser's mean. Fitting the true Q of a linear-quadratic MDP (no bootstrap, 3 000
  updates, 2x64), the location cut the mean absolute error from 0.91 to 0.19 and the spread from 1.0 to
  0.14 (a regression MLP on the same batches: 0.51).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from ._checks import check_count, check_positive_finite
from .denoiser import DenoisingMLP, has_location_head
from .normalization import ReturnNormalizer
from .schedule import NoiseSchedule

# Which side of its centre a clipped eq. 11 target is bounded on (VDRLLoss(target_clip_side=)).
CLIP_SIDES = ("both", "above", "below")

# The shapes of eq. 10's and of the location regression's distance: the squared error, or twice TorchRL's Huber at 1
# (SACLoss's default loss_function): the same below an error of 1, linear beyond.
LOSS_SHAPES = ("l2", "smooth_l1")


def _distance(error: torch.Tensor, shape: str) -> torch.Tensor:
    if shape == "smooth_l1":
        return 2 * torch.nn.functional.smooth_l1_loss(error, torch.zeros_like(error), reduction="none", beta=1.0)
    return error.square()


class DiffusionCritic(TensorDictModuleBase):
    """A conditional DDPM over the scalar return Z(s, a).

    Args:
        denoiser: the noise predictor eps_theta(x_t, t, s, a), e.g. :class:`DenoisingMLP`.
        schedule: the :class:`NoiseSchedule` (its ``num_steps`` is the paper's T).
        in_keys: the observation and action keys read by ``forward``.
        out_keys: the key ``forward`` writes one return sample to, shape ``[*batch, 1]``.
        normalizer: the :class:`ReturnNormalizer` mapping raw returns to the diffused space; defaults
            to running target statistics with momentum 0.01. Paper-silent choice, see its module doc.
        clip_denoised: the predicted x_0 is clamped to ``[-clip_denoised, clip_denoised]`` at every
            reverse step, in the *normalised* space, around the location m(s, a) when the denoiser has one
            (Diffusion-QL clamps to the action bounds; returns have none, so we clamp at 5 standard
            deviations of the targets). ``None`` disables it.
            Clipping matters most at the first reverse step of the cosine schedule, where
            1 / sqrt(alpha_bar_T) amplifies the noise-prediction error by a factor of about 100.
        location_regression: weight of an auxiliary squared error ``(y - m(s, a))^2`` on the location head,
            added to eq. 10 (0 gives eq. 10 alone; needs a denoiser with a location head). Eq. 10 does not
            identify m: any m is optimal once the residual net compensates, so the term only picks, among
            the eq. 10 optima, the one whose location is the conditional mean of the (normalised) target.
            Paper-silent, ours; measured on the known-Q MDPs (see the README). y is the target eq. 10 is given, or
            the ``location_target`` passed beside it (``VDRLLoss(location_target="expected")``: DSAC-T's
            expected-value target, the bootstrap of the target critics' locations).
        detach_location: eq. 10's gradient does not reach the location head: m(s, a) learns from the location
            regression alone (a regression critic of the normalised target, as SAC's Q is) and the DDPM learns
            the target's distribution around it, the chain on u = y - m(s, a) as before. Needs
            ``location_regression > 0``. Paper-silent, ours (off by default).
        noise_loss: the distance eq. 10 puts between eps and eps_theta: ``"l2"`` (eq. 10, DDPM's squared error) or
            ``"smooth_l1"`` (ours, an ablation): twice the Huber loss at 1, the same squared error below 1 and linear
            beyond, so that a target far outside the critic's distribution (whose noise error the low-noise steps
            amplify by sqrt(alpha_bar_t / (1 - alpha_bar_t))) pulls with a bounded gradient, as the TD errors of
            TorchRL's ``SACLoss`` critics do under its default ``loss_function="smooth_l1"``.
        location_loss: the location regression's distance: ``"l2"`` (the squared error) or ``"smooth_l1"`` (ours):
            TorchRL's ``SACLoss`` default, a Huber loss at 1 *raw* return unit, taken on the de-normalised error
            and divided by scale^2, so that it is the squared error below one return unit and linear beyond: the
            few large TD errors near a termination pull with a bounded gradient. Needs ``location_regression > 0``.
        prior_std: the standard deviation s, in normalised return units, of the law an untrained critic samples
            (around m(s, a)): the prior term of eps_theta is the exact noise prediction for N(0, s^2) data (see
            :meth:`noise_prediction`). The default 1 is the spread of the targets over the whole batch (the
            normaliser's scale); s < 1 (ours) starts each critic as nearly certain of its return, so that its first
            sampled targets are not as noisy as the whole batch is wide. Measured on InvertedPendulum and the
            known-Q MDPs (README, "Where the paper is silent"). Needs a constant reverse variance per step.

    Examples:
        >>> from tensordict import TensorDict
        >>> critic = DiffusionCritic(DenoisingMLP(3, 2), NoiseSchedule(10))
        >>> td = critic(TensorDict(observation=torch.randn(4, 3), action=torch.randn(4, 2), batch_size=[4]))
        >>> td["return_sample"].shape
        torch.Size([4, 1])
        >>> critic.sample(torch.randn(4, 3), torch.randn(4, 2), num_samples=8).shape
        torch.Size([8, 4, 1])
        >>> critic.denoising_loss(torch.randn(4, 3), torch.randn(4, 2), torch.randn(4, 1)).shape
        torch.Size([4])
    """

    def __init__(
        self,
        denoiser: DenoisingMLP,
        schedule: NoiseSchedule,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = ("return_sample",),
        *,
        normalizer: ReturnNormalizer | None = None,
        clip_denoised: float | None = 5.0,
        location_regression: float = 0.0,
        detach_location: bool = False,
        noise_loss: str = "l2",
        location_loss: str = "l2",
        prior_std: float = 1.0,
    ) -> None:
        super().__init__()
        for name, value in (("noise_loss", noise_loss), ("location_loss", location_loss)):
            if value not in LOSS_SHAPES:
                raise ValueError(f"Unknown {name} {value!r}; allowed are {LOSS_SHAPES}.")
        if location_loss != "l2" and not location_regression:
            raise ValueError(f"location_loss={location_loss!r} needs location_regression > 0: there is no regression to apply it to.")
        if len(in_keys) != 2:
            raise ValueError(f"in_keys must name the observation and the action, got {in_keys!r}.")
        if len(out_keys) != 1:
            raise ValueError(f"out_keys must name one return-sample key, got {out_keys!r}.")
        if clip_denoised is not None and not clip_denoised > 0:
            raise ValueError(f"clip_denoised must be > 0 or None, got {clip_denoised!r}.")
        if not location_regression >= 0:
            raise ValueError(f"location_regression must be >= 0, got {location_regression!r}.")
        if location_regression and not has_location_head(denoiser):
            raise ValueError(
                f"location_regression={location_regression!r} needs a denoiser with a location head "
                "(DenoisingMLP(location_head=True)); use 0 without one."
            )
        if detach_location and not location_regression:
            raise ValueError(
                "detach_location=True needs location_regression > 0: the location head would learn from nothing."
            )
        check_positive_finite("prior_std", prior_std, "(normalised return units)")
        if prior_std != 1.0 and schedule.adaptive_variance:
            raise ValueError(
                f"prior_std={prior_std!r} needs a reverse variance that is a constant per step, not "
                f"{schedule.reverse_variance!r}: the learned and Tweedie variances take N(0, 1) data's Var[x_0 | x_t] as "
                "their prior."
            )
        if schedule.learned_variance != getattr(denoiser, "learned_variance", False):
            raise ValueError(
                f"NoiseSchedule(reverse_variance={schedule.reverse_variance!r}) needs a denoiser "
                f"{'with' if schedule.learned_variance else 'without'} a variance output "
                f"(DenoisingMLP(learned_variance={schedule.learned_variance}))."
            )
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)
        self.denoiser = denoiser
        self.schedule = schedule
        self.normalizer = ReturnNormalizer() if normalizer is None else normalizer
        self.clip_denoised = clip_denoised
        self.location_regression = float(location_regression)
        self.detach_location = bool(detach_location)
        self.noise_loss = noise_loss
        self.location_loss = location_loss
        self.prior_std = float(prior_std)
        # The prior term's slope k_t (see noise_prediction) and w_t, the weight of x_t in the x_0 the reverse step
        # implies, (1 - sqrt(1 - ab_t) k_t) / sqrt(ab_t), per step index; for prior_std = 1 exactly the schedule's
        # sqrt(1 - ab_t) and sqrt(ab_t). A buffer (the loss indexes it with a tensor t) kept out of the state dict: a
        # constant of the constructor's arguments, so that checkpoints of earlier versions still load.
        if self.prior_std == 1.0:
            slope = schedule.sqrt_one_minus_alphas_cumprod.clone()
            self.x0_weights: list[float] = [step[0] for step in schedule.reverse_coefficients]
        else:
            ab = schedule.alphas_cumprod.double()
            variance = ab * self.prior_std**2 + 1 - ab  # Var[x_t] for N(0, prior_std^2) data
            slope = ((1 - ab).sqrt() / variance).float()
            self.x0_weights = (ab.sqrt() * self.prior_std**2 / variance).tolist()
        self.register_buffer("prior_slope", slope, persistent=False)

    @property
    def num_steps(self) -> int:
        return self.schedule.num_steps

    @property
    def noise_draws(self) -> int:
        """The chain's noise draws per sample: x_T and one per noisy reverse step (T; T + 1 with an adaptive variance; 1 for
        DDIM, whose steps add none)."""
        return self.schedule.noise_draws

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation, action = (tensordict.get(key) for key in self.in_keys)
        tensordict.set(self.out_keys[0], self.sample(observation, action)[0])
        return tensordict

    def sample(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        num_samples: int = 1,
        *,
        noise: torch.Tensor | None = None,
        target: bool = False,
        schedule: NoiseSchedule | None = None,
    ) -> torch.Tensor:
        """Runs the reverse chain: ``num_samples`` draws of Z(s, a), shape ``[num_samples, *batch, 1]``.

        Differentiable with respect to ``action``, ``observation`` and the denoiser's parameters.
        ``noise`` (``[noise_draws, num_samples, *batch, 1]``, drawn here when ``None``) fixes the chain's randomness:
        ``noise[0]`` is x_T and ``noise[t]`` the noise of reverse step t >= 1 (step 0 adds none, except with an adaptive
        reverse variance, whose last step draws ``noise[T]``; DDIM's chain draws x_T alone).
        ``target=True`` de-normalises with the target copies' statistics (see ``ReturnNormalizer``): for a
        critic whose weights are the target (Polyak-averaged) weights. ``schedule`` runs the chain with other reverse
        steps for the same betas (:meth:`NoiseSchedule.deterministic`'s, for the median), the critic's own by default.
        """
        check_count("num_samples", num_samples)
        schedule = self.chain_schedule(schedule)
        condition = self.denoiser.condition(observation, action)
        steps = torch.arange(self.num_steps, device=condition.device)
        time_features = self.denoiser.time_features(steps)  # [T, width], one row per step index
        if noise is None:
            noise = torch.randn(
                schedule.noise_draws, num_samples, *condition.shape[:-1], 1, device=condition.device, dtype=condition.dtype
            )
        location = self.denoiser.location(observation, action)
        return self.reverse_chain(self.denoiser, condition, time_features, noise, target=target, location=location,
                                  schedule=schedule)

    def chain_schedule(self, schedule: NoiseSchedule | None) -> NoiseSchedule:
        """``schedule`` checked against the critic's own (the default): the same betas, and no variance output for
        the denoiser to have been trained without."""
        if schedule is None or schedule is self.schedule:
            return self.schedule
        own = self.schedule
        if (schedule.num_steps, schedule.kind, schedule.max_beta) != (own.num_steps, own.kind, own.max_beta):
            raise ValueError(
                f"schedule {schedule.extra_repr()} has other betas than the critic's ({own.extra_repr()}): a chain may "
                "change its reverse steps, not the noise levels its denoiser was trained at."
            )
        if schedule.learned_variance != own.learned_variance:
            raise ValueError(
                f"schedule reverse_variance={schedule.reverse_variance!r} does not fit a critic with "
                f"reverse_variance={own.reverse_variance!r}: a denoiser has a variance output exactly when its steps are "
                "'learned' ones, which read it."
            )
        return schedule

    def reverse_chain(
        self,
        denoiser,
        condition: torch.Tensor,
        time_features: torch.Tensor,
        noise: torch.Tensor,
        target: bool = False,
        location: torch.Tensor | None = None,
        schedule: NoiseSchedule | None = None,
    ) -> torch.Tensor:
        """Eq. 4 from precomputed features: x_T = noise[0], then T reverse steps, shifted by ``location``
        (m(s, a), broadcast against the samples) and mapped back to raw returns.

        ``denoiser`` is this critic's denoiser or a batched stand-in for an ensemble of them
        (``torchrl_vdrl.ensemble``): only ``denoise`` is called, and shapes broadcast. ``schedule``: as in :meth:`sample`.
        """
        schedule = self.chain_schedule(schedule)
        x = noise[0]  # u_T: the chain runs on u = x - m(s, a), see the module doc
        for t in reversed(range(schedule.num_steps)):
            features = condition + time_features[t]
            x0_variance = None
            if schedule.reverse_variance == "tweedie":  # the residual's slope in x_t, by forward-mode differentiation
                output, slope = self.denoise_with_slope(denoiser, x, features)
                x0_variance = schedule.tweedie_x0_variance(slope, t)
            else:
                output = denoiser.denoise(x, features)
            residual, variance_output = self.split_output(output)
            if variance_output is not None:
                # Capped at N(0, 1) data's Var[x_0 | x_t] = 1 - ab_t, so that sigma_t^2 lies between DDPM's beta-tilde_t
                # and beta_t and the first steps, where the x_0 error is the model's (amplified by 1 / sqrt(ab_T) ~ 200),
                # not the law's, do not widen the chain. A heuristic: averaged over x_t no law of unit variance exceeds
                # it (the Gaussian attains it), but between the modes of a multimodal law Var[x_0 | x_t] can, and there
                # the cap narrows the step (tweedie_x0_variance clamps alike).
                x0_variance = schedule.x0_log_variance(variance_output.clamp(max=0.0), t).exp()
            # x_0 implied by eps_theta = k_t x_t + residual (see noise_prediction), folded: (x_t - sqrt(1 - ab_t)
            # eps_theta) / sqrt(ab_t) = w_t x_t - sqrt((1 - ab_t) / ab_t) residual, w_t = sqrt(ab_t) for prior_std = 1
            sqrt_ratio = schedule.reverse_coefficients[t][1]
            x0 = self.clip(torch.add(x * self.x0_weights[t], residual, alpha=-sqrt_ratio))
            x = schedule.posterior_step(x0, x, t, schedule.step_noise(noise, t), x0_variance)
        return self.to_returns(x, location, target=target)

    @staticmethod
    def denoise_with_slope(denoiser, x: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The denoiser's output at ``x`` and its derivative in ``x``: by the denoiser's own forward mode where it has
        one (:meth:`DenoisingMLP.denoise_with_slope`, 2-3x faster on CPU), else ``torch.func.jvp``."""
        if hasattr(denoiser, "denoise_with_slope"):
            return denoiser.denoise_with_slope(x, features)
        # (contiguous: x_T of critics sharing their noise is one expanded draw, which jvp cannot make dual)
        x = x.contiguous()
        return torch.func.jvp(lambda x_t: denoiser.denoise(x_t, features), (x,), (torch.ones_like(x),))

    def clip(self, x0: torch.Tensor) -> torch.Tensor:
        """The predicted x_0 clamped to +-``clip_denoised`` (unchanged when it is ``None``)."""
        return x0 if self.clip_denoised is None else x0.clamp(-self.clip_denoised, self.clip_denoised)

    def split_output(self, output: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The denoiser's output as (noise residual, log-variance offset); the second is ``None`` without a learned
        variance."""
        if not self.schedule.learned_variance:
            return output, None
        return output[..., :1], output[..., 1:]

    def to_returns(self, u: torch.Tensor, location: torch.Tensor | None, target: bool = False) -> torch.Tensor:
        """The chain's output u_0 shifted by ``location`` (m(s, a), when the denoiser has one) and mapped back to raw
        returns (with the target statistics when ``target``)."""
        return self.normalizer.denormalize(u if location is None else u + location, target=target)

    def denoising_loss(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        target_return: torch.Tensor,
        *,
        update_normalizer: bool = True,
        t: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        location_target: torch.Tensor | None = None,
        target_clip: float | None = None,
        clip_anchor: torch.Tensor | None = None,
        target_clip_side: str = "both",
    ) -> torch.Tensor:
        """Eq. 10 per element, shape ``[*batch]``: || eps - eps_theta(sqrt(ab_t) y + sqrt(1 - ab_t) eps, t, s, a) ||^2
        with y the normalised ``target_return`` (shape ``[*batch, 1]``), t uniform over the T steps and
        eps standard normal (``t`` of shape ``[*batch]`` and ``noise`` like the target may be given). With a
        location head, eps_theta's input is centred: u_t = sqrt(ab_t) (y - m(s, a)) + sqrt(1 - ab_t) eps.
        ``location_target`` (raw returns, shaped like ``target_return``; ``None``: ``target_return``) is what the
        location regression fits; ``target_clip`` bounds both targets around m(s, a), or around ``clip_anchor`` (raw
        returns, shaped like ``target_return``) when it is given, on ``target_clip_side`` (see :meth:`centre`).

        In training mode, and unless ``update_normalizer=False``, the targets first update the
        normalisation statistics (the way batch norm updates its running statistics).
        """
        if target_return.shape != (*observation.shape[:-1], 1):
            raise ValueError(
                f"target_return has shape {tuple(target_return.shape)}; expected "
                f"{(*observation.shape[:-1], 1)} (the observation batch shape, then 1)."
            )
        if update_normalizer and self.training:
            self.normalizer.update_(target_return)
        y = self.normalizer.normalize(target_return.detach())
        location_y = None if location_target is None else self.normalizer.normalize(location_target.detach())
        anchor = None if clip_anchor is None else self.normalizer.normalize(clip_anchor.detach())
        error, chain_u = self.centre(y, self.denoiser.location(observation, action), location_y, target_clip, anchor,
                                     target_clip_side)
        if t is None:
            t = torch.randint(0, self.num_steps, y.shape[:-1], device=y.device)
        if noise is None:
            noise = torch.randn_like(y)
        x_t = self.schedule.q_sample(chain_u, t.unsqueeze(-1), noise)
        output = self.denoiser(x_t, t, observation, action)
        return self.denoising_terms(x_t, t.unsqueeze(-1), output, noise, chain_u, error)

    def denoising_terms(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        output: torch.Tensor,
        noise: torch.Tensor,
        chain_u: torch.Tensor,
        error: torch.Tensor,
    ) -> torch.Tensor:
        """The per-element loss from the denoiser's ``output`` at (x_t, t): eq. 10's squared noise error, with a learned
        variance its Gaussian negative log-likelihood of the x_0 error, and the location regression (:meth:`loss_terms`).

        The variance term, 0.5 (e^2 / v + log v) with e = u - clip(x-hat_0) (the chain's variable minus the denoised
        x_0 the reverse step uses, both detached), is minimised by v = E[e^2 | x_t, t, s, a], in a loss whose gradient
        has the same scale whatever the return law's width (a squared error on
        v would not: narrow laws would learn nothing). Its gradient reaches neither the noise residual's output nor u:
        only the variance output and the trunk the two outputs share. NPR-DPM (Bao et al., 2022) fits the same moment."""
        residual, variance_output = self.split_output(output)
        eps = self.noise_prediction(x_t, t, residual)
        loss = _distance(eps - noise, self.noise_loss).sum(-1)  # Eq. 10 (with "l2")
        if variance_output is not None:
            x0_error = (chain_u - self.clip(self.schedule.predict_start(x_t, t, eps))).detach()
            log_variance = self.schedule.x0_log_variance(variance_output, t)
            loss = loss + 0.5 * (x0_error.square() * (-log_variance).exp() + log_variance).sum(-1)
        return self.loss_terms(loss, error)

    def centre(
        self,
        y: torch.Tensor,
        location: torch.Tensor | None,
        location_y: torch.Tensor | None = None,
        clip: float | None = None,
        anchor: torch.Tensor | None = None,
        side: str = "both",
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The normalised target around the location, twice: the location regression's error ``location_y - m(s, a)``
        (``location_y`` defaults to ``y``), and the variable eq. 10 noises, ``u = y - m(s, a)`` (with
        ``detach_location`` without a gradient to m).

        ``clip`` (b, in *raw* return units; ``VDRLLoss(target_clip=)``) first moves both targets to within b of the
        location, m + clamp(y - m, -b, b) with m detached: DSAC-T's bounded TD error with a fixed bound. The clamp is
        taken here, in the normalised space (b / scale), so that it costs no second pass of the location net.
        ``anchor`` (normalised, broadcast against ``y``) replaces m as the clip's centre: ``VDRLLoss(target_clip_centre=
        "chain")``'s estimate of the critic's own mean, which needs no location head. ``side`` (``VDRLLoss(
        target_clip_side=)``): ``"both"`` clamps to [centre - b, centre + b], ``"above"`` only from above (min(y,
        centre + b): a windfall is bounded, a loss priced in full), ``"below"`` only from below."""
        if side not in CLIP_SIDES:
            raise ValueError(f"Unknown clip side {side!r}; allowed are {CLIP_SIDES}.")
        if anchor is not None and clip is None:
            raise ValueError("a clip anchor was given without target_clip: there is no clip to centre.")
        if clip is not None:
            if location is None and anchor is None:
                raise ValueError(f"target_clip={clip!r} needs a denoiser with a location head or a clip anchor: the "
                                 "target is clipped around m(s, a) or the anchor.")
            bound = clip / self.normalizer.scale
            anchor = location.detach() if anchor is None else anchor
            low, high = -bound if side != "above" else None, bound if side != "below" else None
            y = anchor + (y - anchor).clamp(low, high)
            location_y = None if location_y is None else anchor + (location_y - anchor).clamp(low, high)
        if location is None:
            return y, y
        u = y - location  # the chain's variable is u = y - m(s, a)
        error = u if location_y is None else location_y - location
        return error, (y - location.detach() if self.detach_location else u)

    def loss_terms(self, denoising: torch.Tensor, error: torch.Tensor) -> torch.Tensor:
        """Eq. 10's per-element term plus, with ``location_regression``, the location's squared ``error`` (the
        normalised location target minus m(s, a), see :meth:`centre`)."""
        if not self.location_regression:
            return denoising
        if self.location_loss == "smooth_l1":
            # SAC's Huber at 1 return unit on the de-normalised error, back in normalised units (/ scale^2).
            scale = self.normalizer.scale.detach()
            distance = _distance(error * scale, "smooth_l1") / scale.square()
        else:
            distance = error.square()
        return denoising + self.location_regression * distance.sum(-1)

    def noise_prediction(self, x_t: torch.Tensor, t: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        """eps_theta = k_t x_t + denoiser output, k_t = sqrt(1 - ab_t) / (ab_t s^2 + 1 - ab_t) with s = ``prior_std``:
        the exact noise prediction for N(0, s^2) data (k_t = sqrt(1 - ab_t) for the default s = 1).

        With s = 1 the first term is the exact noise prediction for N(0, 1) data, so the denoiser learns the
        departure of the (normalised) return distribution from N(0, 1), and a denoiser whose output
        layer starts at zero samples N(0, 1): the critic starts as a standard normal around the running
        mean of the targets. Without it, an untrained denoiser's errors are amplified by
        1 / sqrt(alpha_bar_T) (~200 for the cosine schedule), samples pile up at the clipping bounds,
        and targets built from them inflate the normaliser's scale, which widens the samples again:
        a feedback that drove return estimates to -1e5 within 100 updates in our tests. With s < 1 an untrained
        critic samples a law narrower than the spread of the targets over the whole batch (see ``prior_std``).
        """
        return self.prior_slope[t] * x_t + residual
