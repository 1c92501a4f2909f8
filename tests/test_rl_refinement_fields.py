"""The refinement fields that close the gaps to ResiP's trainer (issue 29): the critic's input, the lr
schedule's horizon, truncation as done, the diverged-physics end, the base's deterministic sampling and
exploration noise held over a base chunk. Each test fails without its field."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_fixtures import ACTION_DIM, make_diffusion_base, random_observation
from rl_fixtures import PointEnvConfig, PointVecEnv, train_config

from lerobot_korr.policy.configuration_korr import KORRConfig
from lerobot_korr.policy.modeling_korr import KORRPolicy
from lerobot_korr.rl.buffer import RolloutBuffer
from lerobot_korr.rl.config import PPOConfig
from lerobot_korr.rl.normalize import RewardNormalizer
from lerobot_korr.rl.rollout import RolloutCollector, observation_to_batch
from lerobot_korr.rl.update import learning_rates

GAMMA = 0.9


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    return make_diffusion_base(tmp_path_factory.mktemp("fields_dp"))


def make_korr(base_dir, **overrides) -> KORRPolicy:
    small = dict(obs_lift_dim=16, lift_hidden_dims=(32,), actor_hidden_size=32, critic_hidden_size=32)
    return KORRPolicy(KORRConfig(device="cpu", base_policy_path=str(base_dir), **{**small, **overrides}))


# ---------------------------------------------------------------------------------------------- the critic


def test_critic_with_the_base_action_changes_its_value_with_it(base_dir):
    torch.manual_seed(0)
    korr = make_korr(base_dir, dynamics="none", critic_input="state_base_action")
    x = torch.randn(4, korr.state_dim)
    a, b = torch.randn(4, ACTION_DIM), torch.randn(4, ACTION_DIM)
    assert not torch.allclose(korr.get_value(x, a), korr.get_value(x, b))
    assert torch.equal(korr.get_action_and_value(x, a).value, korr.get_value(x, a))
    with pytest.raises(ValueError, match="needs the base action"):
        korr.get_value(x)
    state_only = make_korr(base_dir, dynamics="none")
    assert torch.equal(state_only.get_value(x, a), state_only.get_value(x, b))


def test_critic_with_the_base_action_refuses_bootstrapped_truncation(tmp_path, base_dir):
    cfg = train_config(tmp_path, base_dir, policy={"critic_input": "state_base_action"})
    with pytest.raises(ValueError, match="critic_input='state_base_action' needs ppo.truncation_as_done"):
        cfg.validate()
    cfg = train_config(
        tmp_path, base_dir, policy={"critic_input": "state_base_action"}, ppo={"truncation_as_done": True}
    )
    cfg.validate()


def test_unknown_choices_are_refused_by_name(base_dir):
    for field, value in [
        ("critic_input", "x"),
        ("exploration_noise", "pink"),
        ("base_initial_noise", "fresh"),
        ("base_noise_scheduler", "DPM"),
    ]:
        with pytest.raises(ValueError, match=f"{field} must be one of"):
            KORRConfig(base_policy_path=str(base_dir), **{field: value})
    with pytest.raises(ValueError, match="ppo.lr_schedule must be"):
        PPOConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="ppo.lr_horizon_iterations must be"):
        PPOConfig(lr_horizon_iterations=0)


# ---------------------------------------------------------------------------------------------- the lr


def test_learning_rate_follows_its_horizon_not_num_iterations(tmp_path, base_dir):
    def actor_lrs(num_iterations: int, **ppo) -> list[float]:
        cfg = train_config(tmp_path, base_dir, ppo={"warmup_iterations_actor": 0, **ppo})
        cfg.num_iterations = num_iterations
        return [learning_rates(cfg, i)[0] for i in range(10)]

    peak = PPOConfig().lr_actor
    # By default the cosine spans the run: a 10-iteration run decays to near 0 at its end.
    assert actor_lrs(10)[-1] < 0.05 * peak
    # With a horizon of its own, the first 10 iterations are the same whatever the run's length.
    assert actor_lrs(10, lr_horizon_iterations=1000) == actor_lrs(90, lr_horizon_iterations=1000)
    assert min(actor_lrs(10, lr_horizon_iterations=1000)) > 0.99 * peak
    assert actor_lrs(10, lr_horizon_iterations=20)[-1] == pytest.approx(
        peak * 0.5 * (1 + np.cos(np.pi * 9 / 20))
    )
    assert actor_lrs(10, lr_schedule="constant") == [peak] * 10


# ---------------------------------------------------------------------------------------------- truncation


def _collect(policy, env, steps: int, truncation_as_done: bool) -> RolloutBuffer:
    collector = RolloutCollector(
        env,
        policy,
        env.num_envs,
        "cpu",
        GAMMA,
        0.95,
        RewardNormalizer(env.num_envs, GAMMA, 10.0, enabled=False),
        truncation_as_done=truncation_as_done,
    )
    collector.reset(seed=3)
    buffer = RolloutBuffer(steps, env.num_envs, policy.state_dim, policy.action_dim)
    collector.collect(buffer)
    return buffer


def test_truncation_as_done_zeroes_the_bootstrap(base_dir):
    torch.manual_seed(0)
    policy = make_korr(base_dir, dynamics="none", critic_last_layer_bias_const=0.5)
    env_cfg = PointEnvConfig(episode_length=5, success_tolerance=0.0)  # never succeeds: only truncations
    bootstrapped = _collect(policy, PointVecEnv(env_cfg, 2), 8, truncation_as_done=False)
    done = _collect(policy, PointVecEnv(env_cfg, 2), 8, truncation_as_done=True)
    assert (bootstrapped.reward[4] > 0).all()  # gamma * V(final obs), V ~ 0.5
    assert torch.count_nonzero(done.reward) == 0
    assert done.done[4].tolist() == [1.0, 1.0]
    # GAE does not carry the next episode's value across the cap either.
    assert done.returns[4].abs().max() < 1e-6


class DivergingEnv(PointVecEnv):
    """The furniture env's divergence: env 0 terminates without success at step 3 and resets to a state
    whose value is large."""

    def step(self, actions):
        obs, reward, terminated, truncated, info = super().step(actions)
        if self._total_steps == 3:
            terminated = terminated.copy()
            terminated[0] = True
            info = {**info, "final_obs": {k: v.copy() for k, v in obs.items()}}
        return obs, reward, terminated, truncated, info


def test_a_diverged_step_never_bootstraps(base_dir):
    torch.manual_seed(0)
    policy = make_korr(base_dir, dynamics="none", critic_last_layer_bias_const=0.5)
    env = DivergingEnv(PointEnvConfig(episode_length=50, success_tolerance=0.0), 2)
    buffer = _collect(policy, env, 6, truncation_as_done=False)
    assert buffer.reward[2, 0] == 0 and buffer.done[2, 0] == 1
    assert buffer.returns[2, 0] == 0  # no value of the reset state flows back


def test_the_furniture_env_terminates_a_diverged_episode(monkeypatch):
    from lerobot_korr.envs import furniture_env
    from lerobot_korr.envs.furniture_env import FurnitureEnv

    env = FurnitureEnv(task="reach")
    env.reset(seed=0)
    step = furniture_env.mujoco.mj_step

    def diverging_step(model, data, nstep=1):
        step(model, data, nstep=nstep)
        data.qpos[0] = np.nan

    monkeypatch.setattr(furniture_env.mujoco, "mj_step", diverging_step)
    action = np.zeros(10, dtype=np.float32)
    action[:3] = env.world.tcp_pose()[0]
    action[3:9] = [1, 0, 0, 0, 1, 0]  # a valid 6D rotation
    _, reward, terminated, truncated, info = env.step(action)
    assert info.get("physics_unstable") and terminated and not truncated and reward == 0
    env.close()


# ---------------------------------------------------------------------------------------------- the base


def test_deterministic_base_gives_the_same_chunk_twice(base_dir):
    obs = random_observation(3, seed=1)
    for noise in ("fixed", "zero"):
        korr = make_korr(base_dir, base_noise_scheduler="DDIM", base_initial_noise=noise)
        normalized = korr.frozen_base.normalize(obs)
        torch.manual_seed(0)
        first = korr.frozen_base.chunk(normalized)
        torch.manual_seed(1)
        assert torch.equal(first, korr.frozen_base.chunk(normalized))
    seeded = [
        make_korr(base_dir, base_noise_scheduler="DDIM", base_initial_noise="fixed", base_noise_seed=s)
        for s in (0, 1)
    ]
    chunks = [k.frozen_base.chunk(k.frozen_base.normalize(obs)) for k in seeded]
    assert not torch.allclose(chunks[0], chunks[1])
    random = make_korr(base_dir)
    normalized = random.frozen_base.normalize(obs)
    assert not torch.allclose(random.frozen_base.chunk(normalized), random.frozen_base.chunk(normalized))


def test_fixed_noise_with_ddpm_is_refused_by_name(base_dir):
    with pytest.raises(ValueError, match="base_initial_noise='fixed' needs base_noise_scheduler='DDIM'"):
        make_korr(base_dir, base_initial_noise="fixed")
    from lerobot_korr.policy.base import FrozenBase

    with pytest.raises(ValueError, match="needs a DDIM sampler"):
        FrozenBase(base_dir, "cpu", initial_noise="zero")


def test_the_base_sampling_is_saved_with_the_policy(tmp_path, base_dir):
    korr = make_korr(
        base_dir, base_noise_scheduler="DDIM", base_initial_noise="zero", base_num_inference_steps=2
    )
    korr.save_pretrained(tmp_path / "saved")
    loaded = KORRPolicy.from_pretrained(tmp_path / "saved")
    assert loaded.base_config.noise_scheduler_type == "DDIM" and loaded.base_config.num_inference_steps == 2
    obs = random_observation(2, seed=4)
    chunk = korr.frozen_base.chunk(korr.frozen_base.normalize(obs))
    assert torch.equal(chunk, loaded.frozen_base.chunk(loaded.frozen_base.normalize(obs)))


# ---------------------------------------------------------------------------------------------- the noise


def _step_noises(
    korr: KORRPolicy, steps: int, reset_at: dict[int, list[int]] | None = None
) -> list[torch.Tensor]:
    obs = random_observation(2, seed=2)
    korr.reset()
    noises = []
    for t in range(steps):
        if reset_at and t in reset_at:
            korr.reset(env_ids=reset_at[t])
        _, a_base = korr.normalized_inputs(obs)
        noises.append(korr.exploration_noise(a_base).clone())
    return noises


def test_held_noise_is_constant_within_a_chunk_and_changes_at_a_new_chunk(base_dir):
    korr = make_korr(base_dir, exploration_noise="chunk")
    n = korr.n_action_steps
    noises = _step_noises(korr, 2 * n + 1)
    for t in range(1, n):
        assert torch.equal(noises[t], noises[0])
        assert torch.equal(noises[n + t], noises[n])
    assert not torch.allclose(noises[n], noises[0])
    assert not torch.allclose(noises[2 * n], noises[n])
    # A sub-env that resets starts a new chunk, and only its noise is drawn anew.
    noises = _step_noises(korr, 4, reset_at={2: [1]})
    assert torch.equal(noises[2][0], noises[1][0]) and not torch.allclose(noises[2][1], noises[1][1])
    per_step = _step_noises(make_korr(base_dir), 2)
    assert not torch.allclose(per_step[0], per_step[1])


def test_held_noise_drives_the_rollout_sample(base_dir):
    torch.manual_seed(0)
    korr = make_korr(base_dir, dynamics="none", exploration_noise="chunk", init_log_std=0.0)
    buffer = _collect(korr, PointVecEnv(PointEnvConfig(episode_length=50), 2), korr.n_action_steps, False)
    mean = korr.get_action_and_value(buffer.x[0], buffer.a_base[0], deterministic=True).mean
    # The residual's mean is zero at initialization, so the sample is the (held) noise itself.
    assert torch.count_nonzero(mean) == 0
    assert torch.allclose(buffer.residual, buffer.residual[0].expand_as(buffer.residual))


def test_residual_dimensions_and_per_dimension_std(base_dir):
    torch.manual_seed(0)
    stds = tuple(float(v) for v in np.linspace(-2, -1, ACTION_DIM))
    korr = make_korr(
        base_dir, residual_action_dims=(0, 2), init_log_std_per_dim=stds, actor_last_layer_std=1.0
    )
    x, a = torch.randn(64, korr.state_dim), torch.randn(64, ACTION_DIM)
    out = korr.get_action_and_value(x, a)
    others = [d for d in range(ACTION_DIM) if d not in (0, 2)]
    assert torch.count_nonzero(out.residual[:, others]) == 0 and torch.count_nonzero(out.mean[:, others]) == 0
    assert torch.count_nonzero(out.residual[:, [0, 2]]) == 128
    assert torch.allclose(korr.actor_log_std, torch.tensor(stds))
    expected = torch.distributions.Normal(out.mean[:, [0, 2]], torch.tensor(stds)[[0, 2]].exp())
    assert torch.allclose(out.log_prob, expected.log_prob(out.residual[:, [0, 2]]).sum(-1))
    for bad, message in [
        ({"residual_action_dims": (ACTION_DIM,)}, "outside the base's"),
        ({"init_log_std_per_dim": (0.0,)}, "init_log_std_per_dim has 1 values"),
    ]:
        with pytest.raises(ValueError, match=message):
            make_korr(base_dir, **bad)


def test_the_closing_value_does_not_advance_the_base_twice(base_dir):
    """Across iterations without reset, the closing value's (x, a_base) is the next step's decision."""
    torch.manual_seed(0)
    korr = make_korr(base_dir, dynamics="none")
    env = PointVecEnv(PointEnvConfig(episode_length=50), 2)
    collector = RolloutCollector(
        env, korr, 2, "cpu", GAMMA, 0.95, RewardNormalizer(2, GAMMA, 10.0, enabled=False)
    )
    collector.reset(seed=0)
    first, second = (RolloutBuffer(3, 2, korr.state_dim, korr.action_dim) for _ in range(2))
    collector.collect(first)
    queue_index = korr.frozen_base._chunk_index.clone()
    collector.collect(second)
    # 3 steps and the closing value (4th action of the chunk), which step 4 uses: 2 more and the close.
    assert queue_index.tolist() == [4, 4] and korr.frozen_base._chunk_index.tolist() == [7, 7]
    x_next = korr.state_vector(observation_to_batch(collector.obs, "cpu"))
    assert torch.allclose(second.x_next[-1], x_next)
