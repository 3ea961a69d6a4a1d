"""Train VDRL on a gymnasium task: ``python recipes/vdrl.py env=Walker2d``.

A thin script in the shape of TorchRL's sota-implementations: every object comes from
``torchrl_vdrl.factories``; this file owns the loop, one ``update()`` closure, evaluation, logging,
checkpoints and the guards around them. Config: ``conf/config.yaml`` (README lists the knobs).
"""
from __future__ import annotations

import os
import random
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import CudaGraphModule
from torchrl._utils import timeit
from torchrl.objectives import LossModule, SoftUpdate
from torchrl.record.loggers.tensorboard import TensorboardLogger
from tqdm import tqdm

import torchrl_vdrl
from torchrl_vdrl.checkpoint import (
    CheckpointError,
    capture_state,
    latest_checkpoint,
    load_checkpoint,
    read_state,
    restore_state,
    save_checkpoint,
)
from torchrl_vdrl.config import ConfigError, validate_config
from torchrl_vdrl.evaluation import evaluate, tail_horizon
from torchrl_vdrl.factories import (
    make_actor,
    make_collector,
    make_critic,
    make_env,
    make_exploration_policy,
    make_loss,
    make_optimizers,
    make_q_estimate,
    make_replay_buffer,
    resolve_device,
)

BAR_EVERY = 10  # updates between two moves of the training bar (a 2x256 VDRL update takes ~50-90 ms on a CPU)
TRAIN_METRICS = {"loss_qvalue": "train/loss_value", "loss_actor": "train/loss_actor",
                 "alpha": "train/alpha", "entropy": "train/entropy", "q_estimate": "train/q_estimate"}


class _Logger(TensorboardLogger):
    """TorchRL's TensorBoard logger; a resumed run's writer purges, in TensorBoard's view, what the crashed run
    logged after its checkpoint (``purge_step``). The report keeps the newest write per step as well."""

    def __init__(self, exp_name: str, log_dir: str, purge_step: int | None = None) -> None:
        self._purge_step = purge_step
        super().__init__(exp_name=exp_name, log_dir=log_dir)

    def _create_experiment(self):
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=self._purge_step)


class _StopRequest:
    """SIGTERM / SIGINT set a flag; the loop finishes its current update, checkpoints and exits."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous = {}

    def __enter__(self) -> "_StopRequest":
        for signum in (signal.SIGTERM, signal.SIGINT):
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.signum = signum

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def _divergence(metrics: TensorDictBase, loss: torch.nn.Module) -> list[str]:
    """The terms that are not finite: logged losses and return estimates, and the parameters. One host sync."""
    names = list(metrics.keys())
    flags = [metrics[name].isfinite().all() for name in names]
    flags.append(torch.stack([p.isfinite().all() for p in loss.parameters()]).all())
    ok = torch.stack(flags).tolist()
    return [name for name, good in zip([*names, "parameters"], ok) if not good]


def make_update(loss: LossModule, optimizers: dict[str, torch.optim.Optimizer], target_updater: SoftUpdate,
                actor_step: bool = True) -> Callable[[TensorDictBase], TensorDictBase | None]:
    """One gradient step on a batch: every ``loss_*`` term, every optimiser, then the Polyak targets.
    ``actor_step=False`` is a critic-only step (``algo.policy_delay`` > 1): the critics' loss alone (the loss's
    ``value_loss``: VDRL's runs no reverse chain for the actor, TD3's no actor forward), no actor or temperature
    loss, no target update; it returns ``None``, so that a batch's metrics come from its actor steps."""

    def update(batch: TensorDictBase) -> TensorDictBase | None:
        if actor_step:
            out = loss(batch)
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
        else:
            out, total = None, loss.value_loss(batch)[0]  # VDRLLoss and TD3Loss: (loss, metadata)
        for optimizer in optimizers.values():
            optimizer.zero_grad(set_to_none=True)
        total.backward()
        for optimizer in optimizers.values():
            optimizer.step()  # parameters left without a gradient (the actor's, on a critic-only step) stay
        if actor_step:
            target_updater.step()  # Algorithm 1, lines 13-14: Polyak targets of critics and policy
        return None if out is None else out.detach()

    return update


def train(cfg: DictConfig, run_dir: Path) -> None:
    device = resolve_device(cfg.device)
    checkpoint = latest_checkpoint(run_dir) if cfg.resume is not None else None
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)

    env = make_env(cfg, cfg.seed)
    eval_env = make_env(cfg, cfg.seed + 10_000, device)  # on the policy's device: rollouts and Q estimates there
    actor = make_actor(cfg, env, device)
    critic = make_critic(cfg, env, device)
    loss, target_updater = make_loss(cfg, actor, critic)
    optimizers = make_optimizers(cfg, loss)
    q_estimate = make_q_estimate(cfg, loss)
    replay_buffer = make_replay_buffer(cfg, device, scratch_dir=str(run_dir / "replay_buffer"))

    total_frames = cfg.collector.total_frames
    frames = 0
    if checkpoint is not None:
        frames = restore_state(load_checkpoint(checkpoint, replay_buffer), loss, optimizers)
        print(f"Resumed from {checkpoint} at {frames} frames.")

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    (run_dir / "version.txt").write_text(f"torchrl-vdrl {torchrl_vdrl.__version__}\n")
    logger = _Logger("tb", str(run_dir), purge_step=frames + 1 if checkpoint is not None else None)

    def compiled(update):
        if cfg.compile:
            update = torch.compile(update)
        if cfg.cudagraphs:
            # Replays the whole update as one CUDA graph: needs static shapes and the buffer on the GPU.
            update = CudaGraphModule(update, in_keys=[], out_keys=[], warmup=5)
        return update

    # Delayed policy updates (TD3's 2; VDRL's algo.policy_delay, 1 as in Algorithm 1): the actor, the temperature
    # and the targets move once every policy_delay critic updates. Counted within a batch, so a resumed run keeps
    # the same rhythm.
    policy_delay = cfg.algo.get("policy_delay", 1)
    updates = {flag: compiled(make_update(loss, optimizers, target_updater, actor_step=flag))
               for flag in ((True, False) if policy_delay > 1 else (True,))}

    def checkpoint_now() -> Path:
        state = capture_state(loss, optimizers, frames, cfg.env.name)
        return save_checkpoint(run_dir, frames, state, replay_buffer, keep=cfg.checkpoint.keep)

    def resume_hint() -> str:
        return f"python recipes/vdrl.py resume={run_dir}"

    eval_interval, ckpt_interval = cfg.eval.interval, cfg.checkpoint.interval
    next_eval = (frames // eval_interval + 1) * eval_interval
    next_checkpoint = (frames // ckpt_interval + 1) * ckpt_interval
    collector = make_collector(
        cfg, make_exploration_policy(cfg, actor, env), total_frames=total_frames - frames,
        init_random_frames=max(0, cfg.collector.init_random_frames - frames), seed=cfg.seed + frames, device=device,
    )
    # Two bars: the random warm-up, then training. The training bar opens with the first update and moves with
    # the updates (every ``BAR_EVERY``), so its rate and ETA are the training's, not the fast warm-up's.
    warmup = cfg.collector.init_random_frames
    bar = {"unit": "frame", "dynamic_ncols": True, "file": sys.stdout}
    warmup_bar = tqdm(total=warmup, initial=frames, desc="random warm-up", **bar) if frames < warmup else None
    progress = None
    last_eval = float("nan")
    warned_no_bias = False
    try:
        with _StopRequest() as stop:
            tick = time.perf_counter()
            for data in collector:
                data = data.reshape(-1)
                if cfg.debug.nan_reward_at_frame is not None and frames < cfg.debug.nan_reward_at_frame <= frames + data.numel():
                    data["next", "reward"][-1] = float("nan")  # fault injection, to test the divergence guard
                replay_buffer.extend(data)
                frames += data.numel()
                finished = data["next", "done"].squeeze(-1)
                if finished.any():
                    logger.log_scalar("train/episode_return", data["next", "episode_reward"][finished].mean().item(), frames)
                if frames < warmup:
                    warmup_bar.update(data.numel())
                else:
                    first_frame = frames - data.numel()
                    if progress is None:
                        if warmup_bar is not None:
                            warmup_bar.update(warmup - warmup_bar.n)
                            warmup_bar.close()
                        progress = tqdm(total=total_frames, initial=first_frame, desc="training", **bar)
                    num_updates = max(1, int(data.numel() * cfg.optim.utd_ratio))
                    outputs = []
                    with timeit("update"):
                        for i in range(num_updates):
                            out = updates[i % policy_delay == 0](replay_buffer.sample())
                            if out is not None:  # critic-only steps report nothing: metrics of the actor steps
                                outputs.append(out)
                            if stop.signum is not None:
                                break  # finish the current update, not the batch
                            if (i + 1) % BAR_EVERY == 0:  # frames whose updates are done
                                progress.update(first_frame + (i + 1) * data.numel() // num_updates - progress.n)
                        metrics = torch.stack(outputs).mean()  # one host sync per batch, not per update
                    update_seconds = timeit.todict()["update"]
                    diverged = _divergence(metrics, loss)
                    if diverged:
                        last = latest_checkpoint(run_dir)
                        raise SystemExit(
                            f"Divergence at frame {frames}: {', '.join(diverged)} not finite. Nothing was saved "
                            f"after the last good checkpoint ({last or 'none yet'}); to continue from it: {resume_hint()}"
                        )
                    collector.update_policy_weights_()
                    for key, name in TRAIN_METRICS.items():
                        if key in metrics.keys():
                            logger.log_scalar(name, metrics[key].item(), frames)
                    logger.log_scalar("time/update_ms", 1000 * update_seconds / len(outputs), frames)
                    updates_per_second = len(outputs) / update_seconds
                    timeit.erase()
                now = time.perf_counter()
                fps = data.numel() / (now - tick)
                tick = now
                logger.log_scalar("time/fps", fps, frames)
                if stop.signum is not None:
                    path = checkpoint_now()
                    name = signal.Signals(stop.signum).name
                    print(f"Stopped by {name} at frame {frames}; checkpoint {path}. Resume with: {resume_hint()}",
                          file=sys.stderr)
                    raise SystemExit(128 + stop.signum)
                if frames >= next_eval:
                    result = evaluate(
                        eval_env, actor, q_estimate,
                        episodes=cfg.eval.episodes, gamma=cfg.optim.gamma, tail_tolerance=cfg.eval.tail_tolerance,
                    )
                    logger.log_scalar("eval/return_mean", result.return_mean, frames)
                    logger.log_scalar("eval/return_std", result.return_std, frames)
                    if result.num_bias_states:
                        logger.log_scalar("eval/q_bias", result.q_bias, frames)
                    elif not warned_no_bias:
                        warned_no_bias = True
                        tqdm.write(
                            f"eval/q_bias is not logged at frame {frames}: no evaluation state qualifies (every episode "
                            f"was truncated within {tail_horizon(cfg.optim.gamma, cfg.eval.tail_tolerance)} steps of its "
                            "end, see eval.tail_tolerance); it is logged from the first evaluation where one does."
                        )
                    last_eval = result.return_mean
                    next_eval += eval_interval
                    tick = time.perf_counter()  # evaluation time is not training throughput
                if frames >= next_checkpoint or frames >= total_frames:
                    checkpoint_now()
                    next_checkpoint += ckpt_interval
                if progress is not None:
                    progress.update(frames - progress.n)
                    progress.set_postfix({"fps": f"{fps:.1f}", "upd/s": f"{updates_per_second:.1f}",
                                          "eval_return": f"{last_eval:.1f}"})
    finally:
        for open_bar in (warmup_bar, progress):
            if open_bar is not None:
                open_bar.close()
        collector.shutdown()
        logger.experiment.close()
        timeit.erase()


def _resumed_config(cfg: DictConfig) -> tuple[DictConfig, Path]:
    """A resumed run continues with the configuration it was started with, saved in its run directory,
    with the values given on the command line on top (``collector.total_frames=`` to train longer). Keys added
    to the configuration after the run was written take today's defaults (outside the ``env``/``algo`` groups)."""
    run_dir = Path(cfg.resume)
    checkpoint = latest_checkpoint(run_dir)
    if checkpoint is None:
        raise ConfigError(f"config key resume={cfg.resume!r}: no checkpoint under {run_dir / 'checkpoints'}.")
    saved = OmegaConf.merge(OmegaConf.masked_copy(cfg, [k for k in cfg if k not in ("env", "algo")]),
                            OmegaConf.load(run_dir / "config.yaml"))
    written_for = read_state(checkpoint)["env"]
    overrides = HydraConfig.get().overrides.task
    if any(o.split("=")[0].lstrip("+~") in ("env", "env.name") for o in overrides) and cfg.env.name != written_for:
        raise ConfigError(
            f"config key resume={cfg.resume!r}: its checkpoint was written for env {written_for!r}, "
            f"not env.name={cfg.env.name!r}."
        )
    values = [o for o in overrides if "=" in o and o.split("=")[0] not in ("resume", "env", "algo")
              and not o.startswith("hydra")]
    saved = OmegaConf.merge(saved, OmegaConf.from_dotlist(values))
    saved.resume = cfg.resume
    return saved, run_dir


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    try:
        if cfg.resume is None:
            run_dir = Path(HydraConfig.get().runtime.output_dir)
        else:
            cfg, run_dir = _resumed_config(cfg)
        validate_config(cfg)
        train(cfg, run_dir)
    except ConfigError as error:  # raised by the checks above, before anything is built
        raise SystemExit(f"Bad config: {error}") from None
    except CheckpointError as error:  # reading the env it was written for, or restoring it in train
        raise SystemExit(f"Cannot resume: {error}") from None


if __name__ == "__main__":
    main()
