# KORR (the paper's method): the residual conditions on the Koopman-imagined next latent
# z' = A g(x_t) + B a_base_t. Hyper-parameters from the paper's Table 7.
# Use: lerobot-train --config_path=configs/policy/korr.yaml --policy.base_policy_path=<dp checkpoint> \
#        --dataset.repo_id=<expert data> --dataset.root=<dir>      (offline dynamics warm start)
policy:
  type: korr
  dynamics: koopman
  obs_lift_dim: 256
  lift_hidden_dims: [256]
  # stable: ||A||_2 <= 1; the official code's unconstrained A is `free` (docs/results.md, on why)
  koopman_operator: stable
  koopman_init_std: 1.0
  detach_dynamics_from_rl: false
  goal_conditioned: false
  action_scale: 0.1
  init_log_std: -1.0
  learn_std: false
  actor_hidden_size: 256
  actor_num_layers: 2
  actor_activation: relu
  actor_last_layer_std: 0.0
  actor_bias_on_last_layer: false
  critic_hidden_size: 256
  critic_num_layers: 2
  critic_activation: relu
  critic_last_layer_std: 0.25
  critic_last_layer_bias_const: 0.25
  push_to_hub: false
