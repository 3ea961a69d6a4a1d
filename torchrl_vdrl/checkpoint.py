"""Checkpoints that a kill cannot half-write.

A checkpoint is a directory ``checkpoints/step_<frames>/`` holding ``state.pt`` (networks, targets,
optimisers, alpha, normaliser, counters, RNG states) and ``buffer/`` (the replay buffer, through
TorchRL's ``ReplayBuffer.dumps``). It is written under a temporary name and renamed into place, which
is atomic on one filesystem: a kill while saving leaves the previous checkpoint intact and at worst a
``.tmp`` directory that the next save removes. The files and the directory are flushed to disk
(``fsync``) before the rename, so that a power cut cannot leave a renamed but empty checkpoint. The newest
``keep`` checkpoints are kept.

Loading never runs code from the file: ``state.pt`` holds tensors, numbers, strings and containers only
(the RNG states are stored as tensors) and is read with ``torch.load(weights_only=True)``. A file that
needs more (a crafted pickle), or a truncated or foreign one, raises :class:`CheckpointError` naming it.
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


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded safely; the message names the file and why."""


def checkpoint_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / "checkpoints"


def checkpoint_path(run_dir: str | os.PathLike, step: int) -> Path:
    """Where a run's checkpoint at frame ``step`` lives (whether or not it exists)."""
    return checkpoint_dir(run_dir) / f"{PREFIX}{step:012d}"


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
    """The torch, numpy and python RNG states as tensors and plain numbers (loadable with weights_only)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": version, "internal": torch.tensor(internal, dtype=torch.int64), "gauss": gauss},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    numpy = state["numpy"]
    np.random.set_state((numpy["kind"], numpy["keys"].numpy().astype(np.uint32), numpy["pos"], numpy["has_gauss"],
                         numpy["cached_gaussian"]))
    python = state["python"]
    random.setstate((python["version"], tuple(python["internal"].tolist()), python["gauss"]))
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
    final = checkpoint_path(run_dir, step)
    tmp = root / f"{final.name}.tmp"
    tmp.mkdir()
    torch.save(state, tmp / "state.pt")
    if replay_buffer is not None:
        replay_buffer.dumps(tmp / "buffer")
    _fsync_tree(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    _fsync(root)
    for old in list_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    """Flushes every file under ``root``, then the directories, deepest first."""
    for directory, _, files in sorted(os.walk(root), key=lambda entry: -entry[0].count(os.sep)):
        for name in files:
            _fsync(Path(directory) / name)
        _fsync(Path(directory))


def read_state(path: str | os.PathLike) -> dict[str, Any]:
    """``<checkpoint>/state.pt``, read without running any code from it (``weights_only=True``)."""
    file = Path(path) / "state.pt"
    try:
        state = torch.load(file, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise CheckpointError(f"{file}: no such file; a checkpoint directory holds state.pt.") from None
    except Exception as error:  # an unpickler refusal, a truncated zip, a foreign format
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CheckpointError(
            f"{file} is not a checkpoint this project can load safely (truncated, corrupt, or holding objects "
            f"other than tensors and plain values): {reason}"
        ) from None
    if not isinstance(state, dict) or not {"loss", "optimizers", "frames", "rng", "env"} <= state.keys():
        raise CheckpointError(f"{file} does not hold a torchrl-vdrl checkpoint (keys {sorted(state) if isinstance(state, dict) else type(state).__name__}).")
    return state


def load_checkpoint(path: str | os.PathLike, replay_buffer=None) -> dict[str, Any]:
    """The state of checkpoint ``path`` (see :func:`read_state`), and its replay buffer into ``replay_buffer``."""
    path = Path(path)
    state = read_state(path)
    if replay_buffer is not None and (path / "buffer").exists():
        replay_buffer.loads(path / "buffer")
    return state
