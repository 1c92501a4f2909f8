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
    # What every success needs, for `failure_reason` (the env's `early_failure`): each group names bodies
    # of which at least one must stay within the arm's reach (one_leg needs the tabletop and any one leg),
    # and each upright body must not lie upside down (a tabletop's sockets open upwards; nothing in the
    # task's repertoire turns it back over).
    reach_groups: ClassVar[tuple[tuple[str, ...], ...]] = ()
    upright_bodies: ClassVar[tuple[str, ...]] = ()
    # How far outside the gripper's workspace (in x and y) a body's centre may lie and still be pushed or
    # grasped: the fingers reach 4 cm past the gripper centre and a tabletop's edge lies 8-11 cm from its
    # centre, so 15 cm only trips on a part flung well out of reach.
    REACH_MARGIN: ClassVar[float] = 0.15
    # Thread assemblies a success needs, for `progress` (the mean of that many furthest parts).
    threaded_assemblies: ClassVar[int] = 1

    @abc.abstractmethod
    def pieces(self) -> PieceXML: ...

    def bind(self, world: World) -> None:
        """Look up the task's ids in a compiled world."""
        self.world = world
        self.state_body_ids = np.array([world.model.body(n).id for n in self.state_bodies])
        self.disturbed_body_ids = np.array([world.model.body(n).id for n in self.disturbed_bodies])
        self.reach_group_ids = [np.array([world.model.body(n).id for n in g]) for g in self.reach_groups]
        self.upright_body_ids = np.array([world.model.body(n).id for n in self.upright_bodies], dtype=int)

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

    def failure_reason(self, reach_low: np.ndarray, reach_high: np.ndarray) -> str | None:
        """Why the episode can no longer succeed, or None: a group of `reach_groups` with every body's
        centre more than `REACH_MARGIN` outside the gripper's x-y workspace [`reach_low`, `reach_high`]
        ("out_of_reach:<bodies>"), or an `upright_bodies` body upside down ("upside_down:<body>").
        Conservative by construction: a part still on the table within reach never trips it, whatever
        state it is in."""
        xpos, xmat = self.world.data.xpos, self.world.data.xmat
        low, high = reach_low[:2] - self.REACH_MARGIN, reach_high[:2] + self.REACH_MARGIN
        for names, ids in zip(self.reach_groups, self.reach_group_ids, strict=True):
            xy = xpos[ids, :2]
            if not np.any(np.all((xy >= low) & (xy <= high), axis=1)):
                return "out_of_reach:" + ",".join(names)
        for name, body in zip(self.upright_bodies, self.upright_body_ids, strict=True):
            if xmat[body, 8] < 0.0:  # the body's z axis, in world z: below the horizontal
                return f"upside_down:{name}"
        return None

    def reward(self, success: bool) -> float:
        """Sparse: 1.0 on the step the task completes (tasks of several assemblies reward each)."""
        return 1.0 if success else 0.0

    def progress(self) -> float:
        """How far the task's threaded assemblies have got, in [0, 1] (`ScrewThreads.progress` over the
        `threads` the task binds): the potential the env's `reward_shaping` rewards the increase of. Other
        steps of a task (cornering the tabletop, placing a shade) do not count."""
        return self.threads.progress(self.world.data, self.threaded_assemblies)

    def environment_state(self) -> np.ndarray:
        data = self.world.data
        return np.concatenate(
            [np.concatenate([data.xpos[b], data.xquat[b]]) for b in self.state_body_ids]
        ).astype(np.float32)
