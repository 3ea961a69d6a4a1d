"""The sample-selection target of double value diffusion (eq. 11):

    T^pi Z(s, a) = r + gamma (1 - terminated) [ min_i Z_i(s', a') - alpha log pi'(a' | s') ],
    a' ~ pi'(. | s') the target policy, Z_i(s', a') one sample of the i-th *target* critic.

The entropy term is not in the paper; it is DSAC-T's soft target and is present only when the loss
passes an ``alpha``. Bootstrapping uses ``terminated``, not ``done``: a time-limit truncation still
bootstraps from s'. The discounting itself is TorchRL's TD(0) value estimator, which also reads MultiStep's
``steps_to_next_obs`` (n-step data: gamma^n).
"""
from __future__ import annotations

import math
from contextlib import nullcontext

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives.value import TD0Estimator, ValueEstimatorBase

from ._checks import check_count
from .critic import DiffusionCritic
from .denoiser import has_location_head
from .ensemble import check_coupling, ensemble_location, ensemble_sample
from .policy import sample_action

SELECTION_RULES = ("min", "mean", "independent", "lower_mean")
# What the location regression fits: eq. 11's sampled target, or its expected-value counterpart (DSAC-T)
LOCATION_TARGETS = ("sampled", "expected")
TARGET_POLICIES = ("target", "online")  # where a' comes from: the Polyak target policy (Algorithm 1), or the current one


class SampleSelectionTarget(TensorDictModuleBase):
    """Computes the bootstrapped target return of eq. 11 and writes it to ``value_target_key``.

    Args:
        actor_network: the policy module; it must write ``action_key``, and have a distribution
            (``get_dist``) when ``alpha`` is used. It is called on the ``"next"`` sub-tensordict, in random
            exploration mode (see ``torchrl_vdrl.policy``).
        value_network: the :class:`DiffusionCritic` that gives the structure of the target critics.

    Keyword Args:
        selection: ``"min"`` (the paper): the lower of the N target samples; ``"mean"``: their average
            (an ablation without sample selection); ``"independent"``: each critic bootstraps from its
            own target sample, written with shape ``[*batch, N, 1]``; ``"lower_mean"`` (ours, after DSAC-T's twin
            value distributions, which bootstrap from the distribution whose mean is lower): one draw of the target
            critic whose mean at (s', a') is the lower, each critic's mean estimated from ``num_samples`` further draws
            on the same chain noise. The min of single samples also selects against the places where two coupled
            chains cross (one critic lower on some noise draws, the other on others), so it takes more off the target
            than the critics' disagreement about their means; this rule takes only the latter, and the target is still
            an exact draw of one critic, independent of the draws that chose it.
        coupling: ``"shared"`` (ours): the N target critics draw their samples from the same chain noise,
            so that the minimum selects against their disagreement, not against the return's spread;
            ``"independent"``: separate noise per critic. The paper does not say which; see
            ``torchrl_vdrl.ensemble`` for why it matters.
        pessimism: k in y's next value mean_i Z_i - k (mean_i Z_i - min_i Z_i), with ``selection="min"`` only. 1 (the
            default) is eq. 11's min exactly, 0 the critics' mean (``selection="mean"``). Any other k is ours, an ablation
            after the tunable pessimism of TOP (Moskovitz et al., 2021: the twin critics' mean minus beta times half their
            gap, TD3's clipped double Q at beta = 1): with ``coupling="shared"`` the N samples differ only by the
            critics' disagreement, so k scales a pessimism about what the critics do not know, not about the return's
            spread (which independent draws would add). Measured on the runs' own critics (``benchmarks/td_errors.py``),
            independent draws take 2-8 times the shared min off the target on the pendulums and Hopper, 10-23 times on
            the known-Q chains; yet at k = 4 the coin chain settles 6.9% low (the default +1.6%) and InvertedPendulum
            balances 3 seeds of 4 within 10k (independent draws 4, the default none; ``docs/results.md``).
        num_samples: K, the draws of each target critic whose mean stands for its Z_i(s', a') (1, eq. 11: one
            sample each). K > 1 is ours, an ablation: the target's noise from the critics' own spread falls as
            1 / sqrt(K), and with it the distribution the critic learns narrows toward the reward's randomness.
            With ``"lower_mean"`` the K draws only choose the critic (K >= 2, else ``ValueError``), and the target
            is one more draw of it, so the distribution the critic learns keeps its width.
        value_estimator: the TorchRL estimator that discounts; defaults to TD(0) with gamma = 0.99.
        action_key, value_key, value_target_key: tensordict keys. ``value_key`` is where the
            selected next-state value is handed to the estimator.
        target_statistics: de-normalise the target critics' samples with the normaliser's target
            statistics (``True``, for Polyak-averaged target weights) or its online ones.
        location_target_key: where to write, besides eq. 11's sample, its *expected-value* counterpart
            r + gamma (1 - terminated) [sel_i m_i(s', a') - alpha log pi'(a' | s')], the same a' and selection
            rule applied to the target critics' locations m_i (the means their samples centre on) instead of
            their samples: DSAC-T's expected value substituting, the target of a regression critic (ours; the
            location regression of ``VDRLLoss(location_target="expected")``). ``None``: not computed.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_vdrl import DenoisingMLP, DiffusionCritic, NoiseSchedule
        >>> critics = [DiffusionCritic(DenoisingMLP(3, 2, (32, 32)), NoiseSchedule(10)) for _ in range(2)]
        >>> actor = TensorDictModule(torch.nn.Linear(3, 2), ["observation"], ["action"])
        >>> params = TensorDict.from_modules(*[c.denoiser for c in critics])
        >>> data = TensorDict({"next": {"observation": torch.randn(4, 3), "reward": torch.ones(4, 1),
        ...     "done": torch.zeros(4, 1, dtype=torch.bool), "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        >>> SampleSelectionTarget(actor, critics[0])(data, value_params=params)["value_target"].shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        value_network: DiffusionCritic,
        *,
        selection: str = "min",
        coupling: str = "shared",
        pessimism: float = 1.0,
        num_samples: int = 1,
        value_estimator: ValueEstimatorBase | None = None,
        action_key: NestedKey = "action",
        value_key: NestedKey = "state_value",
        value_target_key: NestedKey = "value_target",
        target_statistics: bool = True,
        location_target_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        if location_target_key is not None and not has_location_head(value_network.denoiser):
            raise ValueError("location_target_key needs a critic whose denoiser has a location head.")
        self.location_target_key = location_target_key
        self.target_statistics = target_statistics
        if selection not in SELECTION_RULES:
            raise ValueError(f"Unknown selection rule {selection!r}; allowed rules are {SELECTION_RULES}.")
        self.selection = selection
        check_coupling(coupling)
        self.coupling = coupling
        if isinstance(pessimism, bool) or not (isinstance(pessimism, (int, float)) and 0 <= pessimism < math.inf):
            raise ValueError(f"pessimism must be a finite number >= 0, got {pessimism!r}.")
        if pessimism != 1 and selection != "min":
            raise ValueError(f"pessimism={pessimism!r} scales eq. 11's min and needs selection='min', got {selection!r}; "
                             "set pessimism=1 or selection='min'.")
        self.pessimism = float(pessimism)
        check_count("num_samples", num_samples)
        if selection == "lower_mean" and num_samples < 2:
            raise ValueError(f"selection='lower_mean' compares the critics' means over num_samples draws each; got "
                             f"num_samples={num_samples}, allowed: 2 or more (VDRLLoss's target_samples).")
        self.num_samples = num_samples
        self.actor_network = actor_network
        self.value_network = value_network
        self.value_estimator = value_estimator if value_estimator is not None else TD0Estimator(gamma=0.99, value_network=None)
        self.action_key = action_key
        self.value_target_key = value_target_key
        self.value_estimator.set_keys(value=value_key)
        self.out_keys = [value_target_key] + ([] if location_target_key is None else [location_target_key])

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.value_estimator.tensor_keys
        observation_key = self.value_network.in_keys[0]
        next_keys = {*self.actor_network.in_keys, observation_key, keys.reward, keys.done, keys.terminated}
        # TorchRL's MultiStep writes steps_to_next_obs (optional: absent for one-step data); TD(0) then
        # discounts the bootstrap by gamma^n.
        return [("next", key) for key in next_keys] + [keys.steps_to_next_obs]

    def select(self, next_samples: torch.Tensor) -> torch.Tensor:
        """Applies the selection rule to ``[N, *batch, 1]`` values (eq. 11 for ``"min"``, scaled by ``pessimism``).
        ``"lower_mean"`` chooses between draws in :meth:`forward`; on the locations of the expected-value target it takes
        their minimum, as ``"min"`` does."""
        if self.selection == "min" and self.pessimism != 1:
            mean = next_samples.mean(0)
            return mean - self.pessimism * (mean - next_samples.min(0).values)
        if self.selection in ("min", "lower_mean"):
            return next_samples.min(0).values
        if self.selection == "mean":
            return next_samples.mean(0)
        return next_samples

    def next_action(
        self, tensordict: TensorDictBase, actor_params: TensorDictBase | None = None, *, with_log_prob: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """a' ~ pi'(. | s') at ``tensordict["next"]`` and its log-probability (``None`` without ``with_log_prob``), with
        ``actor_params`` as the policy's weights (``None``: the actor module as it is)."""
        next_td = tensordict.get("next").select(*self.actor_network.in_keys, strict=False).copy()
        params_context = actor_params.to_module(self.actor_network, preserve_module_state=False) if actor_params is not None else nullcontext()
        # a' ~ pi'(. | s'): the paper samples the next action (a' ~ pi_phi-bar), so exploration is on.
        with params_context:
            return sample_action(self.actor_network, next_td, self.action_key, with_log_prob=with_log_prob)

    @torch.no_grad()
    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        value_params: TensorDictBase,
        actor_params: TensorDictBase | None = None,
        alpha: torch.Tensor | None = None,
        randomness: str = "error",
    ) -> TensorDictBase:
        """Writes the target to ``tensordict[value_target_key]`` and returns ``tensordict``.

        Args:
            value_params: the N target critics' denoiser weights, stacked along dim 0.
            actor_params: the target policy's weights (``None``: the actor module as it is).
            alpha: the entropy temperature of the soft target; ``None`` leaves the entropy term out.
            randomness: ``torch.vmap``'s randomness on the ensemble's reference path (``VDRLLoss`` passes its
                ``vmap_randomness``); see :func:`~torchrl_vdrl.ensemble.ensemble_sample`.
        """
        next_action, next_log_prob = self.next_action(tensordict, actor_params, with_log_prob=alpha is not None)
        next_observation = tensordict.get(("next", self.value_network.in_keys[0]))
        lower_mean = self.selection == "lower_mean"
        draws_per_critic = self.num_samples + 1 if lower_mean else self.num_samples  # the target's own draw and K
        draws = ensemble_sample(
            self.value_network, value_params, next_observation, next_action, draws_per_critic,
            target=self.target_statistics, coupling=self.coupling, randomness=randomness,
        )  # [N, K, *batch, 1]
        if lower_mean:
            # DSAC-T's twin selection: draw 0 of the critic whose mean over the other K draws is lower.
            chosen = draws[:, 1:].mean(1).argmin(0, keepdim=True)  # [1, *batch, 1]
            next_value = draws[:, 0].gather(0, chosen)[0]
        else:
            # Eq. 11: sample selection, over one draw per critic (or the mean of num_samples)
            next_value = self.select(draws.mean(1))
        next_values = {self.value_target_key: next_value}
        if self.location_target_key is not None:
            # The same rule on the means the target critics' samples centre on: a bootstrap without return noise.
            next_values[self.location_target_key] = self.select(ensemble_location(
                self.value_network, value_params, next_observation, next_action, target=self.target_statistics,
                randomness=randomness,
            ))
        for key, next_value in next_values.items():
            if alpha is not None:
                next_value = next_value - alpha * next_log_prob.unsqueeze(-1)
            tensordict.set(key, self._discount(tensordict, next_value))
        return tensordict

    def _discount(self, tensordict: TensorDictBase, next_value: torch.Tensor) -> torch.Tensor:
        """r + gamma (1 - terminated) next_value through the value estimator; ``[*batch, N, 1]`` for per-critic values."""
        if self.selection == "independent":
            expanded = tensordict.expand(next_value.shape[0], *tensordict.batch_size)
            return self.value_estimator.value_estimate(expanded, next_value=next_value).movedim(0, -2)
        return self.value_estimator.value_estimate(tensordict, next_value=next_value)
