"""Speed of one VDRL update against TorchRL's SAC update, measured side by side in one process.

    python benchmarks/update_speed.py                 # Walker2d sizes, eager and compiled, CPU
    python benchmarks/update_speed.py --no-compile --json results.json
    python benchmarks/update_speed.py --device cuda --obs-dim 376 --act-dim 17   # Humanoid sizes on a GPU

A full update is: loss, backward, optimiser steps, SoftUpdate. Both use 2x256 critics and a 2x256 tanh-Gaussian
actor, batch 256; VDRL uses T diffusion steps, Mish critics and GeLU actor (the paper), SAC ReLU (TorchRL's
recipe). Prints medians, the ratios VDRL / SAC, the multiply-add count of each update, the GFLOP/s reached,
the GFLOP/s of a plain batched 256x256 matmul in the same run, and the latency of one action. VDRL's
critic-only step (its critics' loss alone, what ``algo.policy_delay`` = k runs k - 1 times out of k) is timed too
(all updates of one mode interleaved, one call of each in turn),
and the mean update at ``--policy-delay`` (default 2) is derived from the two. The eager VDRL update is also timed
with eq. 13's reverse chain differentiated by autograd (``vdrl_autograd_chain``), the path before the hand-written
backward of ``torchrl_vdrl/chain_gradient.py``, and with that backward walking every row of the chain
(``vdrl_dense_backward``, what it does on a GPU) instead of the selected critic's rows alone (on a CPU), and with
``algo.antithetic_noise`` (``vdrl_antithetic``: eq. 10's (t, epsilon) also scored at -epsilon, in the same pass). Issue
#12's targets are printed beside the figures.
"""
from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_vdrl import DenoisingMLP, DiffusionCritic, NoiseSchedule, VDRLLoss
from torchrl_vdrl.chain_gradient import autograd_reverse_chain, dense_chain_backward

ROOT = Path(__file__).resolve().parents[1]


def make_actor(obs_dim, act_dim, width, activation, device):
    net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[width, width], activation_class=activation, device=device),
        NormalParamExtractor(),
    )
    return ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
        distribution_class=TanhNormal, return_log_prob=True,
        distribution_kwargs={"low": -torch.ones(act_dim, device=device), "high": torch.ones(act_dim, device=device)},
    )


def make_vdrl(args, device, antithetic_noise: bool = False):
    actor = make_actor(args.obs_dim, args.act_dim, args.width, nn.GELU, device)
    denoiser = DenoisingMLP(args.obs_dim, args.act_dim, (args.width, args.width), location_head=not args.no_location_head)
    critic = DiffusionCritic(denoiser, NoiseSchedule(args.steps)).to(device)
    return VDRLLoss(actor, critic, num_samples=args.num_samples, check_finite=False, antithetic_noise=antithetic_noise)


def make_sac(args, device):
    actor = make_actor(args.obs_dim, args.act_dim, args.width, nn.ReLU, device)
    qnet = ValueOperator(
        MLP(in_features=args.obs_dim + args.act_dim, out_features=1, num_cells=[args.width, args.width], device=device),
        in_keys=["observation", "action"],
    )
    return SACLoss(actor, qnet, num_qvalue_nets=2, action_spec=None, target_entropy=-float(args.act_dim))


@functools.cache
def _recipe_make_update():
    """The recipe's own ``make_update``, so that the benchmark times exactly the step that training runs (the
    recipe module is loaded once)."""
    spec = importlib.util.spec_from_file_location("vdrl_recipe", ROOT / "recipes" / "vdrl.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    return recipe.make_update


def make_update(loss, critic_only: bool = False):
    """The recipe's update with one Adam over the loss; ``critic_only``: the critic-only step of a delayed policy
    (the critics' loss alone, no actor chain, no target update)."""
    optimizers = {"all": torch.optim.Adam(loss.parameters(), lr=3e-4)}
    return _recipe_make_update()(loss, optimizers, SoftUpdate(loss, tau=0.005), actor_step=not critic_only)


def _inside(context, update):
    def run(data):
        with context():
            return update(data)

    return run


def batch(args, device):
    b = args.batch
    return TensorDict(
        {"observation": torch.randn(b, args.obs_dim), "action": torch.rand(b, args.act_dim) * 2 - 1,
         "next": {"observation": torch.randn(b, args.obs_dim), "reward": torch.randn(b, 1),
                  "done": torch.zeros(b, 1, dtype=torch.bool), "terminated": torch.zeros(b, 1, dtype=torch.bool)}},
        [b], device=device,
    )


def median_ms(fn, repeats, warmup, device):
    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def interleaved_median_ms(fns: dict, repeats: int, warmup: int, device) -> dict:
    """The median time of each of ``fns``, called in turn ``repeats`` times after ``warmup`` rounds."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times[name].append((time.perf_counter() - start) * 1e3)
    return {name: statistics.median(values) for name, values in times.items()}


def mlp_flops(rows, sizes):
    """2 x multiply-adds of a dense MLP with layer sizes ``sizes`` on ``rows`` inputs."""
    return 2 * rows * sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def vdrl_flops(args):
    """Multiply-adds (x2) of our VDRL update, counted from the code: backward of a layer costs 2x its
    forward when its weights get gradients (input and weight grads), 1x when only the input needs one."""
    b, w, o, a, t, n, k, e = args.batch, args.width, args.obs_dim, args.act_dim, args.steps, 2, args.num_samples, 16
    per_step_row = 2 * (w * w + w + w)  # hidden WxW, output W->1, the x_t outer product
    condition = 2 * b * (o + a) * w  # once per chain
    time_table = 2 * t * (e * 2 * e + 2 * e * e + e * w)
    chain = lambda rows: n * (condition + time_table + t * rows * per_step_row)  # noqa: E731
    target = chain(b)  # no grad
    # forward + input-gradient backward (critic weights detached), the backward on the rows of the critic eq. 13's
    # min selects (one of n; on a CPU the backward walks those alone, chain_gradient.py)
    actor_chain = chain(k * b) + chain(k * b) / n
    denoise = 3 * n * (condition + b * per_step_row)  # forward + input and weight gradients
    actor_net = mlp_flops(b, [o, w, w, 2 * a])
    actors = actor_net + 3 * actor_net  # target policy on s' (no grad), policy on s with backward
    return target + actor_chain + denoise + actors


def sac_flops(args):
    b, w, o, a, n = args.batch, args.width, args.obs_dim, args.act_dim, 2
    q = mlp_flops(b, [o + a, w, w, 1])
    actor_net = mlp_flops(b, [o, w, w, 2 * a])
    target = actor_net + n * q
    critic = 3 * n * q
    actor = 3 * actor_net + 2 * n * q
    return target + critic + actor


def matmul_gflops(device, repeats):
    x = torch.randn(2, 256, 256, device=device)
    y = torch.randn(2, 256, 256, device=device)
    ms = median_ms(lambda: torch.bmm(x, y), repeats * 10, 10, device)
    return 2 * 2 * 256**3 / (ms * 1e-3) / 1e9


def inference_ms(loss, args, device):
    """One observation to one action with the deterministic policy, as a collector or a robot calls it.

    VDRL acts with its Gaussian actor alone (the diffusion model is the critic), so its latency is the
    actor's; the paper's Table 5 reports 3.6 ms for VDRL and 0.4 ms for SAC.
    """
    actor = loss.actor_network  # shares its weights with loss.actor_network_params
    observation = torch.randn(args.obs_dim, device=device)

    def act():
        with torch.inference_mode(), set_exploration_type(ExplorationType.DETERMINISTIC):
            actor(TensorDict(observation=observation, batch_size=[]))

    return median_ms(act, 300, 30, device)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--obs-dim", type=int, default=17)
    parser.add_argument("--act-dim", type=int, default=6)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--steps", type=int, default=10, help="diffusion steps T")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--num-samples", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--no-location-head", action="store_true", help="the denoiser without its location m(s, a)")
    parser.add_argument("--policy-delay", type=int, default=2, help="k of the derived mean VDRL update at policy_delay=k")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    data = batch(args, device)
    modes = ["eager"] + ([] if args.no_compile else ["compile"])
    results = {"device": str(device), "args": vars(args)}
    if device.type == "cuda":
        results["device_name"] = torch.cuda.get_device_name()
    variants = (("vdrl", make_vdrl, False), ("vdrl_autograd_chain", make_vdrl, False),
                ("vdrl_dense_backward", make_vdrl, False), ("vdrl_critic_only", make_vdrl, True),
                ("vdrl_antithetic", functools.partial(make_vdrl, antithetic_noise=True), False), ("sac", make_sac, False))
    eager_only = ("vdrl_autograd_chain", "vdrl_dense_backward", "vdrl_antithetic")
    contexts = {"vdrl_autograd_chain": autograd_reverse_chain, "vdrl_dense_backward": dense_chain_backward}
    for mode in modes:
        updates = {}
        for name, factory, critic_only in variants:
            if name in eager_only and mode != "eager":
                continue  # inside torch.compile the chain always runs through autograd; antithetic: eager alone
            update = make_update(factory(args, device), critic_only)
            if name in contexts:
                update = _inside(contexts[name], update)
            if mode == "compile":
                update = torch.compile(update)
                start = time.perf_counter()
                update(data)
                results[f"{name}_{mode}_compile_s"] = time.perf_counter() - start
            updates[name] = functools.partial(update, data)
        # Interleaved: one call of each in turn, so that a drift of the machine's speed falls on all of them alike.
        for name, ms in interleaved_median_ms(updates, args.repeats, 3, device).items():
            results[f"{name}_{mode}_ms"] = ms
            print(f"{name:5s} {mode:8s} {ms:8.2f} ms / update", flush=True)
    for name, factory in (("vdrl", make_vdrl), ("sac", make_sac)):
        results[f"{name}_inference_ms"] = inference_ms(factory(args, device), args, device)
    results["vdrl_gflop"] = vdrl_flops(args) / 1e9
    results["sac_gflop"] = sac_flops(args) / 1e9
    results["matmul_gflops"] = matmul_gflops(device, args.repeats)
    k = args.policy_delay
    rows = []
    for mode in modes:
        delayed = (results[f"vdrl_{mode}_ms"] + (k - 1) * results[f"vdrl_critic_only_{mode}_ms"]) / k
        results[f"vdrl_policy_delay{k}_{mode}_ms"] = delayed
        label = "eager" if mode == "eager" else "compiled"
        rows += [(f"update, {label} (ms)", results[f"vdrl_{mode}_ms"], results[f"sac_{mode}_ms"], "<= 3.0"),
                 (f"mean update, policy_delay={k}, {label}", delayed, results[f"sac_{mode}_ms"], "")]
        if mode == "eager":
            rows.append(("update, eager, chain through autograd", results["vdrl_autograd_chain_eager_ms"],
                         results["sac_eager_ms"], ""))
            rows.append(("update, eager, backward on every row", results["vdrl_dense_backward_eager_ms"],
                         results["sac_eager_ms"], ""))
            rows.append(("update, eager, antithetic eq. 10 pair", results["vdrl_antithetic_eager_ms"],
                         results["sac_eager_ms"], ""))
    rows.append(("GFLOP per update", results["vdrl_gflop"], results["sac_gflop"], ""))
    rows.append(("actor inference, 1 obs (ms)", results["vdrl_inference_ms"], results["sac_inference_ms"], ""))
    print(f"\n| {'figure':38s} | {'VDRL':>9s} | {'SAC':>9s} | {'VDRL / SAC':>10s} | target (#12) |")
    print(f"|{'-' * 40}|{'-' * 11}|{'-' * 11}|{'-' * 12}|{'-' * 14}|")
    for label, v, s, target in rows:
        print(f"| {label:38s} | {v:9.3f} | {s:9.3f} | {v / s:10.2f} | {target:12s} |")
    for mode in modes:
        gflops = results["vdrl_gflop"] / (results[f"vdrl_{mode}_ms"] * 1e-3)
        results[f"vdrl_{mode}_gflops"] = gflops
        print(f"VDRL {mode}: {gflops:.1f} GFLOP/s = {gflops / results['matmul_gflops']:.2f} of a batched 256x256 "
              f"matmul ({results['matmul_gflops']:.1f} GFLOP/s, same run; target >= 0.5)")
    hand, autograd = results["vdrl_eager_ms"], results["vdrl_autograd_chain_eager_ms"]
    print(f"eq. 13's chain by hand: {hand:.2f} ms against {autograd:.2f} ms through autograd ({autograd / hand:.2f}x)")
    anti = results["vdrl_antithetic_eager_ms"]
    print(f"algo.antithetic_noise=true: {anti:.2f} ms against {hand:.2f} ms ({anti / hand:.2f}x)")
    if device.type == "cpu":
        dense = results["vdrl_dense_backward_eager_ms"]
        print(f"its backward on the selected critic's rows: {hand:.2f} ms against {dense:.2f} ms on every row "
              f"({dense / hand:.2f}x)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
