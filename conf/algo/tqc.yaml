# TorchRL's TQCLoss in the same harness (same collector, buffer, evaluation, bias metric, checkpoints).
# Ensemble and quantile values from Kuznetsov et al. (2020) for MuJoCo (also TorchRL's TQCLoss defaults);
# the networks keep this harness's network.* cells, so only the loss differs from the other algorithms.
name: tqc
num_value_nets: 5                  # critics in the ensemble
num_quantiles: 25                  # return atoms per critic
top_quantiles_to_drop_per_net: 2   # d: 2 x 5 = 10 of the 125 pooled target atoms dropped (Hopper in the paper: 5)
alpha_init: 1.0                    # TorchRL's default
