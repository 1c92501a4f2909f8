"""FurnitureBench's round_table in MuJoCo: push the round tabletop into the fixture corner, screw the
leg into the tabletop's hub, then screw the base onto the leg's other end (one full turn each, so
several regrasps each).

`environment_state` (28): the pose (position 3 + quaternion 4, w first) of tabletop, leg, base, fixture.
Reward: 1.0 on the step each of the two assemblies (leg in tabletop, base on leg) is first screwed down
within tolerance, FurnitureBench's sparse reward; success (both) terminates.
"""

from __future__ import annotations

import numpy as np

from lerobot_korr.envs import franka
from lerobot_korr.envs import round_table_pieces as rt
from lerobot_korr.envs.randomness import RandomnessLevel
from lerobot_korr.envs.rotations import yaw_quat
from lerobot_korr.envs.tasks.base import Task
from lerobot_korr.envs.thread import ScrewThreads
from lerobot_korr.envs.world import World

# Nominal layout in the robot base frame (the table surface is z = 0): one_leg's corner and gap.
FIXTURE_CORNER = np.array([0.66, 0.10])
TABLETOP_GAP = 0.045
LEG_SLOT = np.array([0.36, -0.25])
BASE_SLOT = np.array([0.50, -0.28])
MIN_SPACING = 0.11  # leg to base: the base's radius, the leg's and room for the open fingers
WALL_CLEARANCE = 0.003

# Success tolerances on a mating end relative to its screwed-down pose, in its thread site's frame.
SUCCESS_TOL = np.array([0.004, 0.004, 0.002])
SUCCESS_AXIS_COS = 0.94
SCREWED_FRACTION = 0.95


class RoundTableTask(Task):
    name = "round_table"
    description = (
        "Push the round tabletop into the fixture corner, screw the leg into its centre, then screw the "
        "base onto the leg."
    )
    episode_length = 1000
    state_bodies = ("tabletop", "leg", "base", "fixture")
    disturbed_bodies = ("tabletop", "leg", "base")
    reach_groups = (("tabletop",), ("leg",), ("base",))
    upright_bodies = ("tabletop",)
    LEG, BASE = 0, 1  # mating-part indices in the threads (and assembly indices)
    threaded_assemblies = 2

    def pieces(self):
        return rt.round_table_xml()

    def bind(self, world: World) -> None:
        super().bind(world)
        m = world.model
        self.threads = ScrewThreads(m, rt.SITES, rt.PARTS)
        self.free_qpos = {n: m.jnt_qposadr[m.joint(f"{n}_free").id] for n in ("tabletop", "leg", "base")}
        self.fixture_mocap = m.body_mocapid[m.body("fixture").id]
        self.tabletop_id, self.leg_id, self.base_id = (m.body(n).id for n in ("tabletop", "leg", "base"))
        self.rewarded = np.zeros(len(rt.PARTS), dtype=bool)

    def reset(self, rng: np.random.Generator, level: RandomnessLevel) -> None:
        data = self.world.data
        self.threads.reset(data)
        self.rewarded[:] = False
        corner = FIXTURE_CORNER + rng.uniform(-level.fixture_offset, level.fixture_offset, 2)
        data.mocap_pos[self.fixture_mocap] = [corner[0], corner[1], 0.0]
        data.mocap_quat[self.fixture_mocap] = [1.0, 0.0, 0.0, 0.0]

        nominal = corner - rt.TABLETOP_RADIUS - TABLETOP_GAP
        centre = nominal + rng.uniform(-level.placement_pos, level.placement_pos, 2)
        centre = np.minimum(centre, corner - rt.TABLETOP_RADIUS - WALL_CLEARANCE)
        yaw = rng.uniform(-level.placement_yaw, level.placement_yaw)
        self._set_free("tabletop", [centre[0], centre[1], rt.PLATE_HALF], yaw_quat(yaw))

        leg_xy = self._place(rng, level, LEG_SLOT, centre, rt.LEG_RADIUS, [])
        base_xy = self._place(rng, level, BASE_SLOT, centre, rt.BASE_RADIUS, [leg_xy])
        self._set_free(
            "leg", [leg_xy[0], leg_xy[1], rt.LEG_HALF_LENGTH], yaw_quat(rng.uniform(-np.pi, np.pi))
        )
        self._set_free("base", [base_xy[0], base_xy[1], rt.BASE_HALF], yaw_quat(rng.uniform(-np.pi, np.pi)))

        noise = rng.uniform(-level.joint_noise, level.joint_noise, 7)
        q = np.clip(franka.HOME_QPOS + noise, franka.JOINT_LOWER, franka.JOINT_UPPER)
        self.world.set_arm(q, franka.FINGER_MAX)

    def _place(self, rng, level, slot, centre, radius, placed) -> np.ndarray:
        for attempt in range(1000):
            # Crowded draws move the slot away from the tabletop.
            shift = np.array([0.0, -0.02 * (attempt // 100)])
            xy = slot + shift + rng.uniform(-level.placement_pos, level.placement_pos, 2)
            clear_of_top = np.linalg.norm(xy - centre) > rt.TABLETOP_RADIUS + radius + 0.03
            clear_of_others = all(np.linalg.norm(xy - p) >= MIN_SPACING for p in placed)
            if clear_of_top and clear_of_others:
                return xy
        raise RuntimeError("could not place the parts without overlap; the layout constants are inconsistent")

    def _set_free(self, name: str, pos, quat) -> None:
        adr = self.free_qpos[name]
        self.world.data.qpos[adr : adr + 3] = pos
        self.world.data.qpos[adr + 3 : adr + 7] = quat

    def after_step(self) -> None:
        self.threads.update(self.world.data)

    def assembled(self) -> np.ndarray:
        """Per assembly (leg in tabletop, base on leg): screwed down within tolerance of its pose."""
        data = self.world.data
        return np.array(
            [
                self.threads.screwed_down(data, part, SCREWED_FRACTION, SUCCESS_TOL, SUCCESS_AXIS_COS)
                for part in range(len(rt.PARTS))
            ]
        )

    def is_success(self) -> bool:
        return bool(self.assembled().all())

    def reward(self, success: bool) -> float:
        done = self.assembled()
        new = done & ~self.rewarded
        self.rewarded |= done
        return float(new.sum())
