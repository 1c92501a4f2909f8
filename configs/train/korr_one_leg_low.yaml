# KORR on one_leg, low randomness: the paper's Algorithm 1 with ResiP's PPO settings (Table 7 for the
# residual/critic/Koopman sizes). Pass the base on the command line:
#   lerobot-korr-train --config_path=configs/train/korr_one_leg_low.yaml \
#       --policy.base_policy_path=<diffusion checkpoint dir or Hub repo>
# The same file trains the baselines with --policy.dynamics=none (ResiP) or --policy.dynamics=mlp.
env:
  type: furniture
  task: one_leg
  randomness: low
  disturbance: false
policy:
  type: korr
  dynamics: koopman
  obs_lift_dim: 256
  action_scale: 0.1
  # The paper's -1.0 buries the committed base's successes in exploration noise: sampled from a fresh
  # residual (std 0.1 * e^-1 of the normalized action, ~3-8 mm of position a step) it succeeded in 1 of
  # 64 episodes against 6 of 64 for its mean; -3.0 kept 2 of 64, and the damage is done by the noise on
  # the position (results/exploration_noise_one_leg_low.md).
  init_log_std: -3.0
  learn_std: false
  detach_dynamics_from_rl: false
  push_to_hub: false
ppo:
  gamma: 0.999
  gae_lambda: 0.95
  clip_coef: 0.2
  vf_coef: 1.0
  ent_coef: 0.0
  dynamics_coef: 1.0
  norm_adv: true
  normalize_reward: false
  max_grad_norm: 1.0
  target_kl: 0.1
  update_epochs: 50
  num_minibatches: 1
  lr_actor: 3.0e-4
  lr_critic: 5.0e-3
  warmup_iterations_actor: 10
  warmup_iterations_critic: 10
eval:
  freq: 10
  n_episodes: 32
  with_disturbance: true
num_envs: 16
num_workers: 2
# One full 700-step episode per env per iteration (null = the task's episode cap).
steps_per_iteration: null
num_iterations: 500
save_freq: 10
seed: 1000
