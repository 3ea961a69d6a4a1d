import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType, SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

from torchrl_vdrl import DenoisingMLP, DiffusionCritic, NoiseSchedule

OBS_DIM, ACT_DIM = 3, 2
ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "vdrl.py"

# Under pytest-xdist (README's test command runs two workers on the 2-core CI machine) each worker gets one core:
# one torch thread per worker, and the recipe's subprocesses inherit OMP_NUM_THREADS, so that the workers do not
# oversubscribe the cores (the suite's tensors are small: its time is per-op overhead, which parallelises by process).
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def load_script(path: Path, name: str) -> ModuleType:
    """A fresh module of a script (not a package module): tests may monkeypatch it freely.

    It is registered in ``sys.modules`` under ``name`` because dataclasses look their module up there.
    """
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def load_recipe(name: str = "vdrl_recipe") -> ModuleType:
    """A fresh module of ``recipes/vdrl.py``."""
    return load_script(RECIPE, name)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """One TINY run of the recipe (``test_recipe.TINY``), shared by the tests that only read what it wrote."""
    from .test_recipe import TINY, only_run_dir, run_recipe

    cwd = tmp_path_factory.mktemp("tiny")
    result = run_recipe(TINY, cwd)
    assert result.returncode == 0, result.stderr[-3000:]
    return SimpleNamespace(dir=only_run_dir(cwd / "outputs"), stdout=result.stdout)


def make_critic(obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, width: int = 32, steps: int = 10) -> DiffusionCritic:
    return DiffusionCritic(DenoisingMLP(obs_dim, act_dim, (width, width)), NoiseSchedule(steps))


def make_tanh_actor(obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM) -> ProbabilisticActor:
    net = torch.nn.Sequential(MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[32]), NormalParamExtractor())
    return ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    )


def make_deterministic_actor(obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM) -> TensorDictModule:
    net = torch.nn.Sequential(MLP(in_features=obs_dim, out_features=act_dim, num_cells=[32]), torch.nn.Tanh())
    return TensorDictModule(net, ["observation"], ["action"])


def make_batch(batch: int = 16, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, reward_key: str = "reward") -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(batch, obs_dim),
            "action": torch.rand(batch, act_dim) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, obs_dim),
                reward_key: torch.randn(batch, 1),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
    )
