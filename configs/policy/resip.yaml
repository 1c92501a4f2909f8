# ResiP baseline: the residual conditions on the state and the base action [x_t, a_base_t].
# No dynamics model (nothing to warm-start offline). Hyper-parameters from the paper's Table 7.
# Use with the PPO trainer (it has no dynamics to warm-start with lerobot-train), e.g. the policy
# section of a lerobot-korr-train --config_path file, or: --policy.type=korr --policy.dynamics=none
policy:
  type: korr
  dynamics: none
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
