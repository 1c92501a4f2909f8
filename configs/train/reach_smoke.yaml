# A quick check of the whole pipeline on the short reach task (40-step episodes): a few minutes of CPU.
#   lerobot-korr-train --config_path=configs/train/reach_smoke.yaml --policy.base_policy_path=<base>
env:
  type: furniture
  task: reach
  randomness: low
policy:
  type: korr
  dynamics: koopman
  obs_lift_dim: 64
  lift_hidden_dims: [128]
  actor_hidden_size: 128
  critic_hidden_size: 128
  action_scale: 0.1
  push_to_hub: false
ppo:
  update_epochs: 10
  num_minibatches: 4
  warmup_iterations_actor: 2
  warmup_iterations_critic: 2
eval:
  freq: 5
  n_episodes: 32
num_envs: 16
num_workers: 2
steps_per_iteration: 40
num_iterations: 40
save_freq: 5
seed: 1000
