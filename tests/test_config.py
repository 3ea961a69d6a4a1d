"""Every bad value fails in validate_config, naming the key, before anything is built."""
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_vdrl.config import ConfigError, validate_config

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def config(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def test_default_config_is_valid_and_fast_to_check():
    cfg = config()
    start = time.perf_counter()
    validate_config(cfg)
    assert time.perf_counter() - start < 1.0


@pytest.mark.parametrize(
    "override, key",
    [
        ("env.name=Walker3d-v5", "env.name"),
        ("algo.name=ppo", "algo.name"),
        ("diffusion.steps=0", "diffusion.steps"),
        ("diffusion.schedule=quadratic", "diffusion.schedule"),
        ("optim.tau=0", "optim.tau"),
        ("optim.tau=1.5", "optim.tau"),
        ("optim.gamma=0", "optim.gamma"),
        ("optim.gamma=1.01", "optim.gamma"),
        ("replay_buffer.batch_size=0", "replay_buffer.batch_size"),
        ("replay_buffer.batch_size=2000000", "replay_buffer.batch_size"),
        ("collector.total_frames=-5", "collector.total_frames"),
        ("collector.init_random_frames=-1", "collector.init_random_frames"),
        ("collector.frames_per_batch=0", "collector.frames_per_batch"),
        ("eval.interval=0", "eval.interval"),
        ("checkpoint.interval=-10", "checkpoint.interval"),
        ("algo.selection=max", "algo.selection"),
        ("diffusion.max_beta=1.0", "diffusion.max_beta"),
        ("algo.coupling=paired", "algo.coupling"),
        ("algo.pessimism=-1", "algo.pessimism"),
        ("algo.pessimism=nan", "algo.pessimism"),
        ("algo.pessimism=inf", "algo.pessimism"),
        ("algo.pessimism=true", "algo.pessimism"),
        ("algo.denoising_coupling=paired", "algo.denoising_coupling"),
        ("algo.actor_coupling=paired", "algo.actor_coupling"),
        ("algo.antithetic_noise=2", "algo.antithetic_noise"),
        ("diffusion.location_head=maybe", "diffusion.location_head"),
        ("diffusion.location_regression=-0.5", "diffusion.location_regression"),
        ("diffusion.location_regression=[1]", "diffusion.location_regression"),
        ("diffusion.detach_location=1", "diffusion.detach_location"),
        ("diffusion.location_init=normal", "diffusion.location_init"),
        ("diffusion.location_target=mean", "diffusion.location_target"),
        ("diffusion.reverse_variance=tilde", "diffusion.reverse_variance"),
        ("diffusion.noise_loss=huber", "diffusion.noise_loss"),
        ("diffusion.location_loss=huber", "diffusion.location_loss"),
        ("diffusion.prior_std=0", "diffusion.prior_std"),
        ("diffusion.prior_std=.inf", "diffusion.prior_std"),
        ("diffusion.prior_std=-1", "diffusion.prior_std"),
        ("algo.num_value_nets=0", "algo.num_value_nets"),
        ("algo.num_samples=0", "algo.num_samples"),
        ("algo.policy_delay=0", "algo.policy_delay"),
        ("algo.target_samples=0", "algo.target_samples"),
        ("algo.targets_per_transition=0", "algo.targets_per_transition"),
        ("algo.target_policy=behaviour", "algo.target_policy"),
        ("algo.actor_critics=critics", "algo.actor_critics"),
        ("algo.actor_value=mean", "algo.actor_value"),
        ("algo.target_clip=0", "algo.target_clip"),
        ("algo.target_clip=-1.0", "algo.target_clip"),
        pytest.param("device=cuda", "device", marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is present")),
        ("device=tpu", "device"),
        ("network.critic_activation=swish2", "network.critic_activation"),
    ],
)
def test_bad_value_names_the_key(override, key):
    with pytest.raises(ConfigError, match=rf"config key {key}=.*must be"):
        validate_config(config(override))


@pytest.mark.parametrize(
    "algo, override, key",
    [
        ("td3", "algo.policy_delay=0", "algo.policy_delay"),
        ("td3", "algo.policy_noise=-0.1", "algo.policy_noise"),
        ("tqc", "algo.num_quantiles=0", "algo.num_quantiles"),
        ("tqc", "algo.top_quantiles_to_drop_per_net=25", "algo.top_quantiles_to_drop_per_net"),
    ],
)
def test_bad_baseline_value_names_the_key(algo, override, key):
    validate_config(config(f"algo={algo}"))
    with pytest.raises(ConfigError, match=rf"config key {key}=.*must be"):
        validate_config(config(f"algo={algo}", override))


def test_detach_location_without_a_location_regression_is_refused():
    with pytest.raises(ConfigError, match="diffusion.detach_location=true needs diffusion.location_regression > 0"):
        validate_config(config("diffusion.detach_location=true"))
    validate_config(config("diffusion.detach_location=true", "diffusion.location_regression=0.1"))  # accepted


def test_expected_location_target_without_a_location_regression_is_refused():
    with pytest.raises(ConfigError, match="diffusion.location_target=expected needs diffusion.location_regression > 0"):
        validate_config(config("diffusion.location_target=expected"))
    validate_config(config("diffusion.location_target=expected", "diffusion.location_regression=1.0"))  # accepted


def test_a_narrow_prior_with_an_adaptive_reverse_variance_is_refused():
    with pytest.raises(ConfigError, match="diffusion.prior_std=0.1 needs a constant reverse variance"):
        validate_config(config("diffusion.prior_std=0.1", "diffusion.reverse_variance=tweedie"))
    validate_config(config("diffusion.prior_std=0.1", "diffusion.reverse_variance=beta"))  # accepted


def test_actor_on_the_location_without_a_location_head_is_refused():
    with pytest.raises(ConfigError, match="actor_value=location needs diffusion.location_head=true"):
        validate_config(config("algo.actor_value=location", "diffusion.location_head=false"))
    validate_config(config("algo.actor_value=location"))  # accepted


def test_actor_on_the_median_with_a_learned_variance_is_refused():
    with pytest.raises(ConfigError, match="actor_value=median needs diffusion.reverse_variance other than 'learned'"):
        validate_config(config("algo.actor_value=median", "diffusion.reverse_variance=learned"))
    validate_config(config("algo.actor_value=median", "diffusion.reverse_variance=tweedie"))  # accepted


def _built_loss(*overrides: str):
    """The loss the recipe's factories build from a validated config."""
    from torchrl_vdrl.factories import make_actor, make_critic, make_env, make_loss

    cfg = config(*overrides)
    validate_config(cfg)
    env = make_env(cfg, 0)
    try:
        loss, _ = make_loss(cfg, make_actor(cfg, env, torch.device("cpu")), make_critic(cfg, env, torch.device("cpu")))
    finally:
        env.close()
    return loss


def test_target_clip_needs_a_location_regression_and_reaches_the_loss():
    with pytest.raises(ConfigError, match="target_clip needs diffusion.location_regression > 0"):
        validate_config(config("algo.target_clip=1.0"))
    assert _built_loss("env=InvertedPendulum", "algo.target_clip=2", "diffusion.location_regression=0.1").target_clip == 2.0


def test_chain_centred_target_clip_needs_no_location_regression_but_a_clip():
    with pytest.raises(ConfigError, match="target_clip_centre=chain needs algo.target_clip"):
        validate_config(config("algo.target_clip_centre=chain"))
    with pytest.raises(ConfigError, match="algo.target_clip_centre='median' is not allowed"):
        validate_config(config("algo.target_clip=1.0", "algo.target_clip_centre=median"))
    loss = _built_loss("env=InvertedPendulum", "algo.target_clip=1.0", "algo.target_clip_centre=chain")
    assert (loss.target_clip, loss.target_clip_centre, loss.critic.location_regression) == (1.0, "chain", 0.0)


def test_one_sided_target_clip_needs_a_clip_and_reaches_the_loss():
    with pytest.raises(ConfigError, match="target_clip_side=above needs algo.target_clip"):
        validate_config(config("algo.target_clip_side=above"))
    with pytest.raises(ConfigError, match="algo.target_clip_side='up' is not allowed"):
        validate_config(config("algo.target_clip=1.0", "algo.target_clip_centre=chain", "algo.target_clip_side=up"))
    loss = _built_loss("env=InvertedPendulum", "algo.target_clip=1.0", "algo.target_clip_centre=chain",
                       "algo.target_clip_side=above")
    assert (loss.target_clip, loss.target_clip_side) == (1.0, "above")


def test_huber_location_loss_without_a_location_regression_is_refused():
    with pytest.raises(ConfigError, match="location_loss=smooth_l1 needs diffusion.location_regression > 0"):
        validate_config(config("diffusion.location_loss=smooth_l1"))
    validate_config(config("diffusion.location_loss=smooth_l1", "diffusion.location_regression=0.1"))  # accepted


def test_location_regression_without_a_location_head_is_refused():
    with pytest.raises(ConfigError, match="location_regression=1.0 needs diffusion.location_head=true"):
        validate_config(config("diffusion.location_regression=1.0", "diffusion.location_head=false"))


def test_misspelled_key_is_refused_by_hydra():
    with pytest.raises(Exception, match="diffusion.stepz"):
        config("diffusion.stepz=10")


def _leaf_keys(node, prefix=""):
    for key, value in node.items():
        path = f"{prefix}{key}"
        if OmegaConf.is_dict(value):
            yield from _leaf_keys(value, path + ".")
        else:
            yield path


BAD_VALUES = ("not-a-value", -7, 0.5, None, [], "a/b", "")  # each key must refuse at least one of these


@pytest.mark.parametrize("algo", ["vdrl", "sac", "td3", "tqc"])
def test_every_config_key_is_validated(algo):
    """Every leaf of the composed config (hydra's own keys aside) refuses some bad value with its name."""
    base = config(f"algo={algo}")
    unchecked = []
    for key in _leaf_keys(OmegaConf.masked_copy(base, [k for k in base if k != "hydra"])):
        if key == "device" and torch.cuda.is_available():
            continue
        refused = False
        for bad in BAD_VALUES:
            cfg = config(f"algo={algo}")
            OmegaConf.update(cfg, key, bad, force_add=False)
            try:
                validate_config(cfg)
            except ConfigError as error:
                assert f"config key {key}=" in str(error), (key, bad, str(error))
                refused = True
                break
        if not refused:
            unchecked.append(key)
    assert not unchecked, f"keys that accept every bad value: {unchecked}"


def test_learned_reverse_variance_builds_a_denoiser_with_a_variance_output():
    from torchrl_vdrl.factories import make_critic, make_env

    cfg = config("env=InvertedPendulum", "diffusion.reverse_variance=learned")
    validate_config(cfg)
    env = make_env(cfg, 0)
    try:
        critic = make_critic(cfg, env, torch.device("cpu"))
    finally:
        env.close()
    assert critic.schedule.reverse_variance == "learned" and critic.noise_draws == cfg.diffusion.steps + 1
    assert critic.denoiser.learned_variance and critic.denoiser.body[-1].out_features == 2


def test_denoising_coupling_reaches_the_loss():
    assert _built_loss("env=InvertedPendulum").denoising_coupling == "independent"
    assert _built_loss("env=InvertedPendulum", "algo.denoising_coupling=shared").denoising_coupling == "shared"


def test_actor_coupling_reaches_the_loss():
    assert _built_loss("env=InvertedPendulum").actor_coupling == "shared"  # null: as algo.coupling
    loss = _built_loss("env=InvertedPendulum", "algo.actor_coupling=independent")
    assert loss.actor_coupling == "independent" and loss.coupling == "shared"


def test_pessimism_reaches_the_target():
    assert _built_loss("env=InvertedPendulum").sample_selection.pessimism == 1.0  # eq. 11's min
    assert _built_loss("env=InvertedPendulum", "algo.pessimism=4").sample_selection.pessimism == 4.0
    with pytest.raises(ConfigError, match="algo.pessimism=2.0 scales eq. 11's min and needs algo.selection=min, got mean"):
        validate_config(config("algo.pessimism=2.0", "algo.selection=mean"))


def test_actor_value_median_reaches_the_loss():
    loss = _built_loss("env=InvertedPendulum", "algo.actor_value=median")
    assert loss.actor_value == "median" and loss.median_schedule.reverse_variance == "ddim"
    assert loss.median_schedule.kind == loss.noise_schedule.kind == "cosine"


def test_antithetic_noise_reaches_the_loss():
    assert _built_loss("env=InvertedPendulum").antithetic_noise is False
    assert _built_loss("env=InvertedPendulum", "algo.antithetic_noise=true").antithetic_noise is True


def test_ddim_reverse_variance_reaches_the_critics_schedule():
    loss = _built_loss("env=InvertedPendulum", "diffusion.reverse_variance=ddim")
    schedule = loss.critic.schedule
    assert schedule.reverse_variance == "ddim" and loss.critic.noise_draws == 1
    assert all(step[4] == 0.0 for step in schedule.reverse_coefficients)  # no step noise


@pytest.mark.parametrize("loss_function", ["smooth_l1", "l2"])
def test_sac_critic_loss_function_reaches_torchrls_sacloss(loss_function):
    assert _built_loss("algo=sac", "env=InvertedPendulum", f"algo.loss_function={loss_function}").loss_function == loss_function
    with pytest.raises(ConfigError, match="config key algo.loss_function='huber'.*must be one of"):
        validate_config(config("algo=sac", "algo.loss_function=huber"))


def test_lower_mean_selection_needs_draws_to_compare_and_reaches_the_target():
    with pytest.raises(ConfigError, match="selection=lower_mean .* got algo.target_samples=1, allowed: 2 or more"):
        validate_config(config("algo.selection=lower_mean"))
    target = _built_loss("env=InvertedPendulum", "algo.selection=lower_mean", "algo.target_samples=4").sample_selection
    assert (target.selection, target.num_samples) == ("lower_mean", 4)


def test_max_beta_reaches_the_critics_schedule():
    loss = _built_loss("env=InvertedPendulum", "diffusion.max_beta=0.95")
    assert loss.critic.schedule.max_beta == 0.95
    assert loss.critic.schedule.betas.max().item() == pytest.approx(0.95)
