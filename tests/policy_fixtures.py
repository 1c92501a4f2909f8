"""Helpers shared by the `korr` policy tests and benchmark: tiny diffusion bases and synthetic datasets.

Everything is built locally (no Hub access); shapes follow the furniture env: observation.state (16),
observation.environment_state (42), action (10).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

STATE_DIM = 16
ENV_STATE_DIM = 42
ACTION_DIM = 10
FPS = 10


def feature_stats(dim: int, seed: int, low: float = -1.0, high: float = 1.0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lo = rng.uniform(low, 0.5 * (low + high), size=dim).astype(np.float32)
    hi = lo + rng.uniform(0.5, 2.0, size=dim).astype(np.float32)
    mean = 0.5 * (lo + hi)
    std = (hi - lo) / 4.0
    return {"min": lo, "max": hi, "mean": mean, "std": std, "count": np.array([1000])}


def make_stats(
    state_dim: int = STATE_DIM, env_dim: int = ENV_STATE_DIM, action_dim: int = ACTION_DIM
) -> dict:
    return {
        "observation.state": feature_stats(state_dim, 0),
        "observation.environment_state": feature_stats(env_dim, 1),
        "action": feature_stats(action_dim, 2),
    }


def save_checkpoint(policy, stats: dict, out_dir: Path) -> Path:
    """Write a LeRobot checkpoint as lerobot-train does: weights, config and the saved processors."""
    from lerobot.policies.factory import make_pre_post_processors

    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=stats)
    out_dir = Path(out_dir)
    policy.save_pretrained(out_dir)
    preprocessor.save_pretrained(out_dir)
    postprocessor.save_pretrained(out_dir)
    return out_dir


def make_diffusion_base(
    out_dir: Path,
    *,
    state_dim: int = STATE_DIM,
    env_dim: int = ENV_STATE_DIM,
    action_dim: int = ACTION_DIM,
    horizon: int = 16,
    n_action_steps: int = 8,
    n_obs_steps: int = 1,
    down_dims: tuple[int, ...] = (32, 64),
    num_inference_steps: int = 4,
    seed: int = 0,
    stats: dict | None = None,
) -> Path:
    """Write a randomly initialized LeRobot diffusion checkpoint (weights, config, processors)."""
    from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    torch.manual_seed(seed)
    cfg = DiffusionConfig(
        device="cpu",
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env_dim,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        normalization_mapping={
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        },
        horizon=horizon,
        n_action_steps=n_action_steps,
        n_obs_steps=n_obs_steps,
        drop_n_last_frames=max(horizon - n_action_steps - n_obs_steps + 1, 0),
        down_dims=down_dims,
        diffusion_step_embed_dim=32,
        kernel_size=3,
        n_groups=4,
        num_inference_steps=num_inference_steps,
        push_to_hub=False,
    )
    policy = DiffusionPolicy(cfg)
    stats = stats if stats is not None else make_stats(state_dim, env_dim, action_dim)
    return save_checkpoint(policy, stats, out_dir)


def make_act_base(out_dir: Path) -> Path:
    """A non-diffusion chunking base (ACT), to check that `korr` is not tied to diffusion."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    torch.manual_seed(0)
    cfg = ACTConfig(
        device="cpu",
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV_STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        chunk_size=8,
        n_action_steps=8,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        push_to_hub=False,
    )
    policy = ACTPolicy(cfg)
    return save_checkpoint(policy, make_stats(), out_dir)


def make_non_chunking_base(out_dir: Path) -> Path:
    """A valid LeRobot checkpoint of a policy type without action chunks (TD-MPC): `korr` must refuse it."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.tdmpc.configuration_tdmpc import TDMPCConfig
    from lerobot.policies.tdmpc.modeling_tdmpc import TDMPCPolicy

    cfg = TDMPCConfig(
        device="cpu",
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        push_to_hub=False,
    )
    policy = TDMPCPolicy(cfg)
    return save_checkpoint(policy, make_stats(), out_dir)


def random_observation(batch: int, seed: int = 0, scale: float = 1.0) -> dict[str, torch.Tensor]:
    """A raw batched observation as LeRobot's `preprocess_observation` produces it for the furniture env."""
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.randn(batch, STATE_DIM, generator=g) * scale,
        "observation.environment_state": torch.randn(batch, ENV_STATE_DIM, generator=g) * scale,
    }


def make_synthetic_dataset(
    root: Path, repo_id: str = "local/korr_synthetic", episodes: int = 3, length: int = 24
):
    """A small LeRobot v3 dataset with the furniture env's features and smooth, learnable transitions."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (ENV_STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    dataset = LeRobotDataset.create(repo_id=repo_id, fps=FPS, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    mix = rng.normal(size=(ACTION_DIM, STATE_DIM)).astype(np.float32) * 0.05
    for _ in range(episodes):
        state = rng.normal(size=STATE_DIM).astype(np.float32)
        env_state = rng.normal(size=ENV_STATE_DIM).astype(np.float32)
        for t in range(length):
            action = np.tanh(state[:ACTION_DIM] + 0.1 * np.sin(t)).astype(np.float32)
            dataset.add_frame(
                {
                    "observation.state": state,
                    "observation.environment_state": env_state,
                    "action": action,
                    "task": "one_leg",
                }
            )
            state = (0.95 * state + action @ mix).astype(np.float32)
            env_state = (env_state + 0.01 * np.tanh(env_state)).astype(np.float32)
        dataset.save_episode()
    dataset.finalize()
    return dataset


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def chunks_from_threads(base, inputs: dict, threads: int = 2, calls: int = 3) -> list[list[torch.Tensor]]:
    """`calls` chunks from each of `threads` threads predicting at once, each on a sampler of its own
    (`FrozenBase.thread_sampler`) over the base's shared weights."""
    import threading

    samplers = [base.thread_sampler() for _ in range(threads)]
    outputs: list = [None] * threads

    def run(i: int) -> None:
        with torch.no_grad():
            outputs[i] = [base.predict_chunk(inputs, sampler=samplers[i]) for _ in range(calls)]

    workers = [threading.Thread(target=run, args=(i,)) for i in range(threads)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    return outputs
