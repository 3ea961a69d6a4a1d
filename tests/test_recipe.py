"""Drives the real script, recipes/vdrl.py, through Hydra in subprocesses."""
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from hydra.errors import MissingConfigException
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from .conftest import RECIPE, ROOT, load_recipe

TINY = [
    "env=InvertedPendulum",  # its episodes terminate: the bias metric (VDRL's q_estimate) has states to score
    "collector.total_frames=400",
    "collector.init_random_frames=100",
    "collector.frames_per_batch=100",
    "eval.interval=200",
    "eval.episodes=1",
    "checkpoint.interval=200",
    "network.actor_cells=[16,16]",
    "network.critic_cells=[16,16]",
    "replay_buffer.capacity=2000",
    "diffusion.steps=3",
]


def run_in_process(overrides: list[str]) -> None:
    """The recipe's ``main`` in this process on the config Hydra composes from ``overrides`` (for the refusals,
    which stop before anything is built: no interpreter start, no training)."""
    recipe = load_recipe()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides, return_hydra_config=True)
        HydraConfig.instance().set_config(cfg)
        recipe.main(cfg)


def run_recipe(args, cwd, **kwargs):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RL_WARNINGS": "False"}
    return subprocess.run([sys.executable, str(RECIPE), *args], cwd=cwd, env=env, capture_output=True, text=True, **kwargs)


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of every event file under run_dir/tb, as (step, value) sorted by step."""
    out: dict[str, list[tuple[int, float]]] = {}
    for events in sorted((run_dir / "tb").glob("events.*")):
        acc = EventAccumulator(str(events))
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            out.setdefault(tag, []).extend((e.step, e.value) for e in acc.Scalars(tag))
    return {k: sorted(v) for k, v in out.items()}


def only_run_dir(root: Path) -> Path:
    dirs = [p.parent for p in root.rglob("config.yaml") if p.parent.name != ".hydra"]
    assert len(dirs) == 1, dirs
    return dirs[0]


def test_smoke_run_writes_curves_config_and_checkpoint(tiny_run):
    run_dir = tiny_run.dir
    # progress: a warm-up bar, then a training bar that moves with the updates and shows their rate
    console = tiny_run.stdout.replace("\r", "\n")
    assert "random warm-up: 100%" in console
    training = [line for line in console.splitlines() if line.startswith("training:")]
    assert "upd/s=" in training[-1] and "fps=" in training[-1]
    shown = {int(line.split("|")[2].split("/")[0]) for line in training}
    assert any(frame % 100 for frame in shown), shown  # it moved inside a batch of 100 frames, between updates
    logged = scalars(run_dir)
    for tag in ("eval/return_mean", "eval/return_std", "eval/q_bias", "train/loss_value", "train/loss_actor",
                "train/alpha", "train/entropy", "train/q_estimate", "time/fps", "time/update_ms"):
        assert tag in logged, tag
    assert [step for step, _ in logged["eval/return_mean"]] == [200, 400]
    assert [step for step, _ in logged["eval/q_bias"]] == [200, 400]
    assert all(math.isfinite(value) for _, value in logged["eval/q_bias"])
    assert "InvertedPendulum-v5" in (run_dir / "config.yaml").read_text()
    assert (run_dir / "version.txt").read_text().startswith("torchrl-vdrl")
    assert (run_dir / "checkpoints" / "step_000000000400" / "state.pt").exists()


def test_multirun_of_two_seeds_gives_two_run_dirs(tmp_path):
    """Also on Pendulum, whose 200-step episodes are all truncated: no state qualifies for the bias metric, so
    eval/q_bias is not logged (rather than logged as NaN) and the console says so once per run."""
    result = run_recipe(["-m", "seed=0,1", *TINY, "env=Pendulum", "collector.total_frames=200", "eval.interval=200"],
                        tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("eval/q_bias is not logged at frame 200") == 2
    run_dirs = sorted(p.parent for p in (tmp_path / "multirun").rglob("config.yaml") if p.parent.name != ".hydra")
    assert len(run_dirs) == 2
    seeds = sorted(next(line for line in (d / "config.yaml").read_text().splitlines() if line.startswith("seed:")) for d in run_dirs)
    assert seeds == ["seed: 0", "seed: 1"]
    for run_dir in run_dirs:
        assert "eval/return_mean" in scalars(run_dir) and "eval/q_bias" not in scalars(run_dir)


def test_kill_and_resume_continues_the_curve(tmp_path):
    args = [*TINY, "collector.total_frames=800", "checkpoint.interval=200", "eval.interval=100"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RL_WARNINGS": "False"}
    process = subprocess.Popen([sys.executable, str(RECIPE), *args], cwd=tmp_path, env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    first = None
    while time.time() < deadline and process.poll() is None:
        found = list((tmp_path / "outputs").rglob("step_000000000200"))
        if found:
            first = found[0]
            break
        time.sleep(0.2)
    assert first is not None, "no first checkpoint was written"
    process.send_signal(signal.SIGKILL)
    process.wait()
    run_dir = first.parents[1]
    killed_steps = {step for step, _ in scalars(run_dir)["eval/return_mean"]}
    assert max(killed_steps) < 800, "the run finished before it was killed; the test needs a longer run"

    result = run_recipe([*args, f"resume={run_dir}"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Resumed from" in result.stdout
    events = sorted((run_dir / "tb").glob("events.*"))
    assert len(events) == 2  # the resumed run appends a second event file to the same curve
    resumed = EventAccumulator(str(events[-1]))
    resumed.Reload()
    resumed_steps = [e.step for e in resumed.Scalars("eval/return_mean")]
    checkpoint_frames = int(max(p.name for p in (run_dir / "checkpoints").iterdir() if p.name.startswith("step_"))[5:])
    assert checkpoint_frames == 800  # reached its planned end
    assert min(resumed_steps) > 200 and max(resumed_steps) == 800  # continued, not restarted


def test_resume_without_checkpoint_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="resume=.*nothing.*no checkpoint under"):
        run_in_process([*TINY, f"resume={tmp_path / 'nothing'}"])


def test_unknown_env_lists_the_names():
    with pytest.raises(MissingConfigException) as error:
        run_in_process(["env=Walker3d"])
    assert "Walker3d" in str(error.value) and "Walker2d" in str(error.value) and "Hopper" in str(error.value)


def test_vdrl_learns_inverted_pendulum(tmp_path):
    """3 000 frames of VDRL on InvertedPendulum-v5 (small nets, T = 5, larger learning rates, ~70 s on 2 cores).

    Reference policies measured on this task: uniform random actions return 5.1 +- 3.5 per episode (max 22
    over 300 episodes; the mean of 5 random episodes never exceeded 14.4 in 1e5 bootstrap draws); the
    zero action returns 26.2 (the pole falls slowly on its own). We require the best 5-episode evaluation
    after 1 500 frames (the paper's Table 1 metric is the best mean evaluation) to exceed 60: more than
    twice the zero-action policy and four times anything a random policy reaches. Measured: 95.
    """
    args = [
        "env=InvertedPendulum", "collector.total_frames=3000", "collector.init_random_frames=500",
        "collector.frames_per_batch=250", "eval.interval=500", "eval.episodes=5", "checkpoint.interval=100000",
        "network.actor_cells=[32,32]", "network.critic_cells=[32,32]", "diffusion.steps=5",
        "replay_buffer.batch_size=128", "algo.alpha_init=0.1", "optim.actor_lr=1e-3", "optim.critic_lr=1e-3",
        "optim.alpha_lr=1e-3",
    ]
    result = run_recipe(args, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    returns = dict(scalars(only_run_dir(tmp_path / "outputs"))["eval/return_mean"])
    assert max(value for step, value in returns.items() if step >= 1500) > 60, returns


def test_sac_baseline_runs_in_the_same_harness(tmp_path):
    """algo=sac swaps only the loss (TorchRL's SACLoss): same collector, buffer, evaluation, logging, checkpoints."""
    result = run_recipe(["algo=sac", *[a for a in TINY if not a.startswith("diffusion")], "env=InvertedPendulum"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    run_dir = only_run_dir(tmp_path / "outputs")
    logged = scalars(run_dir)
    for tag in ("eval/return_mean", "eval/q_bias", "train/loss_value", "train/loss_actor", "train/alpha"):
        assert tag in logged, tag
    # InvertedPendulum episodes of an untrained policy terminate: every state counts, the bias is a number
    assert not any(math.isnan(value) for _, value in logged["eval/q_bias"])
    assert (run_dir / "checkpoints" / "step_000000000400" / "state.pt").exists()
    assert "name: sac" in (run_dir / "config.yaml").read_text()


def test_td3_and_tqc_baselines_run_in_the_same_harness(tmp_path):
    """algo=td3 (TD3Loss, deterministic actor, delayed policy) and algo=tqc (TQCLoss, quantile critics) through
    the real script, with the same evaluation, bias metric and checkpoints."""
    tiny = [a for a in TINY if not a.startswith(("diffusion", "collector.total_frames", "eval.interval"))]
    for algo in ("td3", "tqc"):
        args = [f"algo={algo}", *tiny, "env=InvertedPendulum", "collector.total_frames=300", "eval.interval=300",
                f"hydra.run.dir={tmp_path / algo}"]
        result = run_recipe(args, tmp_path)
        assert result.returncode == 0, result.stderr[-3000:]
        logged = scalars(tmp_path / algo)
        for tag in ("eval/return_mean", "eval/q_bias", "train/loss_value", "train/loss_actor"):
            assert tag in logged, (algo, tag)
        assert ("train/alpha" in logged) == (algo == "tqc")  # TD3 has no entropy temperature
        assert not any(math.isnan(value) for _, value in logged["eval/q_bias"])
        assert (tmp_path / algo / "checkpoints" / "step_000000000300" / "state.pt").exists()


def test_a_resumed_runs_logger_purges_what_the_crashed_run_logged_after_its_checkpoint(tmp_path):
    """TensorBoard's own view of a crash-then-resume: the first writer logged steps 100..500 and died; the resumed
    one (checkpoint at 200) starts with purge_step 201. Read as one run, each step appears once, after 200 with
    the resumed run's values."""
    recipe = load_recipe("vdrl_recipe_logger")
    crashed = recipe._Logger("tb", str(tmp_path))
    for step in (100, 200, 300, 400, 500):
        crashed.log_scalar("eval/return_mean", 1.0, step)
    crashed.experiment.close()
    time.sleep(1.1)  # a second event file (its name carries the time in seconds)
    resumed = recipe._Logger("tb", str(tmp_path), purge_step=201)
    for step in (300, 400):
        resumed.log_scalar("eval/return_mean", 2.0, step)
    resumed.experiment.close()
    accumulator = EventAccumulator(str(tmp_path / "tb"))
    accumulator.Reload()
    logged = [(e.step, e.value) for e in accumulator.Scalars("eval/return_mean")]
    assert logged == [(100, 1.0), (200, 1.0), (300, 2.0), (400, 2.0)]


def test_vdrl_with_a_policy_delay_logs_the_actor_steps_metrics(tmp_path):
    """algo.policy_delay=2: critic-only steps return no metrics (VDRL computes its critics' loss alone); the batch's
    metrics come from the actor steps, and the run finishes with its checkpoint."""
    args = [*[a for a in TINY if not a.startswith(("collector.total_frames", "eval.interval"))], "collector.total_frames=200",
            "eval.interval=200", "algo.policy_delay=2", f"hydra.run.dir={tmp_path / 'run'}"]
    result = run_recipe(args, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    logged = scalars(tmp_path / "run")
    for tag in ("train/loss_value", "train/loss_actor", "train/alpha", "train/entropy"):
        assert tag in logged and all(math.isfinite(value) for _, value in logged[tag]), tag
    assert "policy_delay: 2" in (tmp_path / "run" / "config.yaml").read_text()
