"""`early_failure`: an episode that can no longer succeed ends as a failure, and nothing else trips it.

The rule (`Task.failure_reason`) is built to be conservative: these tests check that it trips on the
states it names (a needed part out of reach, a tabletop upside down), not on a part still within reach,
and that the scripted experts never trip it on their seeds.
"""

import mujoco
import numpy as np
import pytest

from lerobot_korr.envs.configs import FurnitureEnvConfig
from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import WORKSPACE_HIGH, WORKSPACE_LOW, FurnitureEnv
from lerobot_korr.rl.config import replace_env

FAR = (WORKSPACE_HIGH[0] + 0.3, WORKSPACE_LOW[1] - 0.3)  # well past the margin in x and in y


def _move(env: FurnitureEnv, body: str, xy, quat=(1.0, 0.0, 0.0, 0.0), z: float = 0.05) -> None:
    env.furniture_task.set_free_pose(body, [xy[0], xy[1], z], quat)
    mujoco.mj_forward(env.world.model, env.world.data)


def _hold(env: FurnitureEnv) -> np.ndarray:
    pos, _ = env.world.tcp_pose()
    return np.concatenate([pos, [1, 0, 0, 0, -1, 0], [-1.0]]).astype(np.float32)


def test_every_leg_out_of_reach_ends_the_episode_as_a_failure():
    env = FurnitureEnv(early_failure=True)
    env.reset(seed=0)
    for i in range(3):
        _move(env, f"leg{i}", (FAR[0], FAR[1] - 0.15 * i))
    # One leg left within reach: the episode can still succeed.
    assert env.furniture_task.failure_reason(WORKSPACE_LOW, WORKSPACE_HIGH) is None
    _, reward, terminated, truncated, info = env.step(_hold(env))
    assert not terminated and "early_failure" not in info
    _move(env, "leg3", (FAR[0], FAR[1] - 0.45))
    _, reward, terminated, truncated, info = env.step(_hold(env))
    assert terminated and not truncated and reward == 0.0 and not info["is_success"]
    assert info["early_failure"] == "out_of_reach:leg0,leg1,leg2,leg3"


def test_a_part_just_past_the_workspace_is_still_within_reach():
    env = FurnitureEnv(early_failure=True)
    env.reset(seed=0)
    margin = env.furniture_task.REACH_MARGIN
    _move(env, "tabletop", (WORKSPACE_HIGH[0] + 0.8 * margin, 0.0), z=0.01)
    assert env.furniture_task.failure_reason(WORKSPACE_LOW, WORKSPACE_HIGH) is None
    _move(env, "tabletop", (WORKSPACE_HIGH[0] + 1.2 * margin, 0.0), z=0.01)
    assert env.furniture_task.failure_reason(WORKSPACE_LOW, WORKSPACE_HIGH) == "out_of_reach:tabletop"


@pytest.mark.parametrize("task", ["one_leg", "round_table"])
def test_a_tabletop_upside_down_ends_the_episode_and_one_on_its_side_does_not(task):
    env = FurnitureEnv(task=task, early_failure=True)
    env.reset(seed=0)
    tilted = (np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0, 0.0)  # 60 degrees about x: on its edge, not over
    _move(env, "tabletop", (0.5, 0.1), quat=tilted, z=0.1)
    assert env.furniture_task.failure_reason(WORKSPACE_LOW, WORKSPACE_HIGH) is None
    _move(env, "tabletop", (0.5, 0.1), quat=(0.0, 1.0, 0.0, 0.0), z=0.1)  # 180 degrees about x
    _, _, terminated, truncated, info = env.step(_hold(env))
    assert terminated and not truncated and info["early_failure"] == "upside_down:tabletop"


def test_off_by_default_the_same_state_runs_on():
    env = FurnitureEnv()
    env.reset(seed=0)
    for i in range(4):
        _move(env, f"leg{i}", (FAR[0], FAR[1] - 0.15 * i))
    _, _, terminated, truncated, info = env.step(_hold(env))
    assert not terminated and not truncated and "early_failure" not in info


def test_the_lerobot_config_passes_it_and_evaluation_copies_turn_it_off():
    cfg = FurnitureEnvConfig(early_failure=True)
    assert cfg.gym_kwargs["early_failure"] is True
    assert replace_env(cfg, early_failure=False).gym_kwargs["early_failure"] is False
    assert FurnitureEnvConfig().gym_kwargs["early_failure"] is False


def _expert_trips(task: str, randomness: str, seed: int) -> tuple[str | None, bool]:
    env = FurnitureEnv(task=task, randomness=randomness, early_failure=True)
    env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    for _ in range(env.episode_length):
        _, _, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            return info.get("early_failure"), bool(info["is_success"])
    raise AssertionError("the env did not end the episode at its cap")


def test_the_one_leg_expert_never_trips_it():
    reason, success = _expert_trips("one_leg", "low", 0)
    assert reason is None and success


@pytest.mark.slow
@pytest.mark.parametrize(
    "task,randomness,seeds",
    [("one_leg", "low", range(1, 6)), ("one_leg", "med", range(5)), ("one_leg", "high", range(5)),
     ("round_table", "low", range(3)), ("lamp", "low", range(3))],
)  # fmt: skip
def test_the_experts_never_trip_it_on_their_seeds(task, randomness, seeds):
    # The experts fail some med/high seeds; a failure must run to the cap, never be cut short.
    for seed in seeds:
        reason, _ = _expert_trips(task, randomness, seed)
        assert reason is None, f"{task}/{randomness} seed {seed}: {reason}"
