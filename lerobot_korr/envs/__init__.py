"""The MuJoCo furniture-assembly world as gymnasium envs, registered for gymnasium and LeRobot.

- gymnasium: `gym.make("lerobot_korr/Furniture-v0", task="one_leg", randomness="low", disturbance=False)`
- LeRobot: `--env.type=furniture --env.task=one_leg --env.randomness=low --env.disturbance=false`
"""

from __future__ import annotations

import gymnasium as gym

from lerobot_korr.envs.configs import GYM_ID, FurnitureEnvConfig
from lerobot_korr.envs.furniture_env import FurnitureEnv
from lerobot_korr.envs.vector import BatchedVectorEnv, make_vector_env

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="lerobot_korr.envs.furniture_env:FurnitureEnv")

__all__ = ["GYM_ID", "BatchedVectorEnv", "FurnitureEnv", "FurnitureEnvConfig", "make_vector_env"]
