"""The report on event files the test writes itself: its numbers are checked against the values written."""
import numpy as np
import pytest
import yaml
from torch.utils.tensorboard import SummaryWriter

from torchrl_vdrl.report import bootstrap_ci, iqm, report


def _run(root, env, algo, seed, steps_values, biases, extra=None):
    path = root / f"{env}_{algo}_{seed}"
    (path / "tb").mkdir(parents=True)
    config = {"seed": seed, "env": {"label": env, "name": f"{env}-v5"}, "algo": {"name": algo},
              "diffusion": {"steps": 10}, **(extra or {})}
    (path / "config.yaml").write_text(yaml.safe_dump(config))
    writer = SummaryWriter(str(path / "tb"))
    for (step, value), bias in zip(steps_values, biases):
        writer.add_scalar("eval/return_mean", value, step, walltime=1000.0 + step)
        writer.add_scalar("eval/q_bias", bias, step, walltime=1000.0 + step)
    writer.close()


def test_iqm_is_the_mean_of_the_middle_half():
    assert iqm(np.array([0, 1, 2, 3, 4, 5, 6, 100.0])) == pytest.approx(np.mean([2, 3, 4, 5]))
    assert iqm(np.array([100.0, 0, 2, 1])) == pytest.approx(1.5)  # unsorted input, 4 values: the middle two
    assert iqm(np.array([0, 1, 2, 3, 100.0])) == pytest.approx(2.0)  # 5 values: rliable trims one from each end


def test_bootstrap_interval_covers_the_true_iqm_at_about_its_level():
    """20 draws of N(3, 1) (true IQM 3), 40 times: a 95% interval misses it a few times, not never and not often."""
    rng = np.random.default_rng(1)
    hits, widths = 0, []
    for i in range(40):
        values = rng.normal(3.0, 1.0, size=20)
        low, high = bootstrap_ci(values, resamples=400, seed=i)
        assert low <= iqm(values) <= high
        hits += low <= 3.0 <= high
        widths.append(high - low)
    assert 32 <= hits <= 40
    # the IQM of 20 normal draws has a standard error of about 0.25: a 95% interval ~1 wide, not the data's range
    assert 0.6 < np.mean(widths) < 1.4
    assert bootstrap_ci(np.full(6, 7.0)) == (7.0, 7.0)


def test_report_tables_and_curves(tmp_path):
    runs = tmp_path / "multirun"
    # VDRL on Hopper: 3 seeds; the seed-mean curve peaks at step 20 with values 10, 20, 30
    for seed, values in enumerate([(5, 10, 8), (6, 20, 9), (7, 30, 13)]):
        _run(runs, "Hopper", "vdrl", seed, list(zip((10, 20, 30), values)), biases=(1.0, 2.0, 3.0))
    for seed in range(2):
        _run(runs, "Hopper", "sac", seed, [(10, 1.0), (20, 2.0), (30, 4.0 + seed)], biases=(-4.0, -4.0, float("nan")))
    summaries = {s["label"]: s for s in report([runs], tmp_path / "out")}
    vdrl, sac = summaries["vdrl"], summaries["sac"]
    assert vdrl["seeds"] == 3 and vdrl["best_step"] == 20
    assert vdrl["best_mean"] == pytest.approx(20.0) and vdrl["best_std"] == pytest.approx(np.std([10, 20, 30]))
    assert vdrl["final_mean"] == pytest.approx(10.0) and vdrl["final_std"] == pytest.approx(np.std([8, 9, 13]))
    assert vdrl["final_iqm"] == pytest.approx(iqm(np.array([8, 9, 13])))
    assert vdrl["final_iqm_ci"] == pytest.approx(bootstrap_ci(np.array([8.0, 9.0, 13.0])))  # of the final returns
    assert vdrl["q_bias"] == pytest.approx(2.0) and sac["q_bias"] == pytest.approx(-4.0)  # NaN evaluations skipped
    assert sac["best_mean"] == pytest.approx(4.5) and sac["best_step"] == 30
    text = (tmp_path / "out" / "report.md").read_text()
    assert "| Hopper | vdrl | 3 | 20.00 ± 8.16 (20) | 10.00 ± 2.16 |" in text
    assert "| Hopper | sac | -4.00 |" in text
    assert (tmp_path / "out" / "curves_Hopper.png").stat().st_size > 10_000


def test_swept_keys_become_groups(tmp_path):
    for steps in (5, 10):
        for seed in range(2):
            _run(tmp_path / f"T{steps}", "Ant", "vdrl", seed, [(10, float(steps + seed))], biases=(0.0,),
                 extra={"diffusion": {"steps": steps}})
    labels = sorted(s["label"] for s in report([tmp_path], tmp_path / "out"))
    assert labels == ["vdrl diffusion.steps=10", "vdrl diffusion.steps=5"]


def test_an_algos_own_keys_do_not_split_the_comparison(tmp_path):
    """Only keys that vary within an algo's runs label groups: vdrl's algo.selection, absent from sac's config,
    does not; a sweep of algo.selection does."""
    for seed in range(2):
        _run(tmp_path, "Ant", "sac", seed, [(10, 1.0)], biases=(0.0,), extra={"algo": {"name": "sac", "alpha_init": 1.0}})
        for rule in ("min", "mean"):
            _run(tmp_path / rule, "Ant", "vdrl", seed, [(10, 2.0)], biases=(0.0,),
                 extra={"algo": {"name": "vdrl", "selection": rule}})
    labels = sorted(s["label"] for s in report([tmp_path], tmp_path / "out"))
    assert labels == ["sac", "vdrl algo.selection=mean", "vdrl algo.selection=min"]


def test_a_crash_then_resume_counts_the_resumed_run_at_repeated_steps(tmp_path):
    """The first process evaluated at 10..40 and died at 45 after a checkpoint at 20; the resumed one logs
    30 and 40 again (worse, here). The report must keep the newest write at 30 and 40, not the larger, and
    count each evaluation's bias once."""
    path = tmp_path / "Hopper_vdrl_0"
    _run(tmp_path, "Hopper", "vdrl", 0, [(10, 1.0), (20, 2.0), (30, 50.0), (40, 60.0)], biases=(1.0, 1.0, 9.0, 9.0))
    resumed = SummaryWriter(str(path / "tb"), filename_suffix=".resumed")
    for step, value, bias in ((30, 3.0, 2.0), (40, 4.0, 2.0), (50, 5.0, 2.0)):
        resumed.add_scalar("eval/return_mean", value, step, walltime=5000.0 + step)
        resumed.add_scalar("eval/q_bias", bias, step, walltime=5000.0 + step)
    resumed.close()
    (summary,) = report([tmp_path], tmp_path / "out")
    assert summary["best_mean"] == pytest.approx(5.0) and summary["best_step"] == 50
    assert summary["final_mean"] == pytest.approx(5.0)
    assert summary["q_bias"] == pytest.approx((1.0 + 1.0 + 2.0 + 2.0 + 2.0) / 5)


def test_no_runs_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="No runs"):
        report([tmp_path], tmp_path / "out")
