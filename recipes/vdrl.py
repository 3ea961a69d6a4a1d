"""Train VDRL on a gymnasium task: ``python recipes/vdrl.py env=Walker2d``.

A thin script in the shape of TorchRL's sota-implementations: every object comes from
``torchrl_vdrl.factories``; this file owns the loop, one ``update()`` closure, evaluation, logging and
checkpoints. Config: ``conf/config.yaml`` (README lists the knobs).
"""
from __future__ import annotations

import random
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl._utils import timeit
from torchrl.record.loggers.tensorboard import TensorboardLogger
from tqdm import tqdm

import torchrl_vdrl
from torchrl_vdrl.checkpoint import latest_checkpoint, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from torchrl_vdrl.evaluation import evaluate
from torchrl_vdrl.factories import (
    make_actor,
    make_collector,
    make_critic,
    make_env,
    make_loss,
    make_optimizers,
    make_replay_buffer,
    resolve_device,
)

TRAIN_METRICS = {"loss_value": "train/loss_value", "loss_actor": "train/loss_actor", "alpha": "train/alpha",
                 "q_estimate": "train/q_estimate"}


def train(cfg: DictConfig, run_dir: Path) -> None:
    device = resolve_device(cfg.device)
    checkpoint = None
    if cfg.resume is not None:
        checkpoint = latest_checkpoint(run_dir)
        if checkpoint is None:
            raise SystemExit(f"resume={cfg.resume!r}: no checkpoint under {run_dir / 'checkpoints'}.")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)

    env = make_env(cfg, cfg.seed)
    eval_env = make_env(cfg, cfg.seed + 10_000)
    actor = make_actor(cfg, env, device)
    critic = make_critic(cfg, env, device)
    loss, target_updater = make_loss(cfg, actor, critic)
    optimizers = make_optimizers(cfg, loss)
    replay_buffer = make_replay_buffer(cfg, device, scratch_dir=str(run_dir / "replay_buffer"))

    total_frames = cfg.collector.total_frames
    frames = 0
    if checkpoint is not None:
        state = load_checkpoint(checkpoint, replay_buffer)
        loss.load_state_dict(state["loss"])
        for name, optimizer in optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
        frames = state["frames"]
        set_rng_state(state["rng"])
        print(f"Resumed from {checkpoint} at {frames} frames.")

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    (run_dir / "version.txt").write_text(f"torchrl-vdrl {torchrl_vdrl.__version__}\n")
    logger = TensorboardLogger(exp_name="tb", log_dir=str(run_dir))

    def update(batch: TensorDictBase) -> TensorDictBase:
        out = loss(batch)
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        for optimizer in optimizers.values():
            optimizer.zero_grad(set_to_none=True)
        total.backward()
        for optimizer in optimizers.values():
            optimizer.step()
        target_updater.step()  # Algorithm 1, lines 13-14: Polyak targets of critics and policy
        return out.detach()

    if cfg.compile:
        update = torch.compile(update)

    def checkpoint_now() -> None:
        state = {
            "loss": loss.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
            "frames": frames,
            "rng": rng_state(),
            "env": cfg.env.name,
        }
        save_checkpoint(run_dir, frames, state, replay_buffer, keep=cfg.checkpoint.keep)

    eval_interval, ckpt_interval = cfg.eval.interval, cfg.checkpoint.interval
    next_eval = (frames // eval_interval + 1) * eval_interval
    next_checkpoint = (frames // ckpt_interval + 1) * ckpt_interval
    collector = make_collector(
        cfg, actor, total_frames=total_frames - frames,
        init_random_frames=max(0, cfg.collector.init_random_frames - frames), seed=cfg.seed + frames, device=device,
    )
    progress = tqdm(total=total_frames, initial=frames, unit="frame", dynamic_ncols=True, file=sys.stdout)
    last_eval = float("nan")
    try:
        tick = time.perf_counter()
        for data in collector:
            data = data.reshape(-1)
            replay_buffer.extend(data)
            frames += data.numel()
            finished = data["next", "done"].squeeze(-1)
            if finished.any():
                logger.log_scalar("train/episode_return", data["next", "episode_reward"][finished].mean().item(), frames)
            if frames >= cfg.collector.init_random_frames:
                num_updates = max(1, int(data.numel() * cfg.optim.utd_ratio))
                outputs = []
                with timeit("update"):
                    for _ in range(num_updates):
                        outputs.append(update(replay_buffer.sample()))
                    metrics = torch.stack(outputs).mean()  # one host sync per batch, not per update
                collector.update_policy_weights_()
                for key, name in TRAIN_METRICS.items():
                    if key in metrics.keys():
                        logger.log_scalar(name, metrics[key].item(), frames)
                logger.log_scalar("time/update_ms", 1000 * timeit.todict()["update"] / num_updates, frames)
                timeit.erase()
            now = time.perf_counter()
            fps = data.numel() / (now - tick)
            tick = now
            logger.log_scalar("time/fps", fps, frames)
            if frames >= next_eval:
                result = evaluate(
                    eval_env, actor, lambda obs, act: loss.q_estimate(obs, act, cfg.eval.q_samples),
                    episodes=cfg.eval.episodes, gamma=cfg.optim.gamma, tail_tolerance=cfg.eval.tail_tolerance,
                )
                logger.log_scalar("eval/return_mean", result.return_mean, frames)
                logger.log_scalar("eval/return_std", result.return_std, frames)
                logger.log_scalar("eval/q_bias", result.q_bias, frames)
                last_eval = result.return_mean
                next_eval += eval_interval
                tick = time.perf_counter()  # evaluation time is not training throughput
            if frames >= next_checkpoint or frames >= total_frames:
                checkpoint_now()
                next_checkpoint += ckpt_interval
            progress.update(data.numel())
            progress.set_postfix(fps=f"{fps:.0f}", eval_return=f"{last_eval:.1f}")
    finally:
        progress.close()
        collector.shutdown()
        logger.experiment.close()
        timeit.erase()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.resume is None:
        train(cfg, Path(HydraConfig.get().runtime.output_dir))
        return
    # A resumed run continues with the configuration it was started with, saved in its run directory.
    run_dir = Path(cfg.resume)
    saved = run_dir / "config.yaml"
    if not saved.exists():
        raise SystemExit(f"resume={cfg.resume!r}: no checkpoint under {run_dir / 'checkpoints'} (no config.yaml either).")
    resumed = OmegaConf.load(saved)
    resumed.resume = cfg.resume
    train(resumed, run_dir)


if __name__ == "__main__":
    main()
