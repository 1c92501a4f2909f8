"""`reward_shaping`: each step's reward adds the increase of the task's threaded-assembly progress.

The progress (`Task.progress`, `ScrewThreads.progress`) is checked on the scripted experts' episodes: it
starts near 0 with every part away from its site, passes 0.5 (of the parts it averages) when a part
engages and ends near 1 screwed down; the shaped rewards of an episode sum to the weight times its
progress made, plus its successes, and the same episode runs step for step as with the sparse reward.
"""

import math

import numpy as np
import pytest

from lerobot_korr.envs.configs import FurnitureEnvConfig
from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import FurnitureEnv
from lerobot_korr.envs.tasks import TASKS


def _expert_episode(task: str, shaping: float, seed: int = 0) -> dict[str, list]:
    env = FurnitureEnv(task=task, randomness="low", reward_shaping=shaping)
    _, info = env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    out = {"reward": [], "success": [], "progress": [info.get("progress")], "engaged": [], "agent": []}
    for _ in range(env.episode_length):
        obs, reward, terminated, truncated, info = env.step(expert.act())
        out["reward"].append(reward)
        out["success"].append(bool(info["is_success"]))
        out["progress"].append(info.get("progress"))
        out["engaged"].append(bool(np.any(env.furniture_task.threads.engaged >= 0)))
        out["agent"].append(obs["agent_pos"])
        if terminated or truncated:
            break
    env.close()
    return out


@pytest.mark.parametrize("task", ["one_leg", "round_table"])
def test_the_experts_progress_rises_through_engagement_to_near_one(task):
    weight = 2.0
    shaped = _expert_episode(task, weight)
    progress = np.array(shaped["progress"])
    assert shaped["success"][-1], "the expert succeeds on this seed"
    assert 0.0 <= progress.min() and progress.max() <= 1.0
    assert progress[0] < 0.05, "every part starts away from its site"
    # The first part to engage scores 0.5 of the `threaded_assemblies` parts the mean is over.
    engaged_score = 0.5 / TASKS[task].threaded_assemblies
    first_engaged = shaped["engaged"].index(True) + 1  # progress[k] is after step k
    assert progress[first_engaged] >= engaged_score > progress[first_engaged - 1]
    assert progress[-1] > 0.95
    # The rewards telescope: the weight times the progress made, plus the sparse successes.
    sparse = _expert_episode(task, 0.0)
    assert math.isclose(
        sum(shaped["reward"]), weight * (progress[-1] - progress[0]) + sum(sparse["reward"]), rel_tol=1e-9
    )
    assert sum(sparse["reward"]) >= 1 and sparse["progress"] == [None] * len(sparse["progress"])
    # Shaping changes the reward only: the same episode, step for step.
    assert sparse["success"] == shaped["success"]
    np.testing.assert_array_equal(np.array(sparse["agent"]), np.array(shaped["agent"]))


def test_the_weight_is_checked_and_the_lerobot_config_passes_it():
    assert FurnitureEnvConfig(reward_shaping=1.5).gym_kwargs["reward_shaping"] == 1.5
    assert FurnitureEnvConfig().gym_kwargs["reward_shaping"] == 0.0
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="reward_shaping must be a finite weight >= 0"):
            FurnitureEnvConfig(reward_shaping=bad)
        with pytest.raises(ValueError, match="reward_shaping must be a finite weight >= 0"):
            FurnitureEnv(reward_shaping=bad)
