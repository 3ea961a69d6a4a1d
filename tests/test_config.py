"""Every bad value fails in validate_config, naming the key, before anything is built."""
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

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
        ("algo.num_value_nets=0", "algo.num_value_nets"),
        ("algo.num_samples=0", "algo.num_samples"),
        ("device=cuda", "device"),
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


def test_misspelled_key_is_refused_by_hydra():
    with pytest.raises(Exception, match="diffusion.stepz"):
        config("diffusion.stepz=10")
