import torch

from torchrl_vdrl.demo_multimodal import main, run, wasserstein_1


def test_wasserstein_of_shifted_samples_is_the_shift():
    x = torch.randn(1000)
    assert abs(wasserstein_1(x, x + 3.0) - 3.0) < 1e-5


def test_diffusion_critic_is_closer_to_the_bimodal_truth_than_a_gaussian(tmp_path, monkeypatch, capsys):
    result = run(steps=600, width=64, num_eval=1000)
    for wd, wg in zip(result.diffusion_w1, result.gaussian_w1):
        # a Gaussian matching mean and variance of modes 200 apart is ~50 away in W1 at best
        assert wd < 0.6 * wg, (result.diffusion_w1, result.gaussian_w1)
    out = tmp_path / "demo.png"
    monkeypatch.setattr("sys.argv", ["demo", "--steps", "20", "--width", "16", "--out", str(out)])
    main()
    assert out.stat().st_size > 10_000 and "W1 diffusion critic" in capsys.readouterr().out
