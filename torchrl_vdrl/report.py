"""Tables and curves from TensorBoard runs: ``python -m torchrl_vdrl.report <dir> [<dir> ...] --out report``.

Finds every run under the given directories (a directory with ``config.yaml`` and ``tb/``), groups them by
env, algo and every config key that differs between an algo's runs of an env (a swept ``diffusion.steps``,
say), with seeds as the replicates, and writes to ``--out``:

- ``report.md``: the paper's Table 1 form (best point of the seed-mean ``eval/return_mean`` curve, ± the std
  over seeds at that point), the final return (mean ± std over seeds of each seed's last evaluation), its
  interquartile mean with a 95% bootstrap confidence interval (rliable's IQM: the mean of the middle 50% of
  runs; the interval from 2 000 resamples of the seeds), and the paper's Table 2 form (mean ``eval/q_bias``
  over evaluations and seeds);
- ``curves_<env>.png``: ``eval/return_mean`` against frames and against wall time, seed mean with a band of
  ± one std, one line per group.
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

IGNORED_KEYS = ("seed", "resume", "debug.")


@dataclass
class Run:
    path: Path
    config: dict
    scalars: dict[str, list[tuple[int, float, float]]]  # tag -> [(step, value, wall_time)]


@dataclass
class Group:
    env: str
    label: str
    runs: list[Run] = field(default_factory=list)


def _flatten(node: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in node.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value if not isinstance(value, list) else tuple(value)
    return out


def load_run(path: Path) -> Run:
    """A run's config and scalars. A resumed run writes a second event file and logs again the steps between
    its checkpoint and the crash: at a repeated step only the newest write counts (the resumed run's), so a
    crash cannot make a result look better, and no evaluation is counted twice."""
    config = _flatten(yaml.safe_load((path / "config.yaml").read_text()))
    newest: dict[str, dict[int, tuple[float, float]]] = defaultdict(dict)  # tag -> step -> (wall_time, value)
    for events in sorted((path / "tb").glob("events.*")):
        accumulator = EventAccumulator(str(events))
        accumulator.Reload()
        for tag in accumulator.Tags()["scalars"]:
            for e in accumulator.Scalars(tag):
                if e.step not in newest[tag] or e.wall_time >= newest[tag][e.step][0]:
                    newest[tag][e.step] = (e.wall_time, e.value)
    scalars = {tag: [(step, value, wall) for step, (wall, value) in sorted(by_step.items())]
               for tag, by_step in newest.items()}
    return Run(path, config, scalars)


def find_runs(roots: list[Path]) -> list[Run]:
    paths = sorted({p.parent for root in roots for p in Path(root).rglob("config.yaml")
                    if p.parent.name != ".hydra" and (p.parent / "tb").is_dir()})
    return [load_run(p) for p in paths]


def group_runs(runs: list[Run]) -> list[Group]:
    """Runs of one env and algo that differ only in their seed form one group, labelled by the algo and the
    config keys that vary between that env's runs of that algo (an algo's own keys, ``algo.selection`` say,
    vary between algos by construction and label nothing)."""
    by_env_algo: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for run in runs:
        env = str(run.config.get("env.label", run.config.get("env.name")))
        by_env_algo[env, str(run.config.get("algo.name"))].append(run)
    groups: dict[tuple, Group] = {}
    for (env, algo), same in by_env_algo.items():
        keys = sorted({k for r in same for k in r.config})
        varying = [k for k in keys if not k.startswith(IGNORED_KEYS) and k not in ("env.name", "env.label")
                   and len({repr(r.config.get(k)) for r in same}) > 1]
        for run in same:
            label = " ".join([algo] + [f"{k}={run.config.get(k)}" for k in varying])
            groups.setdefault((env, label), Group(env, label)).runs.append(run)
    return sorted(groups.values(), key=lambda g: (g.env, g.label))


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the values between the 25th and 75th percentiles (rliable)."""
    values = np.sort(np.asarray(values, dtype=float))
    n = len(values)
    low, high = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(values[low:high].mean()) if high > low else float(values.mean())


def bootstrap_ci(values: np.ndarray, statistic=iqm, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    values = np.asarray(values, dtype=float)
    stats = [statistic(rng.choice(values, size=len(values), replace=True)) for _ in range(resamples)]
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def _curves(group: Group, tag: str = "eval/return_mean") -> tuple[np.ndarray, np.ndarray]:
    """Steps common to every seed, and a [seeds, steps] array of values."""
    series = [{s: v for s, v, _ in run.scalars.get(tag, [])} for run in group.runs]
    steps = sorted(set.intersection(*(set(s) for s in series))) if series else []
    return np.array(steps), np.array([[s[t] for t in steps] for s in series])


def summarize(group: Group) -> dict:
    steps, values = _curves(group)
    out = {"env": group.env, "label": group.label, "seeds": len(group.runs)}
    if len(steps):
        mean = values.mean(0)
        best = int(np.argmax(mean))
        out.update(best_mean=float(mean[best]), best_std=float(values[:, best].std()), best_step=int(steps[best]))
        finals = np.array([run.scalars["eval/return_mean"][-1][1] for run in group.runs])
        out.update(final_mean=float(finals.mean()), final_std=float(finals.std()), final_iqm=iqm(finals),
                   final_iqm_ci=bootstrap_ci(finals))
    biases = [v for run in group.runs for _, v, _ in run.scalars.get("eval/q_bias", []) if np.isfinite(v)]
    out["q_bias"] = float(np.mean(biases)) if biases else float("nan")
    return out


def markdown(summaries: list[dict]) -> str:
    lines = ["## Returns (Table 1 form)", "",
             "| env | run | seeds | best mean return ± std (frame) | final return ± std | final IQM [95% CI] |",
             "|---|---|---|---|---|---|"]
    for s in summaries:
        if "best_mean" not in s:
            continue
        low, high = s["final_iqm_ci"]
        lines.append(f"| {s['env']} | {s['label']} | {s['seeds']} | {s['best_mean']:.2f} ± {s['best_std']:.2f} "
                     f"({s['best_step']}) | {s['final_mean']:.2f} ± {s['final_std']:.2f} | "
                     f"{s['final_iqm']:.2f} [{low:.2f}, {high:.2f}] |")
    lines += ["", "## Value-estimation bias (Table 2 form: mean of Q_est - Q_true)", "", "| env | run | mean q_bias |",
              "|---|---|---|"]
    lines += [f"| {s['env']} | {s['label']} | {s['q_bias']:.2f} |" for s in summaries]
    return "\n".join(lines) + "\n"


def plot_env(groups: list[Group], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_frames, by_time) = plt.subplots(1, 2, figsize=(11, 4))
    for group in groups:
        steps, values = _curves(group)
        if not len(steps):
            continue
        mean, std = values.mean(0), values.std(0)
        start = [run.scalars["eval/return_mean"][0][2] for run in group.runs]
        hours = np.array([[w - t0 for s, _, w in run.scalars["eval/return_mean"] if s in set(steps)]
                          for run, t0 in zip(group.runs, start)]).mean(0) / 3600
        for ax, x in ((by_frames, steps), (by_time, hours)):
            line, = ax.plot(x, mean, marker="o", markersize=3, label=f"{group.label} ({len(group.runs)} seeds)")
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    by_frames.set_xlabel("environment frames")
    by_time.set_xlabel("wall time since the first evaluation (h)")
    for ax in (by_frames, by_time):
        ax.set_ylabel("eval return")
        ax.grid(alpha=0.3)
    by_frames.legend(fontsize=8)
    fig.suptitle(groups[0].env)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(roots: list[Path], out: Path) -> list[dict]:
    runs = find_runs(roots)
    if not runs:
        raise SystemExit(f"No runs (directories with config.yaml and tb/) under {[str(r) for r in roots]}.")
    groups = group_runs(runs)
    summaries = [summarize(g) for g in groups]
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(markdown(summaries))
    for env in sorted({g.env for g in groups}):
        plot_env([g for g in groups if g.env == env], out / f"curves_{env}.png")
    return summaries


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", nargs="+", type=Path, help="run or multirun directories")
    parser.add_argument("--out", type=Path, default=Path("report"))
    args = parser.parse_args()
    report(args.roots, args.out)
    print((args.out / "report.md").read_text())
    print(f"written to {args.out}/")


if __name__ == "__main__":
    main()
