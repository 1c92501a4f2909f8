# The ResiP baseline on one_leg, low randomness: the residual sees [x_t, a_base_t], no dynamics model.
#   lerobot-korr-train --config_path=configs/train/resip_one_leg_low.yaml --policy.base_policy_path=<base>
env:
  type: furniture
  task: one_leg
  randomness: low
policy:
  type: korr
  dynamics: none
  action_scale: 0.1
  init_log_std: -1.0
  push_to_hub: false
eval:
  freq: 10
  n_episodes: 32
  with_disturbance: true
num_envs: 16
num_workers: 2
num_iterations: 500
save_freq: 10
seed: 1000
