"""Checkpoints that a kill cannot half-write.

A checkpoint is a directory ``checkpoints/step_<frames>/`` holding ``state.pt`` (networks, targets,
optimisers, alpha, normaliser, counters, RNG states) and ``buffer/`` (the replay buffer, through
TorchRL's ``ReplayBuffer.dumps``). It is written under a temporary name and renamed into place, which
is atomic on one filesystem: a kill while saving leaves the previous checkpoint intact and at worst a
``.tmp`` directory that the next save removes. The newest ``keep`` checkpoints are kept.
"""
from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

PREFIX = "step_"


def checkpoint_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / "checkpoints"


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """Complete checkpoints of a run, oldest first."""
    root = checkpoint_dir(run_dir)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX) and p.name[len(PREFIX):].isdigit()]
    return sorted(found, key=lambda p: int(p.name[len(PREFIX):]))


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    checkpoints = list_checkpoints(run_dir)
    return checkpoints[-1] if checkpoints else None


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def capture_state(loss: torch.nn.Module, optimizers: dict[str, torch.optim.Optimizer], frames: int, env_name: str) -> dict[str, Any]:
    """Everything a run needs to continue, but the replay buffer (saved beside it)."""
    return {
        "loss": loss.state_dict(),  # networks, targets, temperature, return normaliser
        "optimizers": {name: optimizer.state_dict() for name, optimizer in optimizers.items()},
        "frames": frames,
        "rng": rng_state(),
        "env": env_name,
    }


def restore_state(state: dict[str, Any], loss: torch.nn.Module, optimizers: dict[str, torch.optim.Optimizer]) -> int:
    """Loads what :func:`capture_state` saved into fresh objects; returns the frame count."""
    loss.load_state_dict(state["loss"])
    for name, optimizer in optimizers.items():
        optimizer.load_state_dict(state["optimizers"][name])
    set_rng_state(state["rng"])
    return state["frames"]


def save_checkpoint(run_dir: str | os.PathLike, step: int, state: dict[str, Any], replay_buffer=None, keep: int = 2) -> Path:
    """Writes checkpoint ``step`` atomically and prunes all but the newest ``keep``."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep!r}.")
    root = checkpoint_dir(run_dir)
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob("*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)
    final = root / f"{PREFIX}{step:012d}"
    tmp = root / f"{final.name}.tmp"
    tmp.mkdir()
    torch.save(state, tmp / "state.pt")
    if replay_buffer is not None:
        replay_buffer.dumps(tmp / "buffer")
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in list_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def load_checkpoint(path: str | os.PathLike, replay_buffer=None) -> dict[str, Any]:
    path = Path(path)
    state = torch.load(path / "state.pt", weights_only=False)
    if replay_buffer is not None and (path / "buffer").exists():
        replay_buffer.loads(path / "buffer")
    return state
