"""FurnitureBench's lamp in MuJoCo: screw the bulb into the base's socket (two full turns, so several
regrasps), then lower the hood over the bulb until it rests on the base.

`environment_state` (28): position 3 + quaternion 4 (w first) of the base, the bulb, the hood and the
fixture, in that order (FurnitureBench's part order, fixture last). The hood's origin is the centre
of its rim; the bulb's its centre; the base's its centre.

Reward (FurnitureBench's, sparse, 2 in all): 1.0 on the step the bulb is first screwed down, 1.0 on the
step the hood is seated over it, which is success and ends the episode. As in FurnitureBench the hood
counts only after the bulb: a hood seated over a bulb that is not screwed down does not count, and
cannot seat in the first place, since such a bulb holds it `BULB_THREAD_TRAVEL` above the base.
"""

from __future__ import annotations

import numpy as np

from lerobot_korr.envs import lamp_pieces as lamp
from lerobot_korr.envs.randomness import RandomnessLevel
from lerobot_korr.envs.rotations import yaw_quat
from lerobot_korr.envs.tasks.base import Task
from lerobot_korr.envs.tasks.one_leg import FIXTURE_CORNER, WALL_CLEARANCE, square_extent
from lerobot_korr.envs.thread import ScrewThreads
from lerobot_korr.envs.world import World

# Nominal layout in the robot base frame (the table surface is z = 0): the base in front of the fixture
# corner, the bulb and the hood on the robot's right, as in FurnitureBench's lamp.
BASE_XY = np.array([0.54, -0.01])
BULB_XY = np.array([0.38, -0.21])
HOOD_XY = np.array([0.50, -0.25])
# Centre distances that leave the open gripper's fingers room between the parts.
MIN_BULB_HOOD = 0.10
MIN_BASE_PART = 0.13

# The bulb: turned at least this much, its bottom within this of the screwed-down pose (socket frame).
SCREWED_FRACTION = 0.95
BULB_TOL = np.array([0.005, 0.005, 0.004])
BULB_AXIS_COS = 0.97
# The hood: its rim's centre within these of the base's top centre (base frame), upright on the base.
HOOD_XY_TOL = 0.015
HOOD_Z_TOL = 0.0015
HOOD_AXIS_COS = 0.97


class LampTask(Task):
    name = "lamp"
    description = "Screw the bulb into the lamp base, then place the hood over the bulb onto the base."
    episode_length = 1000
    state_bodies = (lamp.BASE_BODY, lamp.BULB_BODY, lamp.HOOD_BODY, "fixture")
    disturbed_bodies = (lamp.BASE_BODY, lamp.BULB_BODY, lamp.HOOD_BODY)
    reach_groups = ((lamp.BASE_BODY,), (lamp.BULB_BODY,), (lamp.HOOD_BODY,))
    upright_bodies = (lamp.BASE_BODY,)

    def pieces(self):
        return lamp.lamp_xml()

    def bind(self, world: World) -> None:
        super().bind(world)
        m = world.model
        self.threads = ScrewThreads(m, (lamp.BULB_SITE,), (lamp.BULB,))
        self.base_id, self.bulb_id, self.hood_id = self.state_body_ids[:3]
        self.fixture_mocap = m.body_mocapid[m.body("fixture").id]
        self._bulb_rewarded = False

    def reset(self, rng: np.random.Generator, level: RandomnessLevel) -> None:
        data = self.world.data
        self.threads.reset(data)
        self._bulb_rewarded = False
        corner = FIXTURE_CORNER + rng.uniform(-level.fixture_offset, level.fixture_offset, 2)
        data.mocap_pos[self.fixture_mocap] = [corner[0], corner[1], 0.0]
        data.mocap_quat[self.fixture_mocap] = [1.0, 0.0, 0.0, 0.0]

        yaw = rng.uniform(-level.placement_yaw, level.placement_yaw)
        base = BASE_XY + rng.uniform(-level.placement_pos, level.placement_pos, 2)
        # Never start inside the fixture: a turned base needs more room.
        base = np.minimum(base, corner - square_extent(yaw, lamp.BASE_HALF) - WALL_CLEARANCE)
        self.set_free_pose(lamp.BASE_BODY, [*base, lamp.BASE_HALF_HEIGHT], yaw_quat(yaw))
        bulb, hood = self._place_bulb_and_hood(rng, level, base)
        self.set_free_pose(lamp.BULB_BODY, [*bulb, lamp.BULB_END], yaw_quat(rng.uniform(-np.pi, np.pi)))
        self.set_free_pose(lamp.HOOD_BODY, [*hood, 0.0], yaw_quat(rng.uniform(-np.pi, np.pi)))
        self.reset_arm(rng, level)

    def _place_bulb_and_hood(self, rng, level, base) -> tuple[np.ndarray, np.ndarray]:
        for _ in range(1000):
            bulb = BULB_XY + rng.uniform(-level.placement_pos, level.placement_pos, 2)
            hood = HOOD_XY + rng.uniform(-level.placement_pos, level.placement_pos, 2)
            if (
                np.linalg.norm(bulb - hood) >= MIN_BULB_HOOD
                and np.linalg.norm(bulb - base) >= MIN_BASE_PART
                and np.linalg.norm(hood - base) >= MIN_BASE_PART
            ):
                return bulb, hood
        raise RuntimeError("could not place the bulb and hood apart; the layout constants are inconsistent")

    def after_step(self) -> None:
        self.threads.update(self.world.data)

    # --- success --------------------------------------------------------------------------------
    def bulb_screwed(self) -> bool:
        """The bulb turned down its thread, its bottom at the screwed-down pose in the socket."""
        return self.threads.screwed_down(self.world.data, 0, SCREWED_FRACTION, BULB_TOL, BULB_AXIS_COS)

    def hood_in_base(self) -> tuple[np.ndarray, float]:
        """The hood's rim centre relative to the base's top centre, and its axis's cosine with the base's,
        in the base frame."""
        data = self.world.data
        rot = data.xmat[self.base_id].reshape(3, 3)
        rim = rot.T @ (data.xpos[self.hood_id] - data.xpos[self.base_id])
        rim[2] -= lamp.BASE_HALF_HEIGHT
        axis = rot.T @ data.xmat[self.hood_id].reshape(3, 3)[:, 2]
        return rim, float(axis[2])

    def hood_seated(self) -> bool:
        rim, axis_cos = self.hood_in_base()
        return bool(
            np.linalg.norm(rim[:2]) <= HOOD_XY_TOL and abs(rim[2]) <= HOOD_Z_TOL and axis_cos >= HOOD_AXIS_COS
        )

    def is_success(self) -> bool:
        return self.bulb_screwed() and self.hood_seated()

    def reward(self, success: bool) -> float:
        """1.0 when the bulb is first screwed down, 1.0 on success (the hood seated over it)."""
        reward = 0.0
        if not self._bulb_rewarded and self.bulb_screwed():
            self._bulb_rewarded = True
            reward += 1.0
        return reward + (1.0 if success else 0.0)
