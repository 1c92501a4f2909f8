"""Stand-ins for the trainer tests: a fast point-mass vector env with the furniture env's interface and
feature shapes, and helpers to build a small `korr` policy around a tiny diffusion base.

`PointVecEnv` follows the contract of `lerobot_korr.envs.make_vector_env`: dict observations
(`agent_pos` (16,), `environment_state` (42,)), a (10,) action whose first three entries are an absolute
end-effector target, SAME_STEP autoreset with `info["final_obs"]`, `info["is_success"]`, a sparse reward
of 1 on success (which terminates) and truncation at `episode_length`.
"""

from __future__ import annotations

import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

STATE_DIM, ENV_DIM, ACTION_DIM = 16, 42, 10


@EnvConfig.register_subclass("rl_test_point")
@dataclass
class PointEnvConfig(EnvConfig):
    """Config of the stand-in env, registered like the furniture env so draccus can parse it."""

    task: str | None = "point"
    fps: int = 10
    episode_length: int = 20
    randomness: str = "low"
    disturbance: bool = False
    success_tolerance: float = 0.05
    # Inject a NaN into env 0's observation after this many steps since construction (tests of the guard).
    nan_after_steps: int | None = None
    # Override the observation width (tests of the feature check).
    state_dim: int = STATE_DIM
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            "action": "action",
            "agent_pos": "observation.state",
            "environment_state": "observation.environment_state",
        }
    )

    def __post_init__(self) -> None:
        self.features = {
            "action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(self.state_dim,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV_DIM,)),
        }

    @property
    def gym_kwargs(self) -> dict:
        return {}


class PointVecEnv:
    """N point masses chasing a goal; the action's first 3 entries are the position to move towards."""

    def __init__(self, cfg: PointEnvConfig, num_envs: int) -> None:
        self.cfg, self.num_envs = cfg, num_envs
        self.single_action_space = gym.spaces.Box(-2.0, 2.0, (ACTION_DIM,), np.float32)
        self.single_observation_space = gym.spaces.Dict(
            {
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (cfg.state_dim,), np.float32),
                "environment_state": gym.spaces.Box(-np.inf, np.inf, (ENV_DIM,), np.float32),
            }
        )
        self._rngs = [np.random.default_rng(i) for i in range(num_envs)]
        self._pos = np.zeros((num_envs, 3))
        self._goal = np.zeros((num_envs, 3))
        self._t = np.zeros(num_envs, dtype=np.int64)
        self._total_steps = 0
        self.closed = False

    def _reset_one(self, i: int) -> None:
        spread = {"low": 0.1, "med": 0.2, "high": 0.3}[self.cfg.randomness]
        self._pos[i] = self._rngs[i].uniform(-spread, spread, 3)
        self._goal[i] = np.array([0.3, 0.0, 0.2]) + self._rngs[i].uniform(-spread, spread, 3)
        self._t[i] = 0

    def _obs(self) -> dict[str, np.ndarray]:
        agent = np.zeros((self.num_envs, self.cfg.state_dim), np.float32)
        agent[:, :3] = self._pos
        env = np.zeros((self.num_envs, ENV_DIM), np.float32)
        env[:, :3] = self._goal
        env[:, 3:6] = self._goal - self._pos
        return {"agent_pos": agent, "environment_state": env}

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict[str, np.ndarray], dict]:
        if seed is not None:
            self._rngs = [np.random.default_rng(seed + i) for i in range(self.num_envs)]
        for i in range(self.num_envs):
            self._reset_one(i)
        return self._obs(), {}

    def step(self, actions: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions, dtype=np.float64)
        assert actions.shape == (self.num_envs, ACTION_DIM), actions.shape
        self._pos += 0.5 * (np.clip(actions[:, :3], -2, 2) - self._pos)
        if self.cfg.disturbance:
            self._pos += np.stack([rng.normal(0, 0.01, 3) for rng in self._rngs])
        self._t += 1
        self._total_steps += 1
        distance = np.linalg.norm(self._pos - self._goal, axis=1)
        success = distance < self.cfg.success_tolerance
        terminated = success.copy()
        truncated = (self._t >= self.cfg.episode_length) & ~terminated
        reward = success.astype(np.float64)
        obs = self._obs()
        if self.cfg.nan_after_steps is not None and self._total_steps >= self.cfg.nan_after_steps:
            obs["environment_state"][0, 0] = np.nan
        done = terminated | truncated
        info: dict[str, Any] = {"is_success": success}
        if done.any():
            info["final_obs"] = {k: v.copy() for k, v in obs.items()}
            for i in np.nonzero(done)[0]:
                self._reset_one(i)
            fresh = self._obs()
            for k in obs:
                obs[k][done] = fresh[k][done]
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self.closed = True


def make_point_env(env_cfg: PointEnvConfig, num_envs: int, num_workers: int) -> PointVecEnv:
    return PointVecEnv(env_cfg, num_envs)


class CtrlCAt:
    """An env factory whose training env delivers a real SIGINT to this process at its n-th step."""

    def __init__(self, at_step: int) -> None:
        self.at_step, self.calls = at_step, 0

    def __call__(self, env_cfg: PointEnvConfig, num_envs: int, num_workers: int) -> PointVecEnv:
        env = PointVecEnv(env_cfg, num_envs)
        original = env.step

        def step(actions):
            self.calls += 1
            if self.calls == self.at_step:
                signal.raise_signal(signal.SIGINT)
            return original(actions)

        env.step = step
        return env


def checkpoint_weights(ckpt: Path) -> dict[str, Any]:
    """The policy tensors of a trainer checkpoint (`checkpoints/<n>` or `last`)."""
    from safetensors.torch import load_file

    return load_file(ckpt / "pretrained_model" / "model.safetensors")


def make_tiny_base(directory: Path, seed: int = 0, **kwargs: Any) -> Path:
    """A randomly initialized tiny LeRobot diffusion checkpoint with the furniture feature shapes."""
    from policy_fixtures import make_diffusion_base

    return make_diffusion_base(directory, seed=seed, **kwargs)


def train_config(tmp_path: Path, base_dir: Path, **overrides: Any) -> Any:
    """A small `KORRTrainConfig` on the point env: 4 envs x 8 steps per iteration, 3 iterations."""
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.rl.config import KORRTrainConfig, PPOConfig, RLEvalConfig

    policy_kw = overrides.pop("policy", {})
    ppo_kw = overrides.pop("ppo", {})
    eval_kw = overrides.pop("eval", {})
    env_kw = overrides.pop("env", {})
    small = dict(
        obs_lift_dim=16,
        lift_hidden_dims=(32,),
        actor_hidden_size=32,
        critic_hidden_size=32,
        mlp_dynamics_hidden_dim=32,
    )
    policy = KORRConfig(device="cpu", base_policy_path=str(base_dir), **{**small, **policy_kw})
    ppo = PPOConfig(update_epochs=2, num_minibatches=2, warmup_iterations_actor=1, warmup_iterations_critic=1)
    for k, v in ppo_kw.items():
        setattr(ppo, k, v)
    ppo.__post_init__()
    cfg = KORRTrainConfig(
        env=PointEnvConfig(**env_kw),
        policy=policy,
        ppo=ppo,
        eval=RLEvalConfig(**{"freq": 2, "n_episodes": 4, "at_start": True, **eval_kw}),
        output_dir=tmp_path / "run",
        num_envs=4,
        num_workers=1,
        steps_per_iteration=8,
        num_iterations=3,
        save_freq=1,
        seed=7,
    )
    for k, v in overrides.items():
        setattr(cfg, k, v)
    return cfg


def train_act_base(
    dataset_root: Path,
    repo_id: str,
    out_dir: Path,
    steps: int = 3000,
    seed: int = 0,
    batch_size: int = 64,
    lr: float = 1e-3,
    chunk_size: int = 8,
    n_action_steps: int = 2,
    min_std: float = 0.01,
) -> Path:
    """Fit a small ACT (no VAE: a deterministic chunk regressor) to a LeRobot dataset, on CPU in a minute.

    The frames are loaded into memory once and chunks are cut there (padded past an episode's end with its
    last action), which is ~20x faster than `LeRobotDataset.__getitem__` with delta timestamps. The
    environment state is mean/std-normalized: ACT's default leaves ENV features unnormalized, and the
    policy then barely conditions on them.
    """
    import torch
    from lerobot.configs import NormalizationMode
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(seed)
    dataset = LeRobotDataset(repo_id, root=dataset_root)
    frames = dataset.hf_dataset.with_format("torch")
    cols = {
        k: torch.stack(list(frames[k])).float()
        for k in ("observation.state", "observation.environment_state", "action")
    }
    episode = torch.as_tensor(list(frames["episode_index"]))
    cfg = ACTConfig(
        device="cpu",
        input_features={
            "observation.state": PolicyFeature(
                type=FeatureType.STATE, shape=(cols["observation.state"].shape[1],)
            ),
            "observation.environment_state": PolicyFeature(
                type=FeatureType.ENV, shape=(cols["observation.environment_state"].shape[1],)
            ),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(cols["action"].shape[1],))},
        chunk_size=chunk_size,
        n_action_steps=n_action_steps,
        dim_model=64,
        n_heads=4,
        dim_feedforward=128,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        dropout=0.0,
        push_to_hub=False,
        normalization_mapping={
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        },
    )
    n = len(episode)
    index = torch.arange(n)[:, None] + torch.arange(chunk_size)[None]
    last = torch.zeros(n, dtype=torch.long)
    for e in episode.unique():
        rows = (episode == e).nonzero().flatten()
        last[rows] = rows.max()
    chunks = cols["action"][torch.minimum(index, last[:, None])]
    # Some environment-state entries are constant up to physics jitter (std ~1e-5): mean/std normalization
    # would turn that jitter into values in the hundreds, in the base's and hence the residual's inputs.
    stats = {k: dict(v) for k, v in dataset.meta.stats.items()}
    for key in ("observation.state", "observation.environment_state"):
        stats[key]["std"] = np.maximum(np.asarray(stats[key]["std"]), min_std)
    preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=stats)
    policy = ACTPolicy(cfg)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=1e-6)
    generator = torch.Generator().manual_seed(seed)
    policy.train()
    for _ in range(steps):
        rows = torch.randint(0, n, (batch_size,), generator=generator)
        batch = preprocessor(
            {
                "observation.state": cols["observation.state"][rows],
                "observation.environment_state": cols["observation.environment_state"][rows],
                "action": chunks[rows],
                "action_is_pad": torch.zeros(batch_size, chunk_size, dtype=torch.bool),
            }
        )
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    out_dir = Path(out_dir)
    policy.save_pretrained(out_dir)
    preprocessor.save_pretrained(out_dir)
    postprocessor.save_pretrained(out_dir)
    return out_dir


def shift_base_actions(base_dir: Path, out_dir: Path, offset: list[float]) -> Path:
    """A broken copy of a base checkpoint: every raw action it outputs is moved by `offset`, by shifting the
    action statistics its saved post-processor unnormalizes with (mean, min, max and quantiles)."""
    import shutil

    import torch
    from safetensors.torch import load_file, save_file

    out_dir = Path(out_dir)
    shutil.copytree(base_dir, out_dir)
    files = list(out_dir.glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors"))
    assert len(files) == 1, files
    stats = load_file(files[0])
    shift = torch.zeros_like(stats["action.mean"])
    shift[: len(offset)] = torch.tensor(offset)
    for key in stats:
        stat = key.rsplit(".", 1)[-1]
        if key.startswith("action.") and (stat in ("mean", "min", "max") or stat.startswith("q")):
            stats[key] = stats[key] + shift
    save_file(stats, files[0])
    return out_dir


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for a test's process group)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_checkpoint(run_dir: Path, procs: list, name: str = "000001", timeout: float = 240) -> None:
    """Wait until training run `run_dir` has written checkpoint `name`, failing if a process exits first."""
    import time

    deadline = time.time() + timeout
    while not (Path(run_dir) / "checkpoints" / name).exists():
        assert all(p.poll() is None for p in procs), f"a process exited before checkpoint {name}"
        assert time.time() < deadline, f"no checkpoint {name} after {timeout} s"
        time.sleep(0.02)


def tiny_policy_args(base_dir: Path) -> list[str]:
    """`lerobot-korr-train` arguments for a small `korr` policy on CPU around the base in `base_dir`."""
    return [
        "--policy.type=korr",
        f"--policy.base_policy_path={base_dir}",
        "--policy.device=cpu",
        "--policy.obs_lift_dim=16",
        "--policy.lift_hidden_dims=[32]",
        "--policy.actor_hidden_size=32",
        "--policy.critic_hidden_size=32",
    ]


# Per-iteration metrics that measure the machine (time, memory), not the run: they differ between two
# otherwise identical runs.
MEASURED_KEYS = {
    "time_s",
    "rollout_s",
    "update_s",
    "rollout_sps",
    "sps",
    "eval/time_s",
    "memory/trainer_rss_mb",
    "memory/workers_rss_mb",
}


def metric_rows(run_dir: Path) -> list[dict[str, Any]]:
    """The run's metrics.jsonl rows without the machine-measured keys."""
    import json

    lines = (Path(run_dir) / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k not in MEASURED_KEYS} for line in lines if line]


def write_point_demos(root: Path, episodes: int = 3, failed: int = 1, seed: int = 0) -> Path:
    """Demonstrations in the point env as `lerobot-korr-collect` writes them: an expert that aims at the
    goal (successful, terminated episodes) and `failed` ones that aim beside it (truncated at the cap)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (ENV_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    dataset = LeRobotDataset.create(
        repo_id="local/point_demos", fps=10, features=features, root=root, use_videos=False
    )
    env = PointVecEnv(PointEnvConfig(episode_length=8), 1)
    for episode in range(episodes + failed):
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            action = np.zeros((1, ACTION_DIM), np.float32)
            action[0, :3] = obs["environment_state"][0, :3] + (0.3 if episode >= episodes else 0.0)
            next_obs, reward, terminated, truncated, info = env.step(action)
            done = bool(terminated[0] or truncated[0])
            dataset.add_frame(
                {
                    "observation.state": obs["agent_pos"][0],
                    "observation.environment_state": obs["environment_state"][0],
                    "action": action[0],
                    "next.reward": np.array([reward[0]], np.float32),
                    "next.done": np.array([done]),
                    "next.success": np.array([bool(info["is_success"][0])]),
                    "task": "point",
                }
            )
            obs = next_obs
        dataset.save_episode()
    dataset.finalize()
    return root


def td3_config(tmp_path: Path, base_dir: Path, td3: dict | None = None, **overrides: Any) -> Any:
    """`train_config`'s small point-env run with the TD3 learner, sized to update from the first steps."""
    from lerobot_korr.rl.config import TD3Config

    policy = {"residual_squash": "tanh", **overrides.pop("policy", {})}
    overrides.setdefault("algorithm", "td3")
    # Small matmuls: a second thread only adds synchronization (12x slower updates on a loaded VM).
    overrides.setdefault("torch_num_threads", 1)
    cfg = train_config(tmp_path, base_dir, policy=policy, **overrides)
    small = dict(
        learning_starts=8,
        critic_warmup_updates=4,
        utd_ratio=0.5,
        batch_size=32,
        critic_hidden_size=32,
        num_critics=4,
        replay_capacity=400,
        lr_actor=1e-3,
        actor_update_interval=2,
    )
    cfg.td3 = TD3Config(**{**small, **(td3 or {})})
    return cfg
