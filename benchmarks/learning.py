"""Evidence that VDRL learns: VDRL and TorchRL's SAC, a few seeds each, on short budgets, then the report.

    python benchmarks/learning.py                              # the runs behind docs/results.md (~2 h)
    python benchmarks/learning.py --envs InvertedPendulum --seeds 0 1 2 --algos vdrl sac td3 tqc
    python benchmarks/learning.py --out learning --jobs 2 --threads 1

Every run is ``recipes/vdrl.py`` with the paper's networks and hyper-parameters (Table 3); only the budget
(frames, random warm-up frames, evaluation interval) is shortened, per env in ``BUDGETS``, with its seeds. Runs go to
``<out>/runs/<env>_<algo>_seed<seed>``, ``--jobs`` at a time with ``--threads`` torch threads each (on a 2-core
machine two single-threaded runs side by side finish sooner than two two-threaded ones one after the other).
Running the command again skips finished runs and resumes interrupted ones from their last checkpoint, so
a long sweep can be stopped and continued. At the end ``python -m torchrl_vdrl.report`` writes
``<out>/report/report.md`` and one ``curves_<env>.png`` per env.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_vdrl.checkpoint import latest_checkpoint  # noqa: E402
from torchrl_vdrl.report import report  # noqa: E402


@dataclass(frozen=True)
class Budget:
    frames: int
    init_random_frames: int
    eval_interval: int
    seeds: tuple[int, ...] = (0, 1)


# Short budgets: the pendulums are solved by SAC within them, Hopper is well on its way (the paper trains 800k).
BUDGETS = {
    "InvertedPendulum": Budget(frames=10_000, init_random_frames=1_000, eval_interval=1_000, seeds=(0, 1, 2)),
    "InvertedDoublePendulum": Budget(frames=20_000, init_random_frames=2_000, eval_interval=2_000, seeds=(0, 1, 2)),
    "Hopper": Budget(frames=50_000, init_random_frames=5_000, eval_interval=5_000, seeds=(0, 1, 2)),
}
# Relative cost of one frame, to start the longest runs first (measured: a VDRL update is ~3x a SAC update).
COST = {"vdrl": 3.0, "sac": 1.0, "td3": 1.0, "tqc": 1.5}


@dataclass(frozen=True)
class Job:
    env: str
    algo: str
    seed: int
    budget: Budget

    @property
    def name(self) -> str:
        return f"{self.env}_{self.algo}_seed{self.seed}"

    def finished(self, run_dir: Path) -> bool:
        last = latest_checkpoint(run_dir)
        return last is not None and int(last.name.split("_")[1]) >= self.budget.frames

    def command(self, run_dir: Path) -> list[str]:
        recipe = [sys.executable, str(ROOT / "recipes" / "vdrl.py")]
        if latest_checkpoint(run_dir) is not None:
            return [*recipe, f"resume={run_dir}"]
        b = self.budget
        return [
            *recipe, f"env={self.env}", f"algo={self.algo}", f"seed={self.seed}", "device=cpu",
            f"collector.total_frames={b.frames}", f"collector.init_random_frames={b.init_random_frames}",
            f"eval.interval={b.eval_interval}", f"checkpoint.interval={b.frames // 2}", f"hydra.run.dir={run_dir}",
        ]


def run_job(job: Job, runs: Path, logs: Path, threads: int) -> tuple[Job, int, float]:
    run_dir = runs / job.name
    if run_dir.exists() and latest_checkpoint(run_dir) is None:
        shutil.rmtree(run_dir)  # died before its first checkpoint: nothing to resume from
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "RL_WARNINGS": "False",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}  # this checkout's code
    start = time.perf_counter()
    with open(logs / f"{job.name}.log", "a") as log:
        code = subprocess.run(job.command(run_dir), cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
    return job, code, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(BUDGETS), choices=list(BUDGETS))
    parser.add_argument("--algos", nargs="+", default=["vdrl", "sac"], choices=list(COST))
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="default: each env's own, in BUDGETS")
    parser.add_argument("--out", type=Path, default=ROOT / "learning")
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    args = parser.parse_args()

    runs, logs = args.out / "runs", args.out / "logs"
    runs.mkdir(parents=True, exist_ok=True)
    logs.mkdir(parents=True, exist_ok=True)
    jobs = [Job(env, algo, seed, BUDGETS[env])
            for env in args.envs for algo in args.algos for seed in (args.seeds or BUDGETS[env].seeds)]
    todo = sorted((j for j in jobs if not j.finished(runs / j.name)),
                  key=lambda j: -j.budget.frames * COST[j.algo])
    print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already finished; logs in {logs}/", flush=True)
    failed = []
    with ThreadPoolExecutor(args.jobs) as pool, tqdm(total=len(todo), desc="runs", unit="run") as bar:
        futures = [pool.submit(run_job, job, runs, logs, args.threads) for job in todo]
        for future in as_completed(futures):
            job, code, seconds = future.result()
            bar.write(f"{job.name}: {'done' if code == 0 else f'exit {code}'} in {seconds / 60:.1f} min")
            if code != 0:
                failed.append(job.name)
            bar.update()
    report([runs], args.out / "report")
    print((args.out / "report" / "report.md").read_text())
    print(f"report written to {args.out / 'report'}/")
    if failed:
        raise SystemExit(f"{len(failed)} runs failed, see their logs in {logs}/: {', '.join(failed)}")


if __name__ == "__main__":
    main()
