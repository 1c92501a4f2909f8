"""LeRobot's `--env.type=furniture`: an EnvConfig for the furniture world."""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGE, OBS_STATE

from lerobot_korr.envs.furniture_env import ACTION_DIM, AGENT_POS_DIM, OBS_TYPES, check_reward_shaping
from lerobot_korr.envs.randomness import LEVELS
from lerobot_korr.envs.tasks import TASKS
from lerobot_korr.envs.world import check_render_quality

GYM_ID = "lerobot_korr/Furniture-v0"


@EnvConfig.register_subclass("furniture")
@dataclass
class FurnitureEnvConfig(EnvConfig):
    """`--env.type=furniture --env.task=one_leg --env.randomness=low --env.disturbance=false`."""

    task: str | None = "one_leg"
    fps: int = 10
    # Initial randomness: low, med or high (part placement, fixture offset, arm joint noise).
    randomness: str = "low"
    # Random forces and torques on the parts after each action, scaled by the randomness level.
    disturbance: bool = False
    # Episode cap in control steps; None takes the task's (700 for one_leg).
    episode_length: int | None = None
    # End an episode as a failure once it can no longer succeed (a needed part out of reach, a tabletop
    # upside down): training rollouts only; evaluations keep the full cap (docs/world.md#early-failure).
    early_failure: bool = False
    # Add w * (progress' - progress) to every step's reward, the task's threaded-assembly progress in [0, 1]
    # (a free part's end nearing a socket, then engaged and turned; `Task.progress`): a dense signal for
    # refinement, summing to w * (last - first progress) over an episode. 0 keeps the sparse reward;
    # success (`is_success`) and evaluations do not depend on it (docs/world.md#reward-shaping).
    reward_shaping: float = 0.0
    # "state" (agent_pos + environment_state) or "pixels_state" (adds a camera image).
    obs_type: str = "state"
    render_mode: str = "rgb_array"
    # Camera image quality, for `pixels` and for the videos `lerobot-eval` records: "fast" (no shadows or
    # anti-aliasing; 12x cheaper a frame when OpenGL runs on the CPU) or "pretty".
    render_quality: str = "fast"
    observation_width: int = 128
    observation_height: int = 128
    # Processes that step the envs of `create_envs(use_async_envs=True)`, the calling process included
    # (it steps a share while the others step theirs); several envs share each. 0 or 1: all in the caller.
    num_workers: int = 2
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            "pixels": OBS_IMAGE,
        }
    )

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"Unknown furniture task {self.task!r}; valid tasks: {', '.join(TASKS)}")
        if self.randomness not in LEVELS:
            raise ValueError(
                f"Unknown randomness level {self.randomness!r}; valid levels: {', '.join(LEVELS)}"
            )
        if self.obs_type not in OBS_TYPES:
            raise ValueError(f"Unknown obs_type {self.obs_type!r}; valid: {', '.join(OBS_TYPES)}")
        check_render_quality(self.render_quality)
        check_reward_shaping(self.reward_shaping)
        n_state = 7 * len(TASKS[self.task].state_bodies)
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(AGENT_POS_DIM,))
        self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(n_state,))
        if self.obs_type == "pixels_state":
            self.features["pixels"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
            )

    @property
    def package_name(self) -> str:
        return "lerobot_korr.envs"

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "randomness": self.randomness,
            "disturbance": self.disturbance,
            "episode_length": self.episode_length,
            "obs_type": self.obs_type,
            "render_mode": self.render_mode,
            "observation_width": self.observation_width,
            "observation_height": self.observation_height,
            "render_quality": self.render_quality,
            "early_failure": self.early_failure,
            "reward_shaping": self.reward_shaping,
        }

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """Sync: gymnasium's SyncVectorEnv; async: several envs per worker process (see `vector.py`)."""
        if not use_async_envs or n_envs == 1:
            return super().create_envs(n_envs, use_async_envs=False)
        from lerobot_korr.envs.vector import make_vector_env

        return {self.type: {0: make_vector_env(self, n_envs, num_workers=self.num_workers)}}
