"""FurnitureBench's one_leg in MuJoCo: push the square tabletop into the fixture corner, pick a leg,
insert it into a corner socket and screw it in (one full turn of the leg, so several regrasps)."""

from __future__ import annotations

import numpy as np

from lerobot_korr.envs import pieces
from lerobot_korr.envs.randomness import RandomnessLevel
from lerobot_korr.envs.rotations import yaw_quat
from lerobot_korr.envs.tasks.base import Task
from lerobot_korr.envs.thread import ScrewThreads
from lerobot_korr.envs.world import World

# Nominal layout in the robot base frame (the table surface is z = 0).
FIXTURE_CORNER = np.array([0.66, 0.10])
TABLETOP_GAP = 0.045  # nominal distance to push, in x and in y
LEG_SLOTS = np.array([[0.34, -0.23], [0.44, -0.23], [0.34, -0.33], [0.44, -0.33]])
MIN_LEG_SPACING = 0.075  # room for the open gripper's fingers between standing legs
WALL_CLEARANCE = 0.003

# Success tolerances on the leg's bottom end relative to its screwed-down pose in the socket's frame.
SUCCESS_TOL = np.array([0.010, 0.005, 0.010])
SUCCESS_AXIS_COS = 0.94
SCREWED_FRACTION = 0.95


def square_extent(yaw: float, half: float = pieces.TABLETOP_HALF) -> float:
    """Half-width along x (or y) of a square of half-side `half` turned by `yaw`."""
    return half * (abs(np.cos(yaw)) + abs(np.sin(yaw)))


class SquareTableTask(Task):
    """Shared by the tasks built from the square table's pieces: placement and the env-state layout."""

    state_bodies = ("tabletop", "leg0", "leg1", "leg2", "leg3", "fixture")
    disturbed_bodies = ("tabletop", "leg0", "leg1", "leg2", "leg3")
    reach_groups = (("tabletop",), ("leg0", "leg1", "leg2", "leg3"))
    upright_bodies = ("tabletop",)

    def pieces(self):
        return pieces.square_table_xml()

    def bind(self, world: World) -> None:
        super().bind(world)
        m = world.model
        self.threads = ScrewThreads(m, pieces.SOCKET_SITES, pieces.LEGS)
        self.tabletop_qpos = m.jnt_qposadr[m.joint("tabletop_free").id]
        self.leg_qpos = [m.jnt_qposadr[m.joint(f"leg{i}_free").id] for i in range(pieces.N_LEGS)]
        self.fixture_mocap = m.body_mocapid[m.body("fixture").id]
        self.tabletop_id = m.body("tabletop").id
        self.leg_ids = self.threads.bodies

    def reset(self, rng: np.random.Generator, level: RandomnessLevel) -> None:
        data = self.world.data
        self.threads.reset(data)
        corner = FIXTURE_CORNER + rng.uniform(-level.fixture_offset, level.fixture_offset, 2)
        data.mocap_pos[self.fixture_mocap] = [corner[0], corner[1], 0.0]
        data.mocap_quat[self.fixture_mocap] = [1.0, 0.0, 0.0, 0.0]

        yaw = rng.uniform(-level.placement_yaw, level.placement_yaw)
        extent = square_extent(yaw)
        nominal = corner - pieces.TABLETOP_HALF - TABLETOP_GAP
        centre = nominal + rng.uniform(-level.placement_pos, level.placement_pos, 2)
        # Never start inside the fixture: a turned tabletop needs more room.
        centre = np.minimum(centre, corner - extent - WALL_CLEARANCE)
        self.set_free_pose("tabletop", [centre[0], centre[1], pieces.PLATE_HALF], yaw_quat(yaw))

        placed: list[np.ndarray] = []
        for i, slot in enumerate(LEG_SLOTS):
            xy = self._place_leg(rng, level, slot, centre, yaw, extent, placed)
            placed.append(xy)
            leg_yaw = rng.uniform(-np.pi, np.pi)
            self.set_free_pose(f"leg{i}", [xy[0], xy[1], pieces.LEG_HALF_LENGTH], yaw_quat(leg_yaw))

        self.reset_arm(rng, level)

    def _place_leg(self, rng, level, slot, centre, yaw, extent, placed) -> np.ndarray:
        for attempt in range(1000):
            # Crowded draws (a big turned tabletop, wide noise) move the slot away from the tabletop.
            shift = np.array([0.0, -0.02 * (attempt // 100)])
            xy = slot + shift + rng.uniform(-level.placement_pos, level.placement_pos, 2)
            clear_of_top = np.any(np.abs(xy - centre) > extent + pieces.LEG_RADIUS + 0.03)
            clear_of_legs = all(np.linalg.norm(xy - p) >= MIN_LEG_SPACING for p in placed)
            if clear_of_top and clear_of_legs:
                return xy
        raise RuntimeError("could not place the legs without overlap; the layout constants are inconsistent")


class OneLegTask(SquareTableTask):
    name = "one_leg"
    description = (
        "Push the square tabletop into the fixture corner, insert a leg into a corner socket and screw it in."
    )
    episode_length = 700

    def after_step(self) -> None:
        self.threads.update(self.world.data)

    def assembled_leg(self) -> tuple[int, int] | None:
        """(leg, socket) of a leg screwed down within tolerance of its assembled pose, else None."""
        data, threads = self.world.data, self.threads
        for leg in np.flatnonzero(threads.engaged >= 0):
            if threads.screwed_down(data, leg, SCREWED_FRACTION, SUCCESS_TOL, SUCCESS_AXIS_COS):
                return int(leg), int(threads.engaged[leg])
        return None

    def is_success(self) -> bool:
        return self.assembled_leg() is not None


class ReachTask(SquareTableTask):
    """A short task for quick learning tests: bring the gripper centre 8 cm above the tabletop's socket
    nearest the robot, within 1 cm. The pieces and observations are one_leg's."""

    name = "reach"
    description = "Move the gripper to 8 cm above the tabletop socket nearest the robot."
    episode_length = 40
    HEIGHT = 0.08
    TOLERANCE = 0.01

    def target(self) -> np.ndarray:
        data = self.world.data
        rot = data.xmat[self.tabletop_id].reshape(3, 3)
        sockets = data.xpos[self.tabletop_id] + np.c_[pieces.SOCKETS, np.zeros(4)] @ rot.T
        nearest = sockets[np.argmin(np.linalg.norm(sockets[:, :2], axis=1))]
        return nearest + np.array([0.0, 0.0, pieces.PLATE_HALF + pieces.COLLAR_HEIGHT + self.HEIGHT])

    def is_success(self) -> bool:
        tcp, _ = self.world.tcp_pose()
        return bool(np.linalg.norm(tcp - self.target()) <= self.TOLERANCE)
