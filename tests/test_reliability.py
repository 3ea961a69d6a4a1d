"""Checkpoints, resume, signals, divergence and determinism of the real recipe."""
import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from torchrl_vdrl.checkpoint import capture_state, latest_checkpoint, load_checkpoint, restore_state, save_checkpoint
from torchrl_vdrl.factories import make_actor, make_critic, make_env, make_loss, make_optimizers, make_replay_buffer

from .conftest import load_recipe
from .conftest import ROOT
from .test_recipe import TINY, only_run_dir, run_in_process, run_recipe, scalars

CONF = str(ROOT / "conf")


def _objects(cfg, scratch):
    env = make_env(cfg, 0)
    actor = make_actor(cfg, env, torch.device("cpu"))
    loss, updater = make_loss(cfg, actor, make_critic(cfg, env, torch.device("cpu")))
    return env, loss, updater, make_optimizers(cfg, loss), make_replay_buffer(cfg, torch.device("cpu"), scratch)


def test_resume_restores_every_tensor_exactly(tmp_path):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY)
    torch.manual_seed(0)
    env, loss, updater, optimizers, buffer = _objects(cfg, str(tmp_path / "a"))
    buffer.extend(env.rollout(150, break_when_any_done=False).reshape(-1))  # InvertedPendulum resets as it falls
    for _ in range(3):
        out = loss(buffer.sample())
        for opt in optimizers.values():
            opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        for opt in optimizers.values():
            opt.step()
        updater.step()
    saved = capture_state(loss, optimizers, 150, cfg.env.name)
    path = save_checkpoint(tmp_path / "run", 150, saved, buffer)
    expected_rng = torch.get_rng_state(), np.random.get_state(), random.getstate()
    torch.rand(10), np.random.rand(10), random.random()  # move the RNGs on: restore must bring them back

    torch.manual_seed(123)
    _, fresh, _, fresh_optimizers, fresh_buffer = _objects(cfg, str(tmp_path / "b"))
    frames = restore_state(load_checkpoint(path, fresh_buffer), fresh, fresh_optimizers)
    assert frames == 150
    assert torch.equal(torch.get_rng_state(), expected_rng[0])
    numpy_state = np.random.get_state()
    assert numpy_state[0] == expected_rng[1][0] and np.array_equal(numpy_state[1], expected_rng[1][1])
    assert numpy_state[2:] == expected_rng[1][2:] and random.getstate() == expected_rng[2]
    for key, value in loss.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value), key
    assert any("return_normalizer.count" in k and v.item() == 3 for k, v in fresh.state_dict().items())
    for name, opt in optimizers.items():
        saved_state, restored_state = opt.state_dict(), fresh_optimizers[name].state_dict()
        assert saved_state["state"], name  # the optimisers stepped: an empty state would compare vacuously
        assert saved_state["param_groups"] == restored_state["param_groups"], name
        assert saved_state["state"].keys() == restored_state["state"].keys(), name
        for index, a in saved_state["state"].items():
            b = restored_state["state"][index]
            assert a.keys() == b.keys()
            for k in a:
                assert torch.equal(torch.as_tensor(a[k]), torch.as_tensor(b[k])), (name, index, k)
    assert len(fresh_buffer) == len(buffer) == 150
    stored, restored = buffer[:], fresh_buffer[:]
    for key in stored.keys(True, True):
        assert torch.equal(stored[key], restored[key]), key


def test_sigkill_during_a_checkpoint_write_keeps_the_previous_one(tmp_path):
    child = textwrap.dedent(f"""
        import torch
        from torchrl_vdrl.checkpoint import save_checkpoint
        def state(x):
            return {{"loss": {{"x": x}}, "optimizers": {{}}, "frames": x.numel(), "rng": {{}}, "env": "Pendulum-v1"}}
        save_checkpoint({str(tmp_path)!r}, 1, state(torch.ones(3)))
        print("first", flush=True)
        while True:  # a large state: the kill lands while it is being written
            save_checkpoint({str(tmp_path)!r}, 2, state(torch.randn(100_000_000)))
    """)
    process = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "first"
    tmp_dir = tmp_path / "checkpoints" / "step_000000000002.tmp"
    deadline = time.time() + 60
    while not (tmp_dir / "state.pt").exists() and time.time() < deadline:
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    process.wait()
    latest = latest_checkpoint(tmp_path)
    assert latest is not None
    assert latest.name in ("step_000000000001", "step_000000000002")
    state = load_checkpoint(latest)  # whichever is latest is complete
    assert state["loss"]["x"].numel() == state["frames"] in (3, 100_000_000)
    save_checkpoint(tmp_path, 3, {"x": torch.zeros(1)})  # the next save sweeps the half-written one
    assert not list((tmp_path / "checkpoints").glob("*.tmp"))


def test_sigterm_stops_cleanly_and_the_run_resumes(tmp_path):
    args = [*TINY, "collector.total_frames=3000", "checkpoint.interval=100000", "eval.interval=100000"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RL_WARNINGS": "False"}
    process = subprocess.Popen([sys.executable, str(ROOT / "recipes" / "vdrl.py"), *args], cwd=tmp_path, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    while time.time() < deadline and not list((tmp_path / "outputs").rglob("events.*")):
        time.sleep(0.2)
    time.sleep(4)  # into the learning phase
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    assert "Stopped by SIGTERM" in stderr and "resume=" in stderr
    run_dir = only_run_dir(tmp_path / "outputs")
    stopped_at = int(latest_checkpoint(run_dir).name[5:])
    assert 0 < stopped_at < 3000
    result = run_recipe([f"resume={run_dir}", "collector.total_frames=3000"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert int(latest_checkpoint(run_dir).name[5:]) == 3000


def test_nan_in_a_batch_stops_the_run_naming_the_step(tmp_path):
    result = run_recipe([*TINY, "debug.nan_reward_at_frame=250", "checkpoint.interval=200"], tmp_path)
    assert result.returncode != 0
    assert "Divergence at frame 300" in result.stderr and "loss_qvalue" in result.stderr
    run_dir = only_run_dir(tmp_path / "outputs")
    assert latest_checkpoint(run_dir).name == "step_000000000200"  # the last good one, not overwritten


def test_same_seed_gives_the_same_run(tmp_path, tiny_run):
    result = run_recipe(TINY, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    logs = [scalars(tiny_run.dir), scalars(only_run_dir(tmp_path / "outputs"))]
    for tag in ("train/loss_value", "train/loss_actor", "train/q_estimate", "eval/return_mean", "eval/q_bias"):
        a, b = (torch.tensor(log[tag], dtype=torch.float64) for log in logs)
        assert a.shape == b.shape and a.numel() and torch.equal(a, b), tag


def test_replay_buffer_on_disk_lives_under_the_run_dir_and_resumes(tmp_path):
    result = run_recipe([*TINY, "replay_buffer.on_disk=true", "collector.total_frames=200"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    run_dir = only_run_dir(tmp_path / "outputs")
    assert list((run_dir / "replay_buffer").rglob("*.memmap"))
    result = run_recipe([f"resume={run_dir}", "collector.total_frames=400"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert int(latest_checkpoint(run_dir).name[5:]) == 400


def test_resume_for_another_env_is_refused(tiny_run):
    with pytest.raises(SystemExit, match="written for env 'InvertedPendulum-v5', not env.name='Pendulum-v1'"):
        run_in_process([f"resume={tiny_run.dir}", "env=Pendulum"])


def test_a_run_written_before_a_config_key_existed_resumes_with_its_default(tiny_run, tmp_path):
    """A key added to conf/ after the run was written takes today's default; the saved values, the env's and
    the algorithm's included, still win."""
    run_dir = tmp_path / "old_run"
    shutil.copytree(tiny_run.dir, run_dir)
    saved = OmegaConf.load(run_dir / "config.yaml")
    del saved.diffusion["location_regression"]
    OmegaConf.save(saved, run_dir / "config.yaml")
    recipe = load_recipe()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"resume={run_dir}"], return_hydra_config=True)
        HydraConfig.instance().set_config(cfg)
        resumed, _ = recipe._resumed_config(cfg)
    assert resumed.diffusion.location_regression == 0.0
    assert list(resumed.network.critic_cells) == [16, 16] and resumed.diffusion.steps == 3
    assert resumed.env.name == "InvertedPendulum-v5" and resumed.algo.name == "vdrl"

