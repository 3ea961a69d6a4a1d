"""Checkpoint files: loaded without running code, bad files named, RNG states restored exactly."""
import os
import random

import numpy as np
import pytest
import torch

from torchrl_vdrl.checkpoint import CheckpointError, load_checkpoint, read_state, rng_state, save_checkpoint, set_rng_state


def _state():
    return {"loss": {"w": torch.ones(3)}, "optimizers": {}, "frames": 7, "rng": rng_state(), "env": "Pendulum-v1"}


class _RunsAShellCommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickle_that_would_run_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = save_checkpoint(tmp_path / "run", 10, _state())
    torch.save({**_state(), "extra": _RunsAShellCommand(marker)}, path / "state.pt")
    with pytest.raises(CheckpointError, match=rf"{path / 'state.pt'}.*safely"):
        load_checkpoint(path)
    assert not marker.exists()


def test_truncated_and_foreign_files_are_named(tmp_path):
    path = save_checkpoint(tmp_path / "run", 10, _state())
    data = (path / "state.pt").read_bytes()
    (path / "state.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=rf"{path / 'state.pt'}.*truncated"):
        read_state(path)
    torch.save(torch.zeros(2), path / "state.pt")
    with pytest.raises(CheckpointError, match="does not hold a torchrl-vdrl checkpoint"):
        read_state(path)
    (path / "state.pt").unlink()
    with pytest.raises(CheckpointError, match="no such file"):
        read_state(path)


def test_rng_states_round_trip_through_a_safe_load(tmp_path):
    torch.manual_seed(3), np.random.seed(3), random.seed(3)
    np.random.standard_normal()  # leaves a cached Gaussian in numpy's state
    path = save_checkpoint(tmp_path / "run", 5, _state())
    expected = torch.rand(3), np.random.rand(3), random.random(), np.random.standard_normal()
    torch.rand(5), np.random.rand(5), random.random()  # move every generator on
    state = read_state(path)
    set_rng_state(state["rng"])
    again = torch.rand(3), np.random.rand(3), random.random(), np.random.standard_normal()
    assert torch.equal(expected[0], again[0]) and np.array_equal(expected[1], again[1])
    assert expected[2] == again[2] and expected[3] == again[3]
    assert state["frames"] == 7 and torch.equal(state["loss"]["w"], torch.ones(3))
