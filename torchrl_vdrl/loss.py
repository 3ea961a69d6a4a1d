"""Algorithm 1 of the paper as a TorchRL ``LossModule``: the critics' loss (eqs. 10-12), the actor's
loss (eq. 13) and, where the paper is silent, SAC's automatic entropy temperature (as in DSAC-T).
"""
from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictParams, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule, SoftUpdate
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator

from ._checks import check_count, check_positive_finite
from .critic import CLIP_SIDES, DiffusionCritic
from .denoiser import has_location_head
from .ensemble import check_coupling, ensemble_denoising_loss, ensemble_location, ensemble_sample
from .policy import check_entropy_actor, sample_action
from .schedule import NoiseSchedule
from .target import LOCATION_TARGETS, TARGET_POLICIES, SampleSelectionTarget

REDUCTIONS = ("mean", "sum", "none")
ACTOR_CRITICS = ("online", "target")  # whose return samples eq. 13 differentiates: the critics, or their Polyak targets
CLIP_CENTRES = ("location", "chain")  # what target_clip centres on: m_i(s, a), or critic i's noiseless chain at (s, a)
ACTOR_VALUES = ("samples", "location", "median")  # what eq. 13 maximises: the chain's samples, the locations, the medians


def _reset_parameters(module: nn.Module) -> None:
    for submodule in module.modules():
        if submodule is not module and hasattr(submodule, "reset_parameters"):
            submodule.reset_parameters()
    if hasattr(module, "reset_parameters"):
        module.reset_parameters()


class VDRLLoss(LossModule):
    r"""Value Diffusion RL (Hu et al.): a policy trained against N diffusion value distributions.

    Per batch of transitions (s, a, r, s', terminated):

    - **target** (eq. 11, :class:`SampleSelectionTarget`): a' from the *target* policy, one return
      sample from each *target* critic, the smallest kept: y = r + gamma (1 - terminated) min_i Z_i(s', a')
      (minus alpha log pi'(a'|s') with the entropy term).
    - ``loss_qvalue`` (eq. 10 / 12): the DDPM noise-prediction loss of every critic on y, summed over
      the critics. y first updates the shared return normaliser. Named as TorchRL names the loss of
      critics of (s, a) (``SACLoss``, ``TD3Loss``, ``TQCLoss``: ``loss_qvalue``; ``loss_value`` is for
      state-value critics), so that code written for those losses reads this one unchanged.
    - ``loss_actor`` (eq. 13): -min_i (1/K) sum_k Z_i^k(s, a) with a ~ pi(.|s) reparameterised and the K
      samples drawn through the whole reverse chain, so the gradient flows into a (plus alpha log pi(a|s)
      with the entropy term). The critics' weights are detached: no gradient reaches them.
    - ``loss_alpha``: SAC's temperature loss -log(alpha) (log pi(a|s) + target_entropy), with the entropy term only.

    The loss trains its own stacked copies of the critics (TorchRL's functional pattern): the critic
    objects passed in keep their initial weights; :meth:`get_critic` returns a trained one.

    As TorchRL's losses do: a loss mask in the batch (``("collector", "mask")``, ``"shifted_valid"`` or the
    ``set_loss_mask_key`` one) applies to every loss, diagnostic and the return statistics; a batch from a
    prioritised buffer (it carries ``priority_weight``) weights every loss and gets a per-sample TD error
    under ``td_error`` (``set_keys(priority=...)``), for ``update_tensordict_priority``.

    Targets of the critics *and* of the actor (Algorithm 1, lines 13-14) are created here, and target
    statistics of the return normaliser beside them; any TorchRL target updater moves all three together:
    ``loss.make_target_updater(tau=0.005)`` (a ``SoftUpdate``), ``SoftUpdate(loss, tau=...)`` or
    ``HardUpdate(loss, ...)`` built by hand.

    Choices where the paper is silent (each a switch):

    - ``entropy=True``: eq. 13 has no entropy term, but a Gaussian policy trained on it collapses; its
      ancestor DSAC-T uses SAC's soft objective with automatic temperature and target entropy -|A|.
      ``entropy=False`` gives eq. 13 as written, and is required for an actor without a distribution
      (a deterministic or a diffusion actor). log pi comes from the actor's distribution, scored on the
      same draw as the action (``torchrl_vdrl.policy``), whatever the actor writes.
    - ``num_samples=1``: the Monte-Carlo size of eq. 13's expectation. One reparameterised sample is an
      unbiased gradient of each critic's mean and keeps the update's cost at one chain per critic.
    - ``coupling="shared"``: eq. 11 takes the minimum over one sample of each target critic but does not
      say how the samples are drawn jointly. Drawn independently, the minimum is below the mean by about
      0.56 standard deviations of the return distribution at every bootstrap, and 1 / (1 - gamma)
      compounds it: on MDPs with known Q (``benchmarks/policy_evaluation.py``) the estimates settled far
      below the truth. Drawn from the same chain noise, each sample is still an exact draw of its critic,
      and the minimum only selects against the critics' disagreement, as TD3's clipped double Q does.
      ``coupling="independent"`` gives the independent draws. ``actor_coupling`` sets eq. 13's draws apart
      from eq. 11's: with independent draws there, the actor's min of one sample per critic sits below the
      critics' mean by a multiple of their spread, a penalty on the actions the critics are unsure of, while
      the critics' own targets (eq. 11, shared) stay unbiased.
    - return normalisation and x_0 clipping live in :class:`DiffusionCritic`, the denoiser's learned
      location m(s, a) (the second fix of the known-Q benchmark) in :class:`DenoisingMLP`.

    Args:
        actor_network: a TorchRL actor that writes ``action``: a ``ProbabilisticActor`` (e.g. ``TanhNormal``;
            the entropy term scores its distribution), or, with ``entropy=False``, a deterministic
            ``TensorDictModule`` or ``torchrl.modules.DiffusionActor``.
        value_network: one :class:`DiffusionCritic` (copied ``num_value_nets`` times, the copies
            re-initialised independently) or a list of ``num_value_nets`` separately built ones. The
            first critic's schedule and normaliser serve every member and every target copy.

    Keyword Args:
        num_value_nets: N, the number of critics (2 in the paper).
        selection: the target's selection rule, ``"min"`` (eq. 11), ``"mean"``, ``"independent"`` or ``"lower_mean"``
            (ours, after DSAC-T: one draw of the target critic whose mean over ``target_samples`` draws is lower; see
            :class:`SampleSelectionTarget`).
        pessimism: k, eq. 11's min of samples scaled about the critics' mean, mean_i Z_i - k (mean_i Z_i - min_i Z_i), in
            the target only (1: eq. 11 exactly; any other k, ours, needs ``selection="min"``; see
            :class:`SampleSelectionTarget`). With shared coupling a pessimism about the critics' disagreement.
        coupling: ``"shared"``: the N critics sample from the same chain noise, in the target, the actor
            loss and ``q_estimate`` (see above); ``"independent"``: separate noise per critic.
        actor_coupling: eq. 13's coupling when it differs from eq. 11's (``None``: ``coupling``, in the actor loss
            too). ``"independent"`` with ``coupling="shared"`` (ours, an ablation) draws the actor's samples from
            separate noise per critic, so its min over critics is a pessimism scaled by their spread, and leaves
            eq. 11's target, and so the critics' estimate, as ``coupling`` draws it.
        denoising_coupling: how eq. 10's noise level t and noise epsilon are drawn for the N critics:
            ``"independent"`` (one draw per critic, as N separately trained DDPMs would draw them) or ``"shared"``
            (ours, an ablation: one draw for all, common random numbers, so that the critics' stochastic gradients
            differ by their weights alone). Each critic's loss is eq. 10 either way; only the critics' joint noise
            differs, and with it how far apart they drift, which eq. 11's minimum turns into pessimism.
        antithetic_noise: ours (off by default): eq. 10 scores each draw (t, epsilon) twice, with epsilon and -epsilon,
            and averages the pair (antithetic variates, see :func:`ensemble_denoising_loss`). The same objective, eq.
            10's expectation, with less gradient noise: the noise term that eq. 10's gradient carries even where the
            critic fits its targets exactly cancels within each pair, so Adam's normalised steps move the fit faster
            while it is far from its targets. Costs a second denoiser pass of eq. 10 (not of the reverse chains).
        num_samples: K, return samples per critic in the actor loss.
        target_samples: draws per target critic averaged into its Z_i(s', a') before eq. 11's selection (1: the
            paper's single sample; see :class:`SampleSelectionTarget`); with ``selection="lower_mean"`` the draws
            that estimate each critic's mean for the choice (2 or more).
        targets_per_transition: M, independent eq. 11 targets drawn for every transition (a', the target chains'
            noise, and eq. 10's t and epsilon drawn anew for each), each its own eq. 10 term, averaged. 1: the
            paper's single draw. M > 1 (ours) is the same objective -- eq. 10's expectation over the sampled
            target, estimated with M draws instead of one -- so the critic still learns the target's distribution,
            with less gradient noise per transition; it costs M target chains and M denoising terms per update.
        target_policy: where eq. 11's a' comes from: ``"target"`` (Algorithm 1: the Polyak-averaged target policy)
            or ``"online"`` (ours, an ablation: the current policy, as TorchRL's ``SACLoss`` samples it).
        location_target: what the critics' location regression (``DiffusionCritic(location_regression=w > 0)``)
            fits: ``"sampled"``, eq. 11's sampled target y, or ``"expected"`` (ours, an ablation after DSAC-T's
            expected value substituting): the same bootstrap on the target critics' *locations* m_i(s', a') instead of
            their samples (:class:`SampleSelectionTarget`'s ``location_target_key``), so that the mean the samples
            centre on learns from a target without the return noise of the critics' own spread, as a regression
            critic's does. Eq. 10 still fits the sampled y: the critic still learns the target's distribution.
            ``"expected"`` needs ``location_regression > 0``, else ``ValueError``.
        actor_critics: whose samples eq. 13 differentiates: ``"online"`` (the critics being trained, as SAC and DSAC-T
            do) or ``"target"`` (an ablation: their Polyak-averaged copies, de-normalised with the target statistics;
            eq. 13 as printed writes the expectation under Z_theta-bar_i, with eq. 12's variable Z(s', a'), so the bar
            may be carried over from eq. 12). Either way no gradient reaches a critic.
        actor_value: what the actor maximises: ``"samples"`` (eq. 13: return samples drawn through the whole reverse
            chain) or ``"location"`` (ours, a diagnostic ablation after DSAC-T, whose actor maximises its critic's
            mean): min over critics of their locations m_i(s, a), no chain run, so the action gradient is the
            location's slope alone, not the chain's. It needs a denoiser with a location head, else ``ValueError``.
            ``"median"`` (ours, an ablation): min over critics of the median of each critic's learned return law, read
            as DDIM's deterministic chain from x_T = 0 (:meth:`NoiseSchedule.deterministic`), a robust readout of the
            same critics (a median moves less with a law's tail than its mean), after the finding that the Huber
            critic loss of TorchRL's ``SACLoss`` is what leads on InvertedPendulum. The critics still learn eq. 10 on
            eq. 11's sampled target; only what the actor maximises changes. Measured: no gain there (the learned laws'
            medians lie within about one return unit of their means at the policy's actions; ``docs/results.md``).
            Not with a learned reverse variance (``ValueError``).
        target_clip: b, in raw return units, or ``None`` (the paper: eq. 10 fits eq. 11's target as it is). With b, critic
            i fits m_i(s, a) + clamp(y - m_i(s, a), -b, b), y clipped to within b of its own location (ours, after DSAC-T's
            bounded TD error, whose bound is 3 running standard deviations of its critic; here a fixed b, for the
            bound of TorchRL's ``SACLoss`` Huber loss at 1). For the mean a critic learns it is the Huber loss at b: a target
            beyond b pulls as one at b. The distribution it learns is then that of the clipped target, no wider than
            about b around m: a return law wider than b is not learned. Centred on m it needs ``location_regression > 0``
            (what makes m the critic's mean estimate), else ``ValueError``; the reported ``target_return`` stays eq. 11's.
        target_clip_centre: what ``target_clip`` centres on: ``"location"`` (m_i(s, a), above) or ``"chain"`` (ours):
            critic i's own reverse chain at (s, a) run without noise (x_T = 0, no noise added at any step), one extra
            chain per update without a gradient. For a law symmetric about its mean this noiseless chain ends at the
            mean (the chain keeps the symmetry), so the clip bounds the target around the critic's *own* mean estimate
            whatever the location learned: the Huber fixed point of a Huber-loss critic, with no location regression
            needed (a noisy draw as the centre would not do: the law would reproduce its own spread). Needs ``target_clip``.
        target_clip_side: which targets ``target_clip`` moves: ``"both"`` (as above), ``"above"`` (ours: only those more
            than b above the centre, min(y, centre + b): a windfall pulls as one of b, a loss is fitted in full, a
            one-sided Huber loss and so a pessimist about rare gains) or ``"below"`` (only those more than b below: an
            optimist about rare losses). Needs ``target_clip``.
        entropy: whether to add SAC's entropy term with automatic temperature (see above); needs an actor
            with a distribution (``get_dist``), else ``ValueError``.
        alpha_init: initial temperature.
        target_entropy: the temperature's target; ``"auto"`` is -|A|.
        gamma: discount of the TD(0) value estimator (0.99 when ``None``).
        reduction: ``"mean"``, ``"sum"`` or ``"none"`` over the batch.
        check_finite: raise ``FloatingPointError`` when a target return is NaN or infinite. It costs one
            host sync per call; a training loop that checks its metrics once per batch can turn it off.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule, NormalParamExtractor
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
        >>> from torchrl_vdrl import DenoisingMLP, DiffusionCritic, NoiseSchedule, VDRLLoss
        >>> net = torch.nn.Sequential(MLP(in_features=3, out_features=4, num_cells=[32]), NormalParamExtractor())
        >>> actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True)
        >>> critic = DiffusionCritic(DenoisingMLP(3, 2, num_cells=(32, 32)), NoiseSchedule(10))
        >>> loss = VDRLLoss(actor, critic)
        >>> updater = loss.make_target_updater(tau=0.005)  # a torchrl.objectives.SoftUpdate
        >>> data = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(8, 3), "reward": torch.randn(8, 1),
        ...              "done": torch.zeros(8, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_qvalue']
        >>> (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
        >>> updater.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read and written by the loss; change them with ``set_keys``.

        Attributes:
            action: the action taken in the data, and the key actors write. Defaults to ``"action"``.
            value: where the selected next-state return is handed to the value estimator.
                Defaults to ``"state_value"``.
            value_target: where the target return is written. Defaults to ``"value_target"``.
            location_target: where the expected-value target of the location regression is written
                (``location_target="expected"``). Defaults to ``"location_target"``.
            reward, done, terminated: the ``"next"`` entries read by the value estimator.
            priority: where the per-sample TD error is written for a prioritised buffer. Defaults to ``"td_error"``.
            priority_weight: the importance weights a prioritised buffer writes; when the batch has them the
                losses are weighted and the TD error is written. Defaults to ``"priority_weight"``.
        """

        action: NestedKey = "action"
        value: NestedKey = "state_value"
        value_target: NestedKey = "value_target"
        location_target: NestedKey = "location_target"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    value_network: nn.Module
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams
    return_normalizer_params: TensorDictParams
    target_return_normalizer_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: DiffusionCritic | Sequence[DiffusionCritic],
        *,
        num_value_nets: int = 2,
        selection: str = "min",
        pessimism: float = 1.0,
        coupling: str = "shared",
        actor_coupling: str | None = None,
        denoising_coupling: str = "independent",
        antithetic_noise: bool = False,
        num_samples: int = 1,
        target_samples: int = 1,
        targets_per_transition: int = 1,
        target_policy: str = "target",
        location_target: str = "sampled",
        actor_critics: str = "online",
        actor_value: str = "samples",
        target_clip: float | None = None,
        target_clip_centre: str = "location",
        target_clip_side: str = "both",
        entropy: bool = True,
        alpha_init: float = 1.0,
        target_entropy: float | str = "auto",
        gamma: float | None = None,
        reduction: str = "mean",
        check_finite: bool = True,
    ) -> None:
        super().__init__()
        check_count("num_value_nets", num_value_nets)
        check_count("num_samples", num_samples)
        check_count("targets_per_transition", targets_per_transition)
        if target_policy not in TARGET_POLICIES:
            raise ValueError(f"Unknown target_policy {target_policy!r}; allowed are {TARGET_POLICIES}.")
        if actor_critics not in ACTOR_CRITICS:
            raise ValueError(f"Unknown actor_critics {actor_critics!r}; allowed are {ACTOR_CRITICS}.")
        if reduction not in REDUCTIONS:
            raise ValueError(f"Unknown reduction {reduction!r}; allowed reductions are {REDUCTIONS}.")
        if not alpha_init > 0:
            raise ValueError(f"alpha_init must be > 0, got {alpha_init!r}.")
        if gamma is not None and not 0 < gamma <= 1:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma!r}.")
        if actor_value not in ACTOR_VALUES:
            raise ValueError(f"Unknown actor_value {actor_value!r}; allowed are {ACTOR_VALUES}.")
        check_coupling(coupling)
        if actor_coupling is not None:
            check_coupling(actor_coupling, "actor_coupling")
        check_coupling(denoising_coupling, "denoising_coupling")
        if not isinstance(antithetic_noise, bool):
            raise ValueError(f"antithetic_noise must be True or False, got {antithetic_noise!r}.")
        critics = self._ensemble_members(value_network, num_value_nets)
        if actor_value == "location" and not has_location_head(critics[0].denoiser):
            raise ValueError("actor_value='location' needs a denoiser with a location head (location_head=True).")
        if actor_value == "median" and critics[0].schedule.learned_variance:
            raise ValueError("actor_value='median' needs a reverse variance that is not 'learned': the median is read "
                             "from the deterministic chain, which has no use for the denoiser's variance output.")
        if target_clip is not None:
            check_positive_finite("target_clip", target_clip, "(raw return units) or None")
            if target_clip_centre == "location" and not critics[0].location_regression:
                raise ValueError(
                    "target_clip needs critics with location_regression > 0: the target is clipped around the critics' "
                    "locations m_i(s, a), which only the location regression makes their mean estimates "
                    "(or target_clip_centre='chain', which needs no location)."
                )
        if target_clip_centre not in CLIP_CENTRES:
            raise ValueError(f"Unknown target_clip_centre {target_clip_centre!r}; allowed are {CLIP_CENTRES}.")
        if target_clip_centre != "location" and target_clip is None:
            raise ValueError(f"target_clip_centre={target_clip_centre!r} needs target_clip: there is no clip to centre.")
        if target_clip_side not in CLIP_SIDES:
            raise ValueError(f"Unknown target_clip_side {target_clip_side!r}; allowed are {CLIP_SIDES}.")
        if target_clip_side != "both" and target_clip is None:
            raise ValueError(f"target_clip_side={target_clip_side!r} needs target_clip: there is no clip to side.")
        self.target_clip = None if target_clip is None else float(target_clip)
        self.target_clip_centre = target_clip_centre
        self.target_clip_side = target_clip_side
        if location_target not in LOCATION_TARGETS:
            raise ValueError(f"Unknown location_target {location_target!r}; allowed are {LOCATION_TARGETS}.")
        if location_target == "expected" and not critics[0].location_regression:
            raise ValueError(
                "location_target='expected' needs critics with location_regression > 0 (the location regression is "
                "what fits it); got location_regression=0."
            )
        self.location_target = location_target
        self.coupling = coupling
        self.actor_coupling = coupling if actor_coupling is None else actor_coupling
        self.denoising_coupling = denoising_coupling
        self.antithetic_noise = antithetic_noise
        self.num_value_nets = num_value_nets
        self.num_samples = num_samples
        self.targets_per_transition = targets_per_transition
        self.target_policy = target_policy
        self.actor_critics = actor_critics
        self.actor_value = actor_value
        self.reduction = reduction
        self.check_finite = check_finite
        self._gamma = gamma

        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        # Only the denoisers are stacked: schedule and normaliser are shared (see ensemble.py). Separately
        # built members keep their own initialisation (expand_dim on one module would re-draw them).
        self.convert_to_functional(
            [critic.denoiser for critic in critics], "value_network", expand_dim=num_value_nets, create_target_params=True
        )
        critic = critics[0]
        self.__dict__["critic"] = critic
        # Registered so that state_dict and .to() carry them; they are the first critic's own modules.
        self.noise_schedule = critic.schedule
        if actor_value == "median":  # the same betas, DDIM's steps: x_T = 0 maps onto the learned law's median
            self.median_schedule = critic.schedule.deterministic()
        self.return_normalizer = critic.normalizer
        # The normaliser's statistics as a source / target pair: any TorchRL target updater stepping this loss
        # moves the target statistics with the target weights (see ReturnNormalizer).
        self.return_normalizer_params = critic.normalizer.statistics
        self.target_return_normalizer_params = critic.normalizer.target_statistics
        self._has_update_associated["return_normalizer"] = False

        self.entropy = bool(entropy)
        if self.entropy:
            check_entropy_actor(actor_network)
            if target_entropy == "auto":
                target_entropy = -float(critic.denoiser.action_dim)
            self.register_buffer("target_entropy", torch.tensor(float(target_entropy)))
            self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha_init)))
        self.__dict__["sample_selection"] = SampleSelectionTarget(
            actor_network, critic, selection=selection, pessimism=pessimism, coupling=coupling, num_samples=target_samples,
            value_estimator=self.value_estimator,
            **self._target_keys()
        )

    def make_target_updater(self, tau: float = 0.005) -> SoftUpdate:
        """TorchRL's ``SoftUpdate`` at rate tau for the critics', the actor's and the return statistics' targets."""
        if not 0 < tau <= 1:
            raise ValueError(f"tau must lie in (0, 1], got {tau!r}.")
        return SoftUpdate(self, tau=tau)

    def get_critic(self, index: int = 0, *, target: bool = False) -> DiffusionCritic:
        """A standalone :class:`DiffusionCritic` with the trained weights of critic ``index`` (its target
        copy's with ``target=True``), on the loss's device and dtype, sharing no tensor with the loss.

        The critics given to the constructor keep their initial weights: like every TorchRL objective
        (``LossModule.get_stateful_net``), the loss trains its own stacked copies. The copy carries the
        schedule and the return normaliser's current statistics; draw from a target copy with
        ``sample(..., target=True)``, which de-normalises with the target statistics.
        """
        if not 0 <= index < self.num_value_nets:
            raise IndexError(f"critic index {index} is out of range: the loss has {self.num_value_nets} critics.")
        params = self.target_value_network_params if target else self.value_network_params
        critic = copy.deepcopy(self.critic)
        state = {".".join(key): value.detach().clone() for key, value in params[index].items(True, True)}
        critic.denoiser.load_state_dict(state, assign=True)  # assign: keep the loss's dtype and device
        return critic

    @staticmethod
    def _ensemble_members(value_network, num_value_nets: int) -> list[DiffusionCritic]:
        if isinstance(value_network, DiffusionCritic):
            copies = [copy.deepcopy(value_network) for _ in range(num_value_nets - 1)]
            for member in copies:
                _reset_parameters(member.denoiser)
            return [value_network, *copies]
        critics = list(value_network)
        if not all(isinstance(c, DiffusionCritic) for c in critics):
            raise TypeError("value_network must be a DiffusionCritic or a sequence of DiffusionCritic.")
        if len(critics) != num_value_nets:
            raise ValueError(f"Got {len(critics)} critics but num_value_nets={num_value_nets}; they must match.")
        steps = {c.num_steps for c in critics}
        if len(steps) != 1:
            raise ValueError(f"All critics must share one number of diffusion steps, got {sorted(steps)}.")
        return critics

    def _target_keys(self) -> dict:
        keys = self.tensor_keys
        return {"action_key": keys.action, "value_key": keys.value, "value_target_key": keys.value_target,
                "location_target_key": keys.location_target if self.location_target == "expected" else None}

    # ----------------------------------------------------------------------------- TorchRL plumbing
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value=self.tensor_keys.value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        selection = self.__dict__.get("sample_selection")
        if selection is not None:
            for name, key in self._target_keys().items():
                setattr(selection, name, key)
        self._in_keys = None

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams) -> VDRLLoss:
        if self._gamma is not None:
            hyperparams.setdefault("gamma", self._gamma)
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self,
            value_type,
            supported=(ValueEstimators.TD0,),
            tensor_keys={
                "value_target": self.tensor_keys.value_target,
                "value": self.tensor_keys.value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=None,
            **hp,
        )
        return self

    def _make_vmap(self) -> None:
        """Nothing to rebuild on ``set_vmap_randomness``: the ensemble reads ``vmap_randomness`` at every call."""

    @property
    def in_keys(self) -> list[NestedKey]:
        if getattr(self, "_in_keys", None) is None:
            keys = self.tensor_keys
            observation = self.critic.in_keys[0]
            actor_keys = list(self.actor_network.in_keys)
            self._in_keys = sorted(
                {keys.action, observation, *actor_keys, ("next", observation), ("next", keys.reward),
                 ("next", keys.done), ("next", keys.terminated), *[("next", k) for k in actor_keys]},
                key=str,
            )
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_qvalue", "loss_actor", "q_estimate", "target_return"]
        if self.entropy:
            keys += ["loss_alpha", "alpha", "entropy"]
        return keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        raise AttributeError("VDRLLoss.out_keys are fixed by its configuration.")

    @property
    def _alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    # ----------------------------------------------------------------------------- the losses
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        present = set(tensordict.keys(True, True))
        missing = [key for key in self.in_keys if key not in present]
        if missing:
            raise KeyError(f"VDRLLoss: the input lacks the keys {missing}; it reads {self.in_keys} (see set_keys).")
        denoiser = self.critic.denoiser
        observation_key = self.critic.in_keys[0]
        for key, size, name in (
            (observation_key, denoiser.observation_dim, "observation_dim"),
            (("next", observation_key), denoiser.observation_dim, "observation_dim"),
            (self.tensor_keys.action, denoiser.action_dim, "action_dim"),
        ):
            shape = tensordict.get(key).shape
            if shape[-1:] != (size,):
                raise ValueError(f"VDRLLoss: {key!r} has shape {tuple(shape)}, but the critic expects {name}={size}.")
        loss_qvalue, value_info = self.value_loss(tensordict)
        loss_actor, actor_info = self.actor_loss(tensordict)
        if "td_error" in value_info:
            tensordict.set(self.tensor_keys.priority, value_info["td_error"])
        out = {
            "loss_qvalue": loss_qvalue,
            "loss_actor": loss_actor,
            "q_estimate": self._reduce_diagnostic(actor_info["q_estimate"], tensordict),
            "target_return": self._reduce_diagnostic(value_info["target_return"], tensordict),
        }
        if self.entropy:
            log_prob = actor_info["log_prob"]
            out["loss_alpha"] = self.alpha_loss(log_prob, tensordict)
            out["alpha"] = self._alpha.expand(log_prob.shape) if self.reduction == "none" else self._alpha
            out["entropy"] = self._reduce_diagnostic(-log_prob, tensordict)
        batch_size = tensordict.batch_size if self.reduction == "none" else []
        return TensorDict(out, batch_size=batch_size)

    def _reduce_diagnostic(self, value: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """A batch mean over the valid elements (the loss mask's), unweighted; ``reduction="none"``: as is."""
        return value if self.reduction == "none" else self._reduce_loss(value, tensordict, reduction="mean")

    def _valid(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor | None:
        """The loss mask TorchRL's ``_reduce_loss`` would apply (``("collector", "mask")``, ``"shifted_valid"``, or
        the key set with ``set_loss_mask_key``), as a ``[*batch]`` boolean; ``None`` without one."""
        mask = None
        for key in self._loss_mask_keys():
            found = tensordict.get(key, default=None)
            if found is not None:
                found = self._expand_loss_mask(found, torch.empty(shape, device="meta"))
                mask = found if mask is None else mask & found
        return mask

    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Eq. 10 on the eq. 11 target, summed over the critics; per element ``[*batch]`` before reduction."""
        keys = self.tensor_keys
        batch_size = tensordict.batch_size
        draws = self.targets_per_transition
        target_td = tensordict.select(*self.sample_selection.in_keys, strict=False)
        if draws > 1:
            # M targets per transition, a leading batch dimension: every draw of a', of the target chains and of
            # eq. 10's (t, epsilon) below is independent across it.
            target_td = target_td.expand(draws, *batch_size).clone()
        self.draw_targets(target_td)
        independent = self.sample_selection.selection == "independent"
        valid = self._valid(tensordict, batch_size)
        # [M, *batch, 1] with M draws, else [*batch, 1]; [N, ...] first with independent selection
        target, scored = self._prepared_target(target_td.get(keys.value_target), independent, valid, "the target return")
        location_target = None
        if self.location_target == "expected":
            location_target, _ = self._prepared_target(
                target_td.get(keys.location_target), independent, valid, "the location target"
            )
        if self.training:
            self.return_normalizer.update_(scored)
        observation = tensordict.get(self.critic.in_keys[0])
        action = tensordict.get(keys.action)
        # Each of the M targets is scored on the transition's own (s, a).
        scored_inputs = (observation, action) if draws == 1 else (observation.expand(draws, *observation.shape),
                                                                  action.expand(draws, *action.shape))
        clip_anchor = None
        if self.target_clip_centre == "chain":
            clip_anchor = self._chain_centre(observation, action)
            clip_anchor = clip_anchor if draws == 1 else clip_anchor.unsqueeze(1).expand(-1, draws, *clip_anchor.shape[1:])
        loss = ensemble_denoising_loss(
            self.critic, self.value_network_params, *scored_inputs, target, per_member_targets=independent,
            location_target=location_target, target_clip=self.target_clip, clip_anchor=clip_anchor,
            target_clip_side=self.target_clip_side, coupling=self.denoising_coupling, antithetic=self.antithetic_noise,
            randomness=self.vmap_randomness,
        ).sum(0)
        if draws > 1:
            # The M-sample estimate of eq. 10's expectation over the target, per transition.
            loss = loss.mean(0)
            target = target.mean(1 if independent else 0)
        target_mean = target.mean(0) if independent else target
        info = {"target_return": target_mean.squeeze(-1)}
        weights = self._maybe_get_priority_weight(tensordict)
        if weights is not None:
            info["td_error"] = self._td_error(observation, action, target)
        return self._reduce_loss(loss, tensordict, weights=weights), info

    @property
    def next_action_params(self) -> TensorDictBase:
        """The policy weights eq. 11's a' is drawn with: the Polyak target policy's, or the current one's
        (``target_policy``)."""
        return self.target_actor_network_params if self.target_policy == "target" else self.actor_network_params

    def draw_targets(self, target_td: TensorDictBase) -> TensorDictBase:
        """Writes eq. 11's sampled target (and, with ``location_target="expected"``, its expected-value counterpart) into
        ``target_td`` with the loss's own target critics, eq. 11 policy (``target_policy``), temperature and estimator,
        as :meth:`value_loss` fits it (before any ``target_clip``); ``[*batch, N, 1]`` with ``selection="independent"``.
        Also what ``benchmarks/td_errors.py`` measures the TD errors against."""
        # The estimator the loss holds now: make_value_estimator's, or one assigned to loss.value_estimator.
        self.sample_selection.value_estimator = self.value_estimator
        return self.sample_selection(
            target_td,
            value_params=self.target_value_network_params,
            actor_params=self.next_action_params,
            alpha=self._alpha if self.entropy else None,
            randomness=self.vmap_randomness,
        )

    def _prepared_target(
        self, value: torch.Tensor, independent: bool, valid: torch.Tensor | None, what: str
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A target as eq. 10 takes it (one per critic first with ``independent`` selection, masked elements zeroed)
        and its valid elements, checked finite."""
        if independent:
            value = value.movedim(-2, 0)  # [N, (M,) *batch, 1]: one target per critic
        if valid is not None:
            # Masked elements (padding) neither count nor poison: zeroed before the loss (a NaN there would
            # reach the gradient through torch.where), left out of the check and of the statistics.
            value = torch.where(valid.unsqueeze(-1), value, torch.zeros_like(value))
        scored = value if valid is None else value[..., valid, :]
        if self.check_finite:
            self._check_finite(scored, what)
        return value, scored

    @torch.no_grad()
    def _chain_centre(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every critic's noiseless reverse chain at (s, a), raw returns ``[N, *batch, 1]``: the centre of the law it
        has learned (``target_clip_centre="chain"``)."""
        return self._noiseless_chains(self.value_network_params, observation, action)

    def _noiseless_chains(self, params: TensorDictBase, observation: torch.Tensor, action: torch.Tensor, *,
                          target: bool = False, schedule: NoiseSchedule | None = None) -> torch.Tensor:
        """Every critic's reverse chain (the critic's own steps, or ``schedule``'s) with all its noise at zero, raw
        returns ``[N, *batch, 1]``; differentiable in ``action``, the critics' weights detached."""
        n, batch = self.num_value_nets, observation.shape[:-1]
        draws = (self.critic.schedule if schedule is None else schedule).noise_draws
        noise = observation.new_zeros(1, draws, 1, *batch, 1).expand(n, -1, -1, *batch, -1)
        return ensemble_sample(self.critic, params.detach(), observation, action, noise=noise, target=target,
                               randomness=self.vmap_randomness, schedule=schedule)[:, 0]

    @torch.no_grad()
    def _td_error(self, observation: torch.Tensor, action: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """|y - Z_i(s, a)| per sample, the largest over the critics (as ``SACLoss``), with one return draw per
        critic as its estimate of the mean: unbiased, its noise the critic's own spread. One extra chain per
        update, drawn only for batches from a prioritised buffer (those that carry priority weights)."""
        samples = ensemble_sample(self.critic, self.value_network_params.detach(), observation, action, coupling=self.coupling,
                                  randomness=self.vmap_randomness)
        return (target - samples[:, 0]).abs().amax(0).squeeze(-1)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Eq. 13 (plus the entropy term): -min_i mean_k Z_i^k(s, a), a ~ pi(.|s)."""
        keys = self.tensor_keys
        actor_td = tensordict.select(*self.actor_network.in_keys, strict=False).copy()
        # LossModule runs losses in deterministic mode; eq. 13's expectation is over a ~ pi: sample_action samples.
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            action, log_prob = sample_action(self.actor_network, actor_td, keys.action, with_log_prob=self.entropy)
        observation = tensordict.get(self.critic.in_keys[0])
        target = self.actor_critics == "target"
        params = self.target_value_network_params if target else self.value_network_params
        if self.actor_value == "median":  # DDIM's chain from x_T = 0, N(0, 1)'s median
            values = self._noiseless_chains(params, observation, action, target=target, schedule=self.median_schedule)
        elif self.actor_value == "location":
            values = ensemble_location(self.critic, params.detach(), observation, action, target=target,
                                       randomness=self.vmap_randomness)
        else:
            values = ensemble_sample(
                self.critic, params.detach(), observation, action, self.num_samples, target=target,
                coupling=self.actor_coupling, randomness=self.vmap_randomness,
            ).mean(1)
        q_estimate = values.min(0).values.squeeze(-1)  # Eq. 13: min over critics (of the MC mean, the locations or medians)
        loss = -q_estimate
        info = {"q_estimate": q_estimate.detach()}
        if self.entropy:
            loss = loss + self._alpha * log_prob
            info["log_prob"] = log_prob.detach()
        return self._reduce_loss(loss, tensordict, weights=self._maybe_get_priority_weight(tensordict)), info

    def alpha_loss(self, log_prob: torch.Tensor, tensordict: TensorDictBase | None = None) -> torch.Tensor:
        """SAC's temperature loss; reaches ``log_alpha`` only. With the batch's ``tensordict``, its loss mask and
        priority weights apply, as to the other losses."""
        loss = -self.log_alpha * (log_prob + self.target_entropy)
        weights = None if tensordict is None else self._maybe_get_priority_weight(tensordict)
        return self._reduce_loss(loss, tensordict, weights=weights)

    @staticmethod
    def _check_finite(value: torch.Tensor, what: str) -> None:
        # A NaN target silently poisons both critics for good: stop at the first one.
        if not torch.isfinite(value).all():
            raise FloatingPointError(f"VDRLLoss: {what} is not finite (NaN or inf); check rewards and observations.")

    # ----------------------------------------------------------------------------- estimates
    @torch.no_grad()
    def q_estimate(
        self, observation: torch.Tensor, action: torch.Tensor, num_samples: int = 16, *, target: bool = False
    ) -> torch.Tensor:
        """The estimated Q(s, a), shape ``[*batch]``: min over critics of the mean of ``num_samples`` draws."""
        params = self.target_value_network_params if target else self.value_network_params
        samples = ensemble_sample(self.critic, params, observation, action, num_samples, target=target, coupling=self.coupling,
                                  randomness=self.vmap_randomness)
        return samples.mean(1).min(0).values.squeeze(-1)
