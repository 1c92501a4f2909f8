"""The rollout collector and the evaluator on the stand-in env: truncation bootstrapping, terminal rewards,
per-env chunk resets, next-state targets and masks, deterministic evaluation on fixed seeds."""

import numpy as np
import pytest
import torch
from rl_fixtures import PointEnvConfig, PointVecEnv, make_tiny_base, train_config

from lerobot_korr.rl.buffer import RolloutBuffer
from lerobot_korr.rl.normalize import RewardNormalizer
from lerobot_korr.rl.rollout import RolloutCollector, batched_to_device, evaluate, observation_to_batch
from lerobot_korr.rl.trainer import default_make_policy

GAMMA = 0.9


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("rollout")
    cfg = train_config(tmp, make_tiny_base(tmp / "base"), policy={"actor_last_layer_std": 0.1})
    cfg.validate()
    torch.manual_seed(0)
    return default_make_policy(cfg, None)


class RecordingEnv(PointVecEnv):
    def __init__(self, cfg, num_envs):
        super().__init__(cfg, num_envs)
        self.infos, self.observations = [], []

    def step(self, actions):
        out = super().step(actions)
        self.infos.append(out[4])
        self.observations.append({k: v.copy() for k, v in out[0].items()})
        return out


def _collect(policy, env_cfg, num_envs=2, steps=8):
    env = RecordingEnv(env_cfg, num_envs)
    collector = RolloutCollector(
        env, policy, num_envs, "cpu", GAMMA, 0.95, RewardNormalizer(num_envs, GAMMA, 10.0, enabled=False)
    )
    resets = []
    original_reset = policy.reset

    def recording_reset(env_ids=None):
        resets.append(None if env_ids is None else list(env_ids))
        original_reset(env_ids)

    policy.reset = recording_reset
    try:
        collector.reset(seed=3)
        buffer = RolloutBuffer(steps, num_envs, policy.state_dim, policy.action_dim)
        stats = collector.collect(buffer)
    finally:
        del policy.reset
    return env, buffer, stats, resets


def test_truncation_is_bootstrapped_with_the_final_observation_value(policy):
    env_cfg = PointEnvConfig(episode_length=5, success_tolerance=0.0)  # never succeeds: only truncations
    env, buffer, stats, resets = _collect(policy, env_cfg)
    final_obs = env.infos[4]["final_obs"]
    with torch.no_grad():
        expected = GAMMA * policy.get_value(policy.state_vector(observation_to_batch(final_obs, "cpu")))
    assert torch.allclose(buffer.reward[4], expected)
    assert buffer.done[4].tolist() == [1.0, 1.0]
    assert torch.count_nonzero(buffer.reward[[0, 1, 2, 3, 5, 6, 7]]) == 0
    assert stats.count == 2 and stats.successes == [False, False] and stats.lengths == [5, 5]
    assert resets == [None, [0, 1]]  # all at the start, then the chunk queues of the envs that reset


def test_success_terminates_without_bootstrap(policy):
    env_cfg = PointEnvConfig(episode_length=50, success_tolerance=100.0)  # every step succeeds
    _, buffer, stats, _ = _collect(policy, env_cfg, steps=3)
    assert torch.equal(buffer.reward, torch.ones(3, 2))
    assert torch.equal(buffer.done, torch.ones(3, 2))
    assert torch.equal(buffer.dynamics_mask, torch.zeros(3, 2))
    assert stats.count == 6 and stats.success_rate == 1.0 and stats.mean_return == 1.0


def test_next_state_targets_are_the_next_observation_within_an_episode(policy):
    env_cfg = PointEnvConfig(episode_length=3, success_tolerance=0.0)
    env, buffer, _, _ = _collect(policy, env_cfg, steps=7)
    for t in range(7):
        next_x = policy.state_vector(observation_to_batch(env.observations[t], "cpu"))
        for e in range(2):
            if buffer.dynamics_mask[t, e]:
                assert torch.allclose(buffer.x_next[t, e], next_x[e])
            else:
                # The row after a reset is the new episode's first observation, not x_{t+1}.
                final_x = policy.state_vector(observation_to_batch(env.infos[t]["final_obs"], "cpu"))
                assert not torch.allclose(buffer.x_next[t, e], final_x[e])
    assert buffer.dynamics_mask[:, 0].tolist() == [1, 1, 0, 1, 1, 0, 1]


def test_evaluation_counts_first_episodes_on_fixed_seeds(policy):
    env_cfg = PointEnvConfig(episode_length=6, success_tolerance=0.0)
    env = PointVecEnv(env_cfg, 3)
    first = evaluate(policy, env, 3, n_episodes=5, seed=11, device="cpu", max_steps=7)
    second = evaluate(policy, env, 3, n_episodes=5, seed=11, device="cpu", max_steps=7)
    assert first.count == 5 and first.lengths == [6] * 5 and first.successes == [False] * 5
    assert first.returns == second.returns
    easy = evaluate(policy, PointVecEnv(PointEnvConfig(success_tolerance=100.0), 2), 2, 3, 0, "cpu", 5)
    assert easy.success_rate == 1.0 and easy.lengths == [1, 1, 1]


def test_evaluation_uses_the_residual_mean(policy, monkeypatch):
    seen = []
    original = policy.get_action_and_value

    def spy(x, a_base, residual=None, deterministic=False, noise=None):
        seen.append(deterministic)
        return original(x, a_base, residual=residual, deterministic=deterministic, noise=noise)

    monkeypatch.setattr(policy, "get_action_and_value", spy)
    evaluate(policy, PointVecEnv(PointEnvConfig(episode_length=2), 2), 2, 2, 0, "cpu", 3)
    assert seen and all(seen)


def test_evaluation_can_sample_the_residual_as_rollouts_do(policy):
    def executed(deterministic: bool) -> list[list[float]]:
        actions: list[list[float]] = []
        torch.manual_seed(0)
        env = PointVecEnv(PointEnvConfig(episode_length=4), 2)
        evaluate(
            policy,
            env,
            2,
            2,
            0,
            "cpu",
            5,
            on_step=lambda _, __, a_exe: actions.append(a_exe.flatten().tolist()),
            deterministic=deterministic,
        )
        return actions

    # Same seeds and noise stream: the same sampled actions, and not the mean's.
    assert executed(False) == executed(False) != executed(True)


def test_unfinished_evaluation_episode_counts_as_failure(policy):
    env = PointVecEnv(PointEnvConfig(episode_length=100, success_tolerance=0.0), 2)
    stats = evaluate(policy, env, 2, 2, 0, "cpu", max_steps=4)
    assert stats.lengths == [4, 4] and stats.success_rate == 0.0
    assert np.isfinite(stats.mean_return)


def test_batched_transfer_packs_every_key_into_one_copy_and_back():
    batch = {
        "observation.state": torch.arange(12.0).reshape(3, 4),
        "observation.environment_state": -torch.arange(6.0).reshape(3, 2),
        "observation.images.front": torch.rand(3, 3, 2, 2),
    }
    moved = batched_to_device(batch, "cpu")
    assert list(moved) == list(batch)
    assert all(moved[k].shape == v.shape and torch.equal(moved[k], v) for k, v in batch.items())
    # One buffer underneath: the keys are views of consecutive slices of it.
    storages = {v.untyped_storage().data_ptr() for v in moved.values()}
    assert len(storages) == 1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_training_on_the_gpu_keeps_buffer_and_update_there(tmp_path):
    from rl_fixtures import make_point_env

    from lerobot_korr.rl.trainer import Trainer

    cfg = train_config(
        tmp_path, make_tiny_base(tmp_path / "base"), num_iterations=2, eval={"at_start": False}
    )
    cfg.policy.device = "cuda"
    trainer = Trainer(cfg, make_env=make_point_env)
    result = trainer.run()
    assert result.iterations == 2 and trainer.buffer.x.device.type == "cuda"
    assert all(p.device.type == "cuda" for p in trainer.opt.actor_params + trainer.opt.critic_params)
    batch = observation_to_batch(PointVecEnv(cfg.env, 2).reset(seed=0)[0], "cuda")
    assert all(v.device.type == "cuda" for v in batch.values())
