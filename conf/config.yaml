# VDRL on MuJoCo. Paper values (Hu et al., Table 3) are marked "paper"; every other default is ours.
defaults:
  - env: Walker2d
  - algo: vdrl
  - _self_

seed: 0                        # paper seeds: 0, 50, 100, 200
device: auto                   # ours: cuda when present, else cpu
resume: null                   # a run directory to continue from its latest checkpoint
compile: false                 # ours: torch.compile the update() closure
cudagraphs: false              # ours: replay the update as a CUDA graph (CUDA only)

collector:
  total_frames: 800_000        # paper: n_iteration 8e5 environment steps
  init_random_frames: 10_000   # ours: uniform random actions before learning starts
  frames_per_batch: 1_000      # ours: environment steps between two rounds of updates

replay_buffer:
  capacity: 1_000_000          # paper: buffer_size
  batch_size: 256              # paper: batch_size
  on_disk: false               # ours: memory-map the buffer under the run directory

optim:
  utd_ratio: 1.0               # ours: gradient updates per environment step (the paper does one)
  actor_lr: 3.0e-4             # paper: lr_phi
  critic_lr: 3.0e-4            # paper: lr_theta
  alpha_lr: 3.0e-4             # ours: SAC's temperature learning rate
  tau: 0.005                   # paper: target momentum, critics and policy
  gamma: 0.99                  # paper: discount

network:
  actor_cells: [256, 256]      # paper: 2 hidden layers of 256
  actor_activation: gelu       # paper: Activation_pi
  critic_cells: [256, 256]     # paper: 2 hidden layers of 256
  critic_activation: mish      # paper: Activation_Z

diffusion:
  steps: 10                    # paper: T
  schedule: cosine             # paper: cosine (linear and vp for the Figure 2 ablation)
  max_beta: 0.999              # ours (Nichol & Dhariwal): clip of the betas; 0.95 conditions the first reverse step (README)
  reverse_variance: posterior  # ours (DDPM, Diffusion-QL): sigma_t^2 = beta-tilde_t; beta, learned, tweedie, ddim (README)
  time_embed_dim: 16           # ours (Diffusion-QL)
  location_head: true          # ours: the denoiser is centred on a learned location m(s, a)
  location_init: zero          # ours: m(s, a)'s output layer at zero (or default: PyTorch's init)
  location_regression: 0.0     # ours: weight of (y - m(s, a))^2 added to eq. 10 (0: eq. 10 alone)
  detach_location: false       # ours: m(s, a) learns from the location regression alone, not from eq. 10
  noise_loss: l2               # paper: eq. 10's squared noise error (smooth_l1: its Huber version, an ablation)
  location_loss: l2            # ours: the location regression's squared error (smooth_l1: SAC's Huber, raw units)
  location_target: sampled     # ours: the location regression fits eq. 11's sample (or expected: DSAC-T's mean target)
  prior_std: 1.0               # ours: the spread of the law an untrained critic samples, in target standard deviations
  clip_denoised: 5.0           # ours: clamp of the predicted x_0, in target standard deviations
  normalize_returns: true      # ours: diffuse (Z - running mean) / running std of the targets
  normalizer_momentum: 0.01    # ours

eval:
  interval: 10_000             # paper: evaluate_cycle
  episodes: 10                 # paper: ten episodes per evaluation
  q_samples: 16                # ours: Monte-Carlo draws per critic for the Q estimate of the bias metric
  tail_tolerance: 0.01         # ours: drop states whose missing truncated tail weighs more than this

checkpoint:
  interval: 50_000             # ours: frames between checkpoints
  keep: 2                      # ours: checkpoints kept

debug:
  nan_reward_at_frame: null    # fault injection: a NaN reward in the batch holding this frame (tests the guard)

hydra:
  run:
    dir: outputs/${env.label}/${algo.name}/seed${seed}_${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${env.label}_${algo.name}_seed${seed}_${hydra.job.num}
  job:
    chdir: false
