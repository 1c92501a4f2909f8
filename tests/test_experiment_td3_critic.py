"""experiments/td3_critic.py: the demo ranking against a critic whose preferences are known, and the whole
script on a TD3 checkpoint of the point-env stand-in."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
import torch
from experiment_modules import load_experiment
from rl_fixtures import make_point_env, make_tiny_base, td3_config, write_point_demos

from lerobot_korr.rl.checkpoint import last_checkpoint
from lerobot_korr.rl.replay import TransitionReplay
from lerobot_korr.rl.trainer import train

critic = load_experiment("td3_critic")


class _DistanceCritic(torch.nn.Module):
    """Two heads, both -|a - target|^2 over the input's last `action_dim` columns: the nearer the better."""

    def __init__(self, target: torch.Tensor) -> None:
        super().__init__()
        self.target = target

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        action = inputs[:, -self.target.shape[-1] :]
        q = -(action - self.target[: inputs.shape[0]]).pow(2).sum(-1)
        return torch.stack([q, q])


def test_demo_ranking_follows_a_critic_that_prefers_the_expert():
    frames, state_dim, action_dim = 5, 3, 2
    demos = TransitionReplay(
        frames, 1, state_dim, action_dim, n_step=1, gamma=0.9, generator=torch.Generator(), demo=True
    )
    expert = torch.tensor([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0], [1.0, 1.0], [0.2, 0.4]])
    base = torch.zeros(frames, action_dim)
    for t in range(frames):
        demos.add(
            x=torch.zeros(1, state_dim),
            a_base=base[t : t + 1],
            a_exe=expert[t : t + 1],
            reward=torch.zeros(1),
            x_next=torch.zeros(1, state_dim),
            a_base_next=torch.zeros(1, action_dim),
            terminal=torch.zeros(1, dtype=torch.bool),
            ended=torch.tensor([t == frames - 1]),
        )
    # The policy closes 3/4 of the base-to-expert gap on every frame: nearer the expert than the base.
    policy = SimpleNamespace(
        residual_mean=lambda x, a_base: None,
        executed_action=lambda a_base, _: a_base + 0.75 * (expert - a_base),
        residual=SimpleNamespace(action_mask=torch.ones(action_dim)),
        config=SimpleNamespace(action_scale=2.0),
    )
    algorithm = SimpleNamespace(
        policy=policy,
        demos=demos,
        critic=_DistanceCritic(expert),
        _critic_input=lambda x, a_base, action: torch.cat([x, a_base, action], dim=-1),
    )
    out = critic.demo_preferences(algorithm)
    assert out["frames"] == frames
    assert out["expert_over_policy"] == 1.0 and out["policy_over_base"] == 1.0
    assert out["expert_over_base"] == 1.0 and out["reachable_expert_over_policy"] == 1.0
    assert out["mean_q"]["expert"] == 0.0 and out["mean_q_gap_expert_minus_policy"] > 0
    assert out["demo_gap_closed"] == pytest.approx(1 - 0.25**2)
    assert out["mean_action_distance"]["policy_to_expert"] == pytest.approx(
        0.25 * out["mean_action_distance"]["base_to_expert"]
    )
    # A critic that prefers the base's action ranks the other way round.
    algorithm.critic = _DistanceCritic(base)
    flipped = critic.demo_preferences(algorithm)
    assert flipped["expert_over_policy"] == 0.0 and flipped["policy_over_base"] == 0.0
    # With a bound of 0.5 the reachable expert action is the gap clipped: (1, 1) -> (0.5, 0.5) on frame 3.
    policy.config.action_scale = 0.5
    algorithm.critic = _DistanceCritic(expert)
    bounded = critic.demo_preferences(algorithm)
    assert bounded["mean_q"]["reachable_expert"] < 0 and bounded["mean_q"]["expert"] == 0.0


def test_the_script_on_a_td3_checkpoint(tmp_path):
    base_dir = make_tiny_base(tmp_path / "base")
    demos = write_point_demos(tmp_path / "demos")
    cfg = td3_config(
        tmp_path, base_dir, td3={"demo_datasets": [str(demos)]}, num_iterations=2, env={"episode_length": 6}
    )
    train(cfg, make_env=make_point_env)
    record = critic.td3_critic(last_checkpoint(tmp_path / "run"), rollouts=2, make_env=make_point_env)
    assert record["iteration"] == 2 and record["env_steps"] == 64
    online = record["online"]
    # 2 rollouts of 4 envs x 8 steps, 6-step episodes: each env's first episode ends inside each rollout.
    assert online["rollouts"] == 2
    assert online["episodes_ended"] >= 8 and online["rows_with_mc_return"] >= 8 * 6
    assert 0 <= online["successes"] <= online["episodes_ended"]
    assert record["demos"]["frames"] > 0
    assert 0.0 <= record["demos"]["expert_over_policy"] <= 1.0
    json.dumps(record)


def test_the_script_refuses_a_ppo_run(tmp_path):
    from rl_fixtures import train_config

    base_dir = make_tiny_base(tmp_path / "base")
    cfg = train_config(tmp_path, base_dir, num_iterations=1, eval={"at_start": False, "freq": 0})
    train(cfg, make_env=make_point_env)
    with pytest.raises(ValueError, match="--algorithm=ppo run"):
        critic.td3_critic(last_checkpoint(tmp_path / "run"), make_env=make_point_env)
