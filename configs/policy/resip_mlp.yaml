# ResiP + non-linear dynamics (the paper's appendix E): a 2-layer MLP predicts the next
# state f(x_t, a_base_t), the residual conditions on it. Hyper-parameters from Table 7.
# Use: lerobot-train --config_path=configs/policy/resip_mlp.yaml --policy.base_policy_path=<dp checkpoint> \
#        --dataset.repo_id=<expert data> --dataset.root=<dir>      (offline dynamics warm start)
policy:
  type: korr
  dynamics: mlp
  mlp_dynamics_hidden_dim: 256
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
