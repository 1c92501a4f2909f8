"""What a task is: its pieces, how it resets, what it observes, and when it succeeds."""

from __future__ import annotations

import abc
from typing import ClassVar

import numpy as np

from lerobot_korr.envs import franka
from lerobot_korr.envs.randomness import RandomnessLevel
from lerobot_korr.envs.world import PieceXML, World


class Task(abc.ABC):
    """One furniture task. The env owns the world, the controller and the episode loop; a task owns
    the pieces, their initial placement, the environment-state layout, success and reward."""

    name: ClassVar[str]
    description: ClassVar[str]
    episode_length: ClassVar[int]
    # Body names whose pose (position 3 + quaternion 4) forms `environment_state`, in this order.
    state_bodies: ClassVar[tuple[str, ...]]
    # Bodies that disturbances push.
    disturbed_bodies: ClassVar[tuple[str, ...]]

    @abc.abstractmethod
    def pieces(self) -> PieceXML: ...

    def bind(self, world: World) -> None:
        """Look up the task's ids in a compiled world."""
        self.world = world
        self.state_body_ids = np.array([world.model.body(n).id for n in self.state_bodies])
        self.disturbed_body_ids = np.array([world.model.body(n).id for n in self.disturbed_bodies])

    @abc.abstractmethod
    def reset(self, rng: np.random.Generator, level: RandomnessLevel) -> None:
        """Place the pieces and the arm (qpos of the world's data; the env runs mj_forward after)."""

    def set_free_pose(self, body: str, pos, quat) -> None:
        """Place a body that has a free joint: position (3) and quaternion (4, w first) in qpos."""
        m = self.world.model
        adr = m.jnt_qposadr[m.body_jntadr[m.body(body).id]]
        self.world.data.qpos[adr : adr + 3] = pos
        self.world.data.qpos[adr + 3 : adr + 7] = quat

    def reset_arm(self, rng: np.random.Generator, level: RandomnessLevel) -> None:
        """The arm at home with the level's joint noise, the gripper open."""
        noise = rng.uniform(-level.joint_noise, level.joint_noise, 7)
        self.world.set_arm(
            np.clip(franka.HOME_QPOS + noise, franka.JOINT_LOWER, franka.JOINT_UPPER), franka.FINGER_MAX
        )

    def after_step(self) -> None:  # noqa: B027 - most tasks have nothing to update
        """Called after every control step (e.g. to engage threads)."""

    @abc.abstractmethod
    def is_success(self) -> bool: ...

    def reward(self, success: bool) -> float:
        """Sparse: 1.0 on the step the task completes (tasks of several assemblies reward each)."""
        return 1.0 if success else 0.0

    def environment_state(self) -> np.ndarray:
        data = self.world.data
        return np.concatenate(
            [np.concatenate([data.xpos[b], data.xquat[b]]) for b in self.state_body_ids]
        ).astype(np.float32)
