# TorchRL's SACLoss in the same harness (same collector, buffer, evaluation, bias metric, checkpoints).
# The critic is a Q(s, a) MLP with network.critic_cells / critic_activation; the rest as for VDRL.
name: sac
num_value_nets: 2      # twin Q networks
alpha_init: 1.0        # TorchRL's default
loss_function: smooth_l1  # TorchRL's SACLoss default, a Huber loss on raw returns; l2: the MSE of Haarnoja et al. (2018)
