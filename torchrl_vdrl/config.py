"""Validation of the recipe's config, before anything is built.

Every check names the key, the bad value and what is allowed, and all of them together take
microseconds: a typo fails at start, not at hour 7. Unknown keys are Hydra's to reject (the config is
in struct mode), unknown ``env=``/``algo=`` options too (Hydra lists the available ones).
"""
from __future__ import annotations

from numbers import Number
from typing import Any

from .critic import CLIP_SIDES, LOSS_SHAPES
from .denoiser import LOCATION_INITS
from .ensemble import COUPLINGS
from .loss import ACTOR_CRITICS, ACTOR_VALUES, CLIP_CENTRES
from .schedule import ADAPTIVE_VARIANCES, REVERSE_VARIANCES, SCHEDULE_KINDS
from .target import LOCATION_TARGETS, SELECTION_RULES, TARGET_POLICIES

ALGORITHMS = ("vdrl", "sac", "td3", "tqc")
SAC_LOSS_FUNCTIONS = ("smooth_l1", "l2", "l1")  # TorchRL's distance_loss for the SAC critics


class ConfigError(ValueError):
    """A config value that is not allowed; the message names the key."""


def _get(cfg: Any, key: str) -> Any:
    node = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def _check(cfg: Any, key: str, ok, allowed: str) -> None:
    value = _get(cfg, key)
    try:
        good = ok(value)
    except TypeError:
        good = False
    if not good:
        raise ConfigError(f"config key {key}={value!r} is not allowed: it must be {allowed}.")


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number(value: Any) -> bool:
    return isinstance(value, Number) and not isinstance(value, bool)


def _positive_finite(value: Any) -> bool:
    return _number(value) and 0 < value < float("inf")


def validate_config(cfg: Any) -> None:
    """Raises :class:`ConfigError` on the first bad value of a recipe config."""
    _check(cfg, "algo.name", lambda v: v in ALGORITHMS, f"one of {ALGORITHMS}")
    _check(cfg, "env.name", _known_env, "a registered gymnasium id such as Walker2d-v5")
    _check(cfg, "env.label", lambda v: isinstance(v, str) and v != "" and "/" not in v, "a non-empty name without '/'")
    _check(cfg, "seed", _integer, "an integer")
    _check(cfg, "resume", lambda v: v is None or (isinstance(v, str) and v != ""), "null or a run directory")
    for key in ("compile", "cudagraphs", "replay_buffer.on_disk", "diffusion.normalize_returns", "diffusion.location_head",
                "diffusion.detach_location"):
        _check(cfg, key, lambda v: isinstance(v, bool), "true or false")
    _check(cfg, "debug.nan_reward_at_frame", lambda v: v is None or (_integer(v) and v >= 0), "null or an integer >= 0")
    _check(cfg, "device", _device, "'auto', 'cpu', 'cuda' or 'cuda:<index>', and CUDA must be present for cuda")
    for key in ("collector.total_frames", "collector.frames_per_batch"):
        _check(cfg, key, lambda v: _integer(v) and v > 0, "a positive integer")
    _check(cfg, "collector.init_random_frames", lambda v: _integer(v) and v >= 0, "an integer >= 0")
    _check(cfg, "replay_buffer.capacity", lambda v: _integer(v) and v > 0, "a positive integer")
    capacity = cfg.replay_buffer.capacity
    _check(cfg, "replay_buffer.batch_size", lambda v: _integer(v) and 1 <= v <= capacity,
           f"an integer between 1 and replay_buffer.capacity={capacity}")
    _check(cfg, "optim.tau", lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]")
    _check(cfg, "optim.gamma", lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]")
    _check(cfg, "optim.utd_ratio", lambda v: _number(v) and v > 0, "a number > 0")
    for key in ("optim.actor_lr", "optim.critic_lr", "optim.alpha_lr"):
        _check(cfg, key, lambda v: _number(v) and v > 0, "a number > 0")
    _check(cfg, "diffusion.steps", lambda v: _integer(v) and v >= 1, "an integer >= 1")
    _check(cfg, "diffusion.schedule", lambda v: v in SCHEDULE_KINDS, f"one of {SCHEDULE_KINDS}")
    if "max_beta" in cfg.diffusion:  # absent from runs saved before the key existed
        _check(cfg, "diffusion.max_beta", lambda v: _number(v) and 0 < v < 1, "a number in (0, 1)")
    if "reverse_variance" in cfg.diffusion:
        _check(cfg, "diffusion.reverse_variance", lambda v: v in REVERSE_VARIANCES, f"one of {REVERSE_VARIANCES}")
    _check(cfg, "diffusion.location_init", lambda v: v in LOCATION_INITS, f"one of {LOCATION_INITS}")
    _check(cfg, "diffusion.clip_denoised", lambda v: v is None or (_number(v) and v > 0), "a number > 0 or null")
    _check(cfg, "diffusion.location_regression", lambda v: _number(v) and v >= 0, "a number >= 0")
    if cfg.diffusion.location_regression and not cfg.diffusion.location_head:
        raise ConfigError(
            f"diffusion.location_regression={cfg.diffusion.location_regression!r} needs diffusion.location_head=true "
            "(it is a loss on the location head); set it to 0 without one."
        )
    if cfg.diffusion.detach_location and not cfg.diffusion.location_regression:
        raise ConfigError(
            "diffusion.detach_location=true needs diffusion.location_regression > 0 (the location head would learn "
            "from nothing); set a weight or leave it false."
        )
    if "location_target" in cfg.diffusion:
        _check(cfg, "diffusion.location_target", lambda v: v in LOCATION_TARGETS, f"one of {LOCATION_TARGETS}")
        if cfg.diffusion.location_target == "expected" and not cfg.diffusion.location_regression:
            raise ConfigError(
                "diffusion.location_target=expected needs diffusion.location_regression > 0 (the location regression "
                "is what fits it); set a weight or leave it sampled."
            )
    if "noise_loss" in cfg.diffusion:
        _check(cfg, "diffusion.noise_loss", lambda v: v in LOSS_SHAPES, f"one of {LOSS_SHAPES}")
    if "prior_std" in cfg.diffusion:
        _check(cfg, "diffusion.prior_std", _positive_finite, "a finite number > 0")
        if cfg.diffusion.prior_std != 1 and cfg.diffusion.get("reverse_variance", "posterior") in ADAPTIVE_VARIANCES:
            raise ConfigError(
                f"diffusion.prior_std={cfg.diffusion.prior_std!r} needs a constant reverse variance per step, not "
                f"diffusion.reverse_variance={cfg.diffusion.reverse_variance} (its prior is N(0, 1) data's); set 1.0."
            )
    if "location_loss" in cfg.diffusion:
        _check(cfg, "diffusion.location_loss", lambda v: v in LOSS_SHAPES, f"one of {LOSS_SHAPES}")
        if cfg.diffusion.location_loss != "l2" and not cfg.diffusion.location_regression:
            raise ConfigError(
                f"diffusion.location_loss={cfg.diffusion.location_loss} needs diffusion.location_regression > 0 (the "
                "regression it applies to); set a weight or leave it l2."
            )
    _check(cfg, "diffusion.normalizer_momentum", lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]")
    _check(cfg, "diffusion.time_embed_dim", lambda v: _integer(v) and v >= 2 and v % 2 == 0, "an even integer >= 2")
    _check(cfg, "algo.num_value_nets", lambda v: _integer(v) and v >= 1, "an integer >= 1")
    if cfg.algo.name == "vdrl":
        _check(cfg, "algo.selection", lambda v: v in SELECTION_RULES, f"one of {SELECTION_RULES}")
        _check(cfg, "algo.coupling", lambda v: v in COUPLINGS, f"one of {COUPLINGS}")
        if "pessimism" in cfg.algo:  # absent from runs saved before the key existed
            _check(cfg, "algo.pessimism", lambda v: _number(v) and 0 <= v < float("inf"), "a finite number >= 0")
            if cfg.algo.pessimism != 1 and cfg.algo.selection != "min":
                raise ConfigError(f"algo.pessimism={cfg.algo.pessimism!r} scales eq. 11's min and needs algo.selection=min, "
                                  f"got {cfg.algo.selection}; set algo.pessimism=1.0 or algo.selection=min.")
        if cfg.algo.get("actor_coupling") is not None:  # null: eq. 13 draws as eq. 11 does
            _check(cfg, "algo.actor_coupling", lambda v: v in COUPLINGS, f"null or one of {COUPLINGS}")
        if "denoising_coupling" in cfg.algo:  # absent from runs saved before the key existed
            _check(cfg, "algo.denoising_coupling", lambda v: v in COUPLINGS, f"one of {COUPLINGS}")
        if "antithetic_noise" in cfg.algo:  # absent from runs saved before the key existed
            _check(cfg, "algo.antithetic_noise", lambda v: isinstance(v, bool), "true or false")
        _check(cfg, "algo.num_samples", lambda v: _integer(v) and v >= 1, "an integer >= 1")
        _check(cfg, "algo.entropy", lambda v: isinstance(v, bool), "true or false")
        if "target_policy" in cfg.algo:
            _check(cfg, "algo.target_policy", lambda v: v in TARGET_POLICIES, f"one of {TARGET_POLICIES}")
        if "actor_critics" in cfg.algo:
            _check(cfg, "algo.actor_critics", lambda v: v in ACTOR_CRITICS, f"one of {ACTOR_CRITICS}")
        if "actor_value" in cfg.algo:
            _check(cfg, "algo.actor_value", lambda v: v in ACTOR_VALUES, f"one of {ACTOR_VALUES}")
            if cfg.algo.actor_value == "location" and not cfg.diffusion.location_head:
                raise ConfigError("algo.actor_value=location needs diffusion.location_head=true (the location it maximises).")
            if cfg.algo.actor_value == "median" and cfg.diffusion.get("reverse_variance", "posterior") == "learned":
                raise ConfigError("algo.actor_value=median needs diffusion.reverse_variance other than 'learned' (the median "
                                  "is read from the deterministic chain, which does not use the variance output).")
        centre = cfg.algo.get("target_clip_centre", "location")  # absent from runs saved before the key existed
        if "target_clip_centre" in cfg.algo:
            _check(cfg, "algo.target_clip_centre", lambda v: v in CLIP_CENTRES, f"one of {CLIP_CENTRES}")
            if centre != "location" and cfg.algo.get("target_clip") is None:
                raise ConfigError(f"algo.target_clip_centre={centre} needs algo.target_clip (the clip it centres); set "
                                  "a bound or leave the centre at location.")
        if "target_clip_side" in cfg.algo:  # absent from runs saved before the key existed
            _check(cfg, "algo.target_clip_side", lambda v: v in CLIP_SIDES, f"one of {CLIP_SIDES}")
            if cfg.algo.target_clip_side != "both" and cfg.algo.get("target_clip") is None:
                raise ConfigError(f"algo.target_clip_side={cfg.algo.target_clip_side} needs algo.target_clip (the clip "
                                  "it sides); set a bound or leave the side at both.")
        if cfg.algo.get("target_clip") is not None:
            _check(cfg, "algo.target_clip", _positive_finite, "null or a finite number > 0")
            if centre == "location" and not cfg.diffusion.location_regression:
                raise ConfigError(
                    "algo.target_clip needs diffusion.location_regression > 0 (the target is clipped around the critics' "
                    "locations, which the regression makes their mean estimates); set a weight, leave it null, or centre "
                    "it on the critics' own chains (algo.target_clip_centre=chain)."
                )
        for key in ("policy_delay", "target_samples", "targets_per_transition"):
            if key in cfg.algo:  # absent from runs saved before the key existed: they resume with 1
                _check(cfg, f"algo.{key}", lambda v: _integer(v) and v >= 1, "an integer >= 1")
        if cfg.algo.selection == "lower_mean" and cfg.algo.get("target_samples", 1) < 2:
            raise ConfigError(f"algo.selection=lower_mean compares the target critics' means over algo.target_samples "
                              f"draws each; got algo.target_samples={cfg.algo.get('target_samples', 1)}, allowed: 2 or more.")
    if cfg.algo.name == "td3":  # the one algorithm without an entropy temperature
        for key in ("algo.policy_noise", "algo.noise_clip", "algo.exploration_sigma"):
            _check(cfg, key, lambda v: _number(v) and v >= 0, "a number >= 0")
        _check(cfg, "algo.policy_delay", lambda v: _integer(v) and v >= 1, "an integer >= 1")
    else:
        _check(cfg, "algo.alpha_init", lambda v: _number(v) and v > 0, "a number > 0")
    if cfg.algo.name == "sac" and "loss_function" in cfg.algo:
        _check(cfg, "algo.loss_function", lambda v: v in SAC_LOSS_FUNCTIONS, f"one of {SAC_LOSS_FUNCTIONS}")
    if cfg.algo.name == "tqc":
        _check(cfg, "algo.num_quantiles", lambda v: _integer(v) and v >= 1, "an integer >= 1")
        quantiles = cfg.algo.num_quantiles
        _check(cfg, "algo.top_quantiles_to_drop_per_net", lambda v: _integer(v) and 0 <= v < quantiles,
               f"an integer in [0, algo.num_quantiles={quantiles})")
    for key in ("network.actor_cells", "network.critic_cells"):
        _check(cfg, key, lambda v: len(v) > 0 and all(_integer(c) and c > 0 for c in v), "a non-empty list of positive integers")
    from .factories import ACTIVATIONS

    for key in ("network.actor_activation", "network.critic_activation"):
        _check(cfg, key, lambda v: str(v).lower() in ACTIVATIONS, f"one of {sorted(ACTIVATIONS)}")
    for key in ("eval.interval", "eval.episodes", "eval.q_samples", "checkpoint.interval", "checkpoint.keep"):
        _check(cfg, key, lambda v: _integer(v) and v > 0, "a positive integer")
    _check(cfg, "eval.tail_tolerance", lambda v: _number(v) and 0 < v < 1, "a number in (0, 1)")
    if cfg.cudagraphs:
        _check(cfg, "device", lambda v: _device(v) and str(v).startswith(("cuda", "auto")) and _cuda(), "a CUDA device for cudagraphs=true")


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def _device(value: Any) -> bool:
    if value in ("auto", "cpu"):
        return True
    if isinstance(value, str) and (value == "cuda" or (value.startswith("cuda:") and value[5:].isdigit())):
        return _cuda()
    return False


def _known_env(name: Any) -> bool:
    import gymnasium as gym

    return isinstance(name, str) and name in gym.envs.registry
