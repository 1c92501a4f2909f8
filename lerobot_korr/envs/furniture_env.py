"""The gymnasium env: a task's world driven at 10 Hz through differential IK.

Action (10, float32): absolute gripper-centre position in the robot base frame (3, m), its rotation in
the 6D representation (6, the rotation matrix's first two columns; normalized by Gram-Schmidt), and
the gripper command (1): -1 fully open (80 mm) to +1 closed, force-limited at 70 N.
Positions are clipped to `WORKSPACE_LOW`/`WORKSPACE_HIGH`, the gripper command to [-1, 1].

Observation (dict):
- `agent_pos` (16): gripper-centre position 3, 6D rotation 6, linear velocity 3, angular velocity 3
  (world frame), gripper width 1.
- `environment_state` (7 per body): position 3 + quaternion 4 (w first) of the task's `state_bodies`;
  one_leg: tabletop, leg0, leg1, leg2, leg3, fixture (42); round_table: tabletop, leg, base, fixture (28).
- `pixels` (H, W, 3 uint8), only with `obs_type="pixels_state"`.

`render_quality` applies to `pixels` and `render()` alike: "fast" (default: no shadows or anti-aliasing,
12x cheaper when OpenGL runs on the CPU) or "pretty" (shadows, 4x multisampling).

`info["is_success"]` is set on every step; reward is sparse, the task's (1.0 on the step each assembly is
first completed); success terminates.

`early_failure=True` (off by default; for training, never for evaluation) also terminates, as a failure,
an episode that can no longer succeed (`Task.failure_reason`: a part needed for success flung out of
reach, a tabletop upside down), with `info["early_failure"]` naming why.

`reward_shaping=w` (0 by default) adds w * (progress' - progress) to each step's reward, with
`Task.progress` (in [0, 1], also `info["progress"]`): a potential whose increase is rewarded, so an
episode's shaped rewards sum to w * (last - first progress) plus its successes.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from lerobot_korr.envs import franka
from lerobot_korr.envs.controller import DifferentialIK
from lerobot_korr.envs.randomness import get_level, random_force_torque
from lerobot_korr.envs.rotations import matrix_from_rot6d, rot6d_from_matrix
from lerobot_korr.envs.tasks import make_task
from lerobot_korr.envs.world import TIMESTEP, World, check_render_quality

CONTROL_HZ = 10
N_SUBSTEPS = round(1.0 / (CONTROL_HZ * TIMESTEP))
WORKSPACE_LOW = np.array([0.20, -0.45, 0.005])
WORKSPACE_HIGH = np.array([0.85, 0.40, 0.60])
ACTION_DIM = 10
# The action's layout: target position 3, 6D rotation 6, gripper 1.
ACTION_PARTS = {"pos": slice(0, 3), "rot": slice(3, 9), "grip": slice(9, 10)}
AGENT_POS_DIM = 16
OBS_TYPES = ("state", "pixels_state")


def check_reward_shaping(weight: float) -> float:
    if not (math.isfinite(weight) and weight >= 0):
        raise ValueError(f"reward_shaping must be a finite weight >= 0 (0: the sparse reward), got {weight}")
    return float(weight)


class FurnitureEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str = "one_leg",
        randomness: str = "low",
        disturbance: bool = False,
        obs_type: str = "state",
        render_mode: str | None = "rgb_array",
        observation_width: int = 128,
        observation_height: int = 128,
        episode_length: int | None = None,
        camera: str = "front",
        render_quality: str = "fast",
        early_failure: bool = False,
        reward_shaping: float = 0.0,
    ):
        check_render_quality(render_quality)
        self.reward_shaping = check_reward_shaping(reward_shaping)
        if obs_type not in OBS_TYPES:
            raise ValueError(f"Unknown obs_type {obs_type!r}; valid: {', '.join(OBS_TYPES)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Unknown render_mode {render_mode!r}; valid: rgb_array, None")
        self.furniture_task = make_task(task)
        self.level = get_level(randomness)
        self.disturbance = bool(disturbance)
        self.early_failure = bool(early_failure)
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.width, self.height = observation_width, observation_height
        self.camera = camera
        self.episode_length = episode_length or self.furniture_task.episode_length
        if self.episode_length <= 0:
            raise ValueError(f"episode_length must be positive, got {self.episode_length}")
        # The env truncates itself; LeRobot's eval reads the cap under gymnasium's TimeLimit name.
        self._max_episode_steps = self.episode_length
        # What LeRobot's eval and async vector envs read off each sub-env.
        self.task = task
        self.task_description = self.furniture_task.description

        self.render_quality = render_quality
        self.world = World(
            self.furniture_task.pieces(), observation_width, observation_height, render_quality
        )
        self.furniture_task.bind(self.world)
        self.ik = DifferentialIK()
        self._renderer: mujoco.Renderer | None = None
        self._steps = 0

        n_state = 7 * len(self.furniture_task.state_bodies)
        obs = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (AGENT_POS_DIM,), np.float32),
            "environment_state": spaces.Box(-np.inf, np.inf, (n_state,), np.float32),
        }
        if obs_type == "pixels_state":
            obs["pixels"] = spaces.Box(0, 255, (observation_height, observation_width, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        low = np.concatenate([WORKSPACE_LOW, -np.ones(7)]).astype(np.float32)
        high = np.concatenate([WORKSPACE_HIGH, np.ones(7)]).astype(np.float32)
        self.action_space = spaces.Box(low, high, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.world.model, self.world.data)
        self.furniture_task.reset(self.np_random, self.level)
        mujoco.mj_forward(self.world.model, self.world.data)
        self.ik.reset(self.world.data.qpos[self.world.arm_qpos_adr])
        self._steps = 0
        info: dict[str, Any] = {"is_success": False}
        if self.reward_shaping:
            self._progress = info["progress"] = self.furniture_task.progress()
        return self._observation(), info

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action contains NaN or infinite values: {action}")
        pos = np.clip(action[ACTION_PARTS["pos"]], WORKSPACE_LOW, WORKSPACE_HIGH)
        rot = matrix_from_rot6d(action[ACTION_PARTS["rot"]])
        grip = float(np.clip(action[ACTION_PARTS["grip"]][0], -1.0, 1.0))

        data, model = self.world.data, self.world.model
        data.ctrl[self.world.arm_actuators] = self.ik.solve(pos, rot)
        data.ctrl[self.world.gripper_actuator] = franka.FINGER_MAX * (1.0 - grip) / 2.0
        if self.disturbance:
            n = len(self.furniture_task.disturbed_body_ids)
            data.xfrc_applied[self.furniture_task.disturbed_body_ids] = random_force_torque(
                self.np_random, self.level, n
            )
        mujoco.mj_step(model, data, nstep=N_SUBSTEPS)
        self.furniture_task.after_step()
        self._steps += 1

        unstable = not np.all(np.isfinite(data.qpos))
        success = (not unstable) and self.furniture_task.is_success()
        info = {"is_success": success}
        if unstable:
            # MuJoCo diverged; end the episode rather than return garbage (counts as a failure).
            info["physics_unstable"] = True
            mujoco.mj_resetData(model, data)
            mujoco.mj_forward(model, data)
        failed = False
        if self.early_failure and not (success or unstable):
            reason = self.furniture_task.failure_reason(WORKSPACE_LOW, WORKSPACE_HIGH)
            if reason is not None:
                info["early_failure"] = reason
                failed = True
        # A diverged episode terminates as a failure: it is no time limit, and its reset state is no
        # successor to bootstrap a value from.
        terminated = success or unstable or failed
        truncated = (self._steps >= self.episode_length) and not unstable
        reward = self.furniture_task.reward(success)
        if self.reward_shaping:
            # A diverged episode's progress is lost with it (its state was reset above).
            progress = 0.0 if unstable else self.furniture_task.progress()
            reward += self.reward_shaping * (progress - self._progress)
            self._progress = info["progress"] = progress
        return self._observation(), reward, terminated, truncated, info

    def _observation(self) -> dict[str, np.ndarray]:
        pos, rot = self.world.tcp_pose()
        agent = np.concatenate(
            [pos, rot6d_from_matrix(rot), self.world.tcp_velocity(), [self.world.gripper_width()]]
        )
        obs = {
            "agent_pos": agent.astype(np.float32),
            "environment_state": self.furniture_task.environment_state(),
        }
        if self.obs_type == "pixels_state":
            obs["pixels"] = self._render()
        return obs

    def _render(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.world.model, self.height, self.width)
        self._renderer.update_scene(self.world.data, camera=self.camera)
        return self._renderer.render().copy()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
