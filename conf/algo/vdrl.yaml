# VDRLLoss options (see torchrl_vdrl/loss.py); "paper" marks the paper's choice, the rest are ours.
name: vdrl
num_value_nets: 2      # paper: double value diffusion
selection: min         # paper: eq. 11 sample selection (mean | independent | lower_mean for ablations)
pessimism: 1.0         # paper: eq. 11's min (ours otherwise: mean - k (mean - min), TOP's pessimism; shared noise: k x the critics' disagreement)
coupling: shared       # ours: the critics' samples share their chain noise (independent: separate draws)
actor_coupling: null   # ours: eq. 13's coupling when not eq. 11's (independent: the actor's min penalises the critics' spread)
denoising_coupling: independent  # ours: eq. 10's (t, epsilon) drawn per critic (shared: one draw for all, an ablation)
antithetic_noise: false  # ours: eq. 10 scores each (t, epsilon) also at -epsilon (antithetic pairs: same objective, less gradient noise)
num_samples: 1         # ours: Monte-Carlo draws per critic in the actor loss (eq. 13)
target_samples: 1      # paper: one sample per target critic in eq. 11 (K > 1: their mean, an ablation; lower_mean: the draws that choose)
targets_per_transition: 1  # paper: one eq. 11 target per transition (M > 1: M targets, each its own eq. 10 term)
actor_value: samples   # paper: eq. 13 maximises the chain's return samples (location: the critics' m(s, a); median: their laws' medians; ablations)
actor_critics: online  # ours (SAC, DSAC-T): eq. 13 differentiates the critics (target: their Polyak copies, as eq. 13 prints)
target_policy: target  # paper (Algorithm 1): a' in eq. 11 from the Polyak target policy (online: the current one)
target_clip: null      # ours (DSAC-T's bounded TD error, a fixed bound): eq. 10 fits y clipped to m_i(s, a) +- this, raw return units
target_clip_centre: location  # ours: the clip's centre, m_i(s, a) (location) or critic i's noiseless reverse chain (chain)
target_clip_side: both  # ours: targets clipped on both sides, or only above the centre (above: windfalls) or below (below)
entropy: true          # ours (DSAC-T): SAC entropy term, automatic temperature, target entropy -|A|
alpha_init: 1.0        # ours
policy_delay: 1        # paper (Algorithm 1): actor, temperature and targets every critic update; DSAC-T uses 2
