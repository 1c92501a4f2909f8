"""Issue 28's speed-ups of the frozen base: DPM-Solver++ on the base's own schedule, samplers for several
threads, and the overlapped rollout/evaluation loops (env groups stepping apart), which must give the
sequential loop's trajectories with a deterministic base.

The trajectory tests run a point mass in `BatchedVectorEnv` worker processes: float32 kernels round
differently at another batch size (the overlapped loop runs the policy on one group's rows at a time), by
~1e-6, and the furniture env's contact physics grows such a difference ~3x a step (to 0.1 in 10 steps
here), so on it no two loops that batch differently can be compared; the point mass keeps it at 1e-6.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from policy_fixtures import chunks_from_threads, make_diffusion_base, random_observation
from rl_fixtures import (
    ACTION_DIM,
    ENV_DIM,
    STATE_DIM,
    PointEnvConfig,
    PointVecEnv,
    checkpoint_weights,
    metric_rows,
    train_config,
)

from lerobot_korr.envs import make_vector_env
from lerobot_korr.envs.configs import FurnitureEnvConfig
from lerobot_korr.envs.vector import BatchedVectorEnv
from lerobot_korr.policy.base import FrozenBase, dpm_solver_scheduler
from lerobot_korr.policy.configuration_korr import KORRConfig
from lerobot_korr.policy.modeling_korr import KORRPolicy
from lerobot_korr.rl.buffer import RolloutBuffer
from lerobot_korr.rl.normalize import RewardNormalizer
from lerobot_korr.rl.rollout import RolloutCollector, evaluate

NUM_ENVS = 4
EPISODE_LENGTH = 11
TOLERANCE = dict(atol=1e-5, rtol=1e-5)


class PointEnv(gym.Env):
    """One point mass moving halfway to the action's first 3 entries each step; each seed's episodes end
    at their own cap (8 to 12 steps: resets land anywhere in a chunk, at different steps per env) or when
    the goal is reached."""

    metadata = {"render_fps": 10}

    def __init__(self) -> None:
        self.action_space = gym.spaces.Box(-2.0, 2.0, (ACTION_DIM,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
                "environment_state": gym.spaces.Box(-np.inf, np.inf, (ENV_DIM,), np.float32),
            }
        )
        self._rng = np.random.default_rng(0)
        self._cap = 10

    def _obs(self) -> dict[str, np.ndarray]:
        agent = np.zeros(STATE_DIM, np.float32)
        agent[:3] = self._pos
        env = np.zeros(ENV_DIM, np.float32)
        env[:3], env[3:6] = self._goal, self._goal - self._pos
        return {"agent_pos": agent, "environment_state": env}

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._cap = 8 + seed % 5
        self._pos = self._rng.uniform(-0.1, 0.1, 3)
        self._goal = np.array([0.3, 0.0, 0.2]) + self._rng.uniform(-0.1, 0.1, 3)
        self._t = 0
        return self._obs(), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self._pos = self._pos + 0.5 * (np.clip(np.asarray(action, np.float64)[:3], -2, 2) - self._pos)
        self._t += 1
        success = bool(np.linalg.norm(self._pos - self._goal) < 0.05)
        return (
            self._obs(),
            float(success),
            success,
            self._t >= self._cap and not success,
            {"is_success": success},
        )


def point_envs(overlap: bool) -> BatchedVectorEnv:
    return BatchedVectorEnv([PointEnv] * NUM_ENVS, num_workers=2, step_in_caller=not overlap)


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    return make_diffusion_base(tmp_path_factory.mktemp("speed_dp"), n_obs_steps=2)


@pytest.fixture(scope="module")
def envs():
    """(sequential, overlapped) point-mass vector envs, 4 envs in 2 worker processes."""
    pair = point_envs(False), point_envs(True)
    yield pair
    for vec in pair:
        vec.close()


@pytest.fixture(scope="module")
def furniture_envs():
    cfg = FurnitureEnvConfig(task="one_leg", randomness="low", episode_length=EPISODE_LENGTH)
    sequential = make_vector_env(cfg, num_envs=NUM_ENVS, num_workers=2)
    overlapped = make_vector_env(cfg, num_envs=NUM_ENVS, num_workers=2, overlap=True)
    yield sequential, overlapped
    sequential.close()
    overlapped.close()


def make_korr(base_dir, **overrides) -> KORRPolicy:
    small = dict(obs_lift_dim=16, lift_hidden_dims=(32,), actor_hidden_size=32, critic_hidden_size=32)
    fields = dict(base_noise_scheduler="DDIM", base_initial_noise="zero", **small)
    return KORRPolicy(
        KORRConfig(device="cpu", base_policy_path=str(base_dir), **{**fields, **overrides})
    ).eval()


def _run_both(policy: KORRPolicy, envs, run) -> list:
    return [run(policy, vec, overlap) for vec, overlap in zip(envs, (False, True), strict=True)]


def test_overlapped_evaluation_gives_the_sequential_episodes(base_dir, envs):
    policy = make_korr(base_dir, actor_last_layer_std=1.0)  # a non-zero residual acts too

    def run(policy, vec, overlap):
        steps = []
        stats = evaluate(
            policy,
            vec,
            NUM_ENVS,
            6,
            seed=100,
            device="cpu",
            max_steps=30,
            on_step=lambda e, x, a: steps.append((e.copy(), x.clone(), a.clone())),
            overlap=overlap,
        )
        return stats, steps

    (stats, steps), (stats_o, steps_o) = _run_both(policy, envs, run)
    assert stats == stats_o and len(set(stats.lengths)) > 1
    assert len(steps) == len(steps_o) > 12
    for (episodes, x, a), (episodes_o, x_o, a_o) in zip(steps, steps_o, strict=True):
        assert np.array_equal(episodes, episodes_o)
        torch.testing.assert_close(x_o, x, **TOLERANCE)
        torch.testing.assert_close(a_o, a, **TOLERANCE)


def test_overlapped_rollouts_fill_the_sequential_buffers(base_dir, envs):
    policy = make_korr(base_dir, actor_last_layer_std=1.0)
    # The residual's noise as a function of its row's base action: the same for an env in both loops,
    # whichever order the loops draw random numbers in.
    policy.exploration_noise = lambda like: torch.sin(3.0 * like + 1.0)

    def run(policy, vec, overlap):
        torch.manual_seed(0)
        collector = RolloutCollector(
            vec,
            policy,
            NUM_ENVS,
            "cpu",
            0.99,
            0.95,
            RewardNormalizer(NUM_ENVS, 0.99, 10.0, True),
            overlap=overlap,
        )
        collector.reset(seed=7)
        out = []
        for _ in range(2):  # the second starts from the first's closing (x, a_base) and queues
            buffer = RolloutBuffer(14, NUM_ENVS, policy.state_dim, policy.action_dim)
            out.append((buffer, collector.collect(buffer)))
        return out, collector.obs

    (rollouts, obs), (rollouts_o, obs_o) = _run_both(policy, envs, run)
    for (buffer, stats), (buffer_o, stats_o) in zip(rollouts, rollouts_o, strict=True):
        assert stats == stats_o and stats.count >= NUM_ENVS
        assert torch.equal(buffer.done, buffer_o.done)
        for name in (
            "x",
            "a_base",
            "residual",
            "a_exe",
            "log_prob",
            "value",
            "reward",
            "advantages",
            "x_next",
        ):
            torch.testing.assert_close(getattr(buffer_o, name), getattr(buffer, name), **TOLERANCE)
    for key in obs:
        np.testing.assert_allclose(obs_o[key], obs[key], **TOLERANCE)


def test_overlapped_rollout_holds_chunk_noise_per_env(base_dir, envs):
    torch.manual_seed(0)
    policy = make_korr(base_dir, dynamics="none", exploration_noise="chunk", init_log_std=0.0)
    vec = envs[1]
    collector = RolloutCollector(
        vec, policy, NUM_ENVS, "cpu", 0.99, 0.95, RewardNormalizer(NUM_ENVS, 0.99, 10.0, False), overlap=True
    )
    collector.reset(seed=3)
    steps = 30
    buffer = RolloutBuffer(steps, NUM_ENVS, policy.state_dim, policy.action_dim)
    collector.collect(buffer)
    # The residual's mean is zero at initialization, so its sample is the held noise: one draw per env and
    # chunk (8 steps from each episode's start), each env its own.
    residual, done = buffer.residual, buffer.done.bool()
    for env in range(NUM_ENVS):
        episode_step = 0
        for t in range(1, steps):
            episode_step = 0 if done[t - 1, env] else episode_step + 1
            new_chunk = episode_step % policy.n_action_steps == 0
            assert torch.equal(residual[t, env], residual[t - 1, env]) != new_chunk, (t, env)
    assert not torch.allclose(residual[0, 0], residual[0, 1])


def test_dpm_solver_samples_on_the_base_schedule(base_dir):
    base = FrozenBase(base_dir, "cpu", 5, "DPMSolver++", initial_noise="zero")
    scheduler = base.policy.diffusion.noise_scheduler
    config = base.config
    assert config.noise_scheduler_type == "DPMSolver++"
    for name in ("num_train_timesteps", "beta_schedule", "beta_start", "beta_end", "prediction_type"):
        assert scheduler.config[name] == getattr(config, name)
    assert (
        scheduler.config.algorithm_type == "dpmsolver++"
        and scheduler.config.thresholding == config.clip_sample
    )
    normalized = base.normalize(random_observation(3, seed=0))
    first = base.chunk(normalized)
    assert torch.isfinite(first).all() and torch.equal(first, base.chunk(normalized))  # deterministic
    # Its clipping is DDIM's clip_sample: with a range of 1 diffusers' dynamic thresholding clamps the
    # same way (its scale is clamped to [1, 1]), which this checks it against.
    from diffusers import DPMSolverMultistepScheduler

    reference = DPMSolverMultistepScheduler.from_config(scheduler.config, sample_max_value=1.0)
    base.policy.diffusion.noise_scheduler = reference
    assert config.clip_sample_range == 1.0
    torch.testing.assert_close(base.chunk(normalized), first, atol=1e-6, rtol=0)
    assert dpm_solver_scheduler(config).config.timestep_spacing == "leading"


def test_thread_samplers_predict_concurrently_as_alone(base_dir):
    base = FrozenBase(base_dir, "cpu", 4, "DPMSolver++", initial_noise="fixed")
    normalized = base.normalize(random_observation(4, seed=1))
    inputs = {k: normalized[k].unsqueeze(1).expand(-1, 2, -1) for k in base.input_keys}
    alone = base.predict_chunk(inputs)
    samplers = [base.thread_sampler() for _ in range(2)]
    shared = samplers[0].diffusion.unet.parameters().__next__()
    assert shared.data_ptr() == next(base.policy.diffusion.unet.parameters()).data_ptr()
    assert samplers[0].diffusion.noise_scheduler is not base.policy.diffusion.noise_scheduler
    outputs = chunks_from_threads(base, inputs)
    for chunks in outputs:
        for chunk in chunks:
            assert torch.equal(chunk, alone)


def test_env_groups_step_like_the_whole_env(furniture_envs):
    sequential, overlapped = furniture_envs
    groups = overlapped.split_groups(2)
    assert [list(g.envs) for g in groups] == [[0, 1], [2, 3]]
    obs, _ = sequential.reset(seed=5)
    obs_o, _ = overlapped.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(3):
        actions = np.concatenate([obs["agent_pos"][:, :9], rng.uniform(-1, 1, (NUM_ENVS, 1))], axis=1)
        obs, reward, terminated, truncated, _ = sequential.step(actions)
        for g in reversed(groups):  # out of order: each group is its own
            g.step_async(actions[g.envs.start : g.envs.stop])
        with pytest.raises(RuntimeError, match="while 2 env group"):
            overlapped.reset(seed=5)
        parts = [g.step_wait() for g in groups]
        for key in obs:
            assert np.array_equal(np.concatenate([p[0][key] for p in parts]), obs[key])
        assert np.array_equal(np.concatenate([p[1] for p in parts]), reward)
    with pytest.raises(RuntimeError, match="not stepping"):
        groups[0].step_wait()


def test_refused_combinations_name_themselves(base_dir, furniture_envs):
    with pytest.raises(
        ValueError, match="base_initial_noise='zero' needs base_noise_scheduler='DDIM' or 'DPMSolver"
    ):
        KORRConfig(base_policy_path=str(base_dir), base_initial_noise="zero", base_noise_scheduler="DDPM")
    KORRConfig(base_policy_path=str(base_dir), base_initial_noise="zero", base_noise_scheduler="DPMSolver++")
    with pytest.raises(
        ValueError, match="base_noise_scheduler='DPMSolver\\+\\+' needs base_num_inference_steps"
    ):
        FrozenBase(base_dir, "cpu", 100, "DPMSolver++")
    with pytest.raises(ValueError, match="base_noise_scheduler must be one of"):
        FrozenBase(base_dir, "cpu", 4, "Euler")
    cfg = FurnitureEnvConfig(task="one_leg", randomness="low")
    with pytest.raises(ValueError, match="overlap needs 2 env worker processes and 2 envs"):
        make_vector_env(cfg, num_envs=4, num_workers=1, overlap=True)
    with pytest.raises(ValueError, match="split_groups needs every env in a worker process"):
        furniture_envs[0].split_groups(2)
    policy = make_korr(base_dir)
    point = PointVecEnv(PointEnvConfig(episode_length=5), 2)
    with pytest.raises(ValueError, match="overlap needs a vector env that steps groups of envs apart"):
        RolloutCollector(
            point, policy, 2, "cpu", 0.99, 0.95, RewardNormalizer(2, 0.99, 10.0, False), overlap=True
        )


def test_overlapped_training_run_gives_the_sequential_run(tmp_path, base_dir):
    """`--overlap=true`: PPO's rollouts and the evaluations step the env groups apart, and the run's
    metrics and weights are the sequential run's (to float32 rounding of the smaller batches)."""
    from lerobot_korr.rl.checkpoint import last_checkpoint
    from lerobot_korr.rl.trainer import default_make_policy, train

    asked, whole_steps = [], {False: 0, True: 0}

    class CountingEnv(BatchedVectorEnv):
        """Counts steps of all envs together, which an overlapped loop never takes (its groups step)."""

        def step(self, actions):
            whole_steps[not self.step_in_caller] += 1
            return super().step(actions)

    def make_env(env_cfg, num_envs, num_workers, overlap=False):
        asked.append(overlap)
        return CountingEnv([PointEnv] * num_envs, num_workers=2, step_in_caller=not overlap)

    def make_policy(cfg, pretrained_dir):
        policy = default_make_policy(cfg, pretrained_dir)
        # Noise as a function of each row's base action: the same in both loops, whatever the draw order.
        policy.exploration_noise = lambda like: torch.sin(3.0 * like + 1.0)
        return policy

    deterministic = {"base_noise_scheduler": "DDIM", "base_initial_noise": "zero"}
    runs = {}
    for overlap in (False, True):
        cfg = train_config(
            tmp_path / str(overlap), base_dir, policy=deterministic, num_workers=2, overlap=overlap
        )
        train(cfg, make_policy=make_policy, make_env=make_env)
        runs[overlap] = tmp_path / str(overlap) / "run"
    assert asked == [False, True]
    assert whole_steps[False] > 0 and whole_steps[True] == 0, whole_steps
    sequential, overlapped = (metric_rows(runs[o]) for o in (False, True))
    for key in ("train/episodes", "train/episode_length", "eval/episodes", "eval/episode_length"):
        assert [r.get(key) for r in overlapped] == [r.get(key) for r in sequential], key
    for key in ("loss/value", "loss/policy", "loss/dynamics", "ppo/approx_kl"):
        got = [r[key] for r in overlapped[1:]]  # the start evaluation's row has no losses
        want = [r[key] for r in sequential[1:]]
        assert got == pytest.approx(want, rel=1e-4, abs=1e-5), key
    w_seq, w_ovl = (checkpoint_weights(last_checkpoint(runs[o])) for o in (False, True))
    for name in w_seq:
        torch.testing.assert_close(w_ovl[name], w_seq[name], atol=1e-4, rtol=1e-4)


def test_overlapped_training_is_refused_where_it_cannot_run(tmp_path, base_dir):
    for overrides, named in (
        ({"num_workers": 1}, r"overlap=true needs num_workers >= 2 and num_envs >= 2.*num_workers=1"),
        ({"num_workers": 2, "num_envs": 1}, r"overlap=true needs num_workers >= 2.*num_envs=1"),
        (
            {"num_workers": 2, "algorithm": "td3", "policy": {"residual_squash": "tanh"}},
            r"overlap=true steps PPO's rollouts only; --algorithm=td3",
        ),
    ):
        cfg = train_config(tmp_path, base_dir, overlap=True, **overrides)
        with pytest.raises(ValueError, match=named):
            cfg.validate()
