# TorchRL's TD3Loss in the same harness (same collector, buffer, evaluation, bias metric, checkpoints).
# Deterministic tanh actor (network.actor_cells) and twin Q networks (network.critic_cells); values from
# Fujimoto et al. (2018), also TorchRL's sota-implementations/td3 defaults.
name: td3
num_value_nets: 2        # clipped double Q
policy_noise: 0.2        # target policy smoothing: std of the noise on the target action
noise_clip: 0.5          # ... clipped to +-0.5
exploration_sigma: 0.1   # std of the Gaussian noise added to collected actions
policy_delay: 2          # actor and target updates once every 2 critic updates
