"""Scripted experts that read the true simulator state, for demonstrations.

Each expert is a script of phases written as generators that yield absolute actions; phases end on
a measured condition or a step budget, never on time alone, so the same expert works across
randomness levels.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from lerobot_korr.envs import lamp_pieces as lamp
from lerobot_korr.envs import pieces
from lerobot_korr.envs import round_table_pieces as rt
from lerobot_korr.envs.furniture_env import FurnitureEnv
from lerobot_korr.envs.rotations import GRIPPER_DOWN, quat_yaw, rot6d_from_matrix, yaw_matrix
from lerobot_korr.envs.tasks.lamp import LampTask
from lerobot_korr.envs.tasks.one_leg import OneLegTask, ReachTask
from lerobot_korr.envs.tasks.round_table import RoundTableTask

OPEN = -1.0
CLOSED = 1.0
COLLAR_GRASP_HEIGHT = 0.045  # TCP height to grip a collar (2-4 cm) without the pads touching the plate
PAD_CLEARANCE = COLLAR_GRASP_HEIGHT - 0.04  # the same, as TCP height above a collar's or hub's top
GRASP_BELOW_TOP = 0.022  # TCP this far below a leg's top end: pads hold the top 4 cm
CARRY_HEIGHT = 0.17
TWIST = 1.8  # rad per regrasp
TWIST_START = 0.9
# The lamp: the TCP this far below the bulb's top (pads on its cylinder, clear of the base when screwed
# down) and the knob's top (pad bottoms clear of the hood's cap); carry heights that clear the parts.
LAMP_BULB_GRASP_BELOW_TOP = 0.032
LAMP_KNOB_GRASP_BELOW_TOP = 0.015
LAMP_BULB_CARRY = 0.22
LAMP_HOOD_CARRY = 0.26
# The hood comes down over the bulb: align its rim above the bulb's top first.
LAMP_HOOD_STAGES = ((0.09, 0.004, 60), (0.012, 0.003, 60))


def grip_for_width(width: float) -> float:
    return float(np.clip(1.0 - 2.0 * width / 0.08, -1.0, 1.0))


class Expert:
    """Base: a script of phases yielding actions, and the move primitive they share."""

    def __init__(self, env: FurnitureEnv, max_speed: float = 0.02, max_turn: float = 0.2):
        self.env = env
        self.max_speed = max_speed  # m per control step
        self.max_turn = max_turn  # rad per control step
        self._script: Iterator[np.ndarray] | None = None
        self._yaw = 0.0
        self._grip = OPEN
        self._target = None

    @property
    def world(self):
        return self.env.world

    def reset(self) -> None:
        pos, rot = self.world.tcp_pose()
        self._target = pos
        self._yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        self._grip = OPEN
        self._script = self.script()

    def act(self) -> np.ndarray:
        if self._script is None:
            self.reset()
        return next(self._script)

    def script(self) -> Iterator[np.ndarray]:
        raise NotImplementedError

    def action(self, pos: np.ndarray, yaw: float, grip: float) -> np.ndarray:
        self._target, self._yaw, self._grip = np.asarray(pos, dtype=float), float(yaw), float(grip)
        return np.concatenate(
            [self._target, rot6d_from_matrix(yaw_matrix(yaw) @ GRIPPER_DOWN), [grip]]
        ).astype(np.float32)

    def move(
        self, pos, yaw: float | None = None, grip: float | None = None, tol: float = 0.004, budget: int = 60
    ) -> Iterator[np.ndarray]:
        """Straight-line move of the commanded target, speed-limited, until the measured TCP arrives."""
        pos = np.asarray(pos, dtype=float)
        yaw = self._yaw if yaw is None else yaw
        grip = self._grip if grip is None else grip
        for _ in range(budget):
            delta = pos - self._target
            dist = np.linalg.norm(delta)
            step = delta if dist <= self.max_speed else delta * self.max_speed / dist
            dyaw = np.clip(yaw - self._yaw, -self.max_turn, self.max_turn)
            yield self.action(self._target + step, self._yaw + dyaw, grip)
            tcp, _ = self.world.tcp_pose()
            if dist <= self.max_speed and abs(yaw - self._yaw) < 1e-6 and np.linalg.norm(tcp - pos) < tol:
                return

    def hold(self, steps: int, grip: float | None = None) -> Iterator[np.ndarray]:
        for _ in range(steps):
            yield self.action(self._target, self._yaw, self._grip if grip is None else grip)

    def pick(
        self,
        grasp: Callable[[], np.ndarray],
        width: float = 0.055,
        carry: float = CARRY_HEIGHT,
        yaw: float = TWIST_START,
    ) -> Iterator[np.ndarray]:
        """Open to `width` over a part's grasp point (`grasp()`, world; the gripper's yaw `yaw`), descend,
        grip and lift to `carry`."""
        above = grasp()
        yield from self.move([above[0], above[1], carry], yaw=yaw, grip=grip_for_width(width), tol=0.01)
        yield from self.move(grasp(), tol=0.003)
        yield from self.hold(6, grip=CLOSED)
        lifted = self._target.copy()
        lifted[2] = carry
        yield from self.move(lifted, tol=0.01)

    def seat(
        self,
        end: Callable[[], np.ndarray],
        seat: Callable[[], np.ndarray],
        engaged: Callable[[], bool],
        heights: tuple[tuple[float, float, int], ...] = ((0.05, 0.004, 60), (0.012, 0.002, 40)),
    ) -> Iterator[np.ndarray]:
        """With a part in hand, bring its mating end (`end()`, world) over a seat (`seat()`) at each of
        `heights` in turn (height above the seat, lateral tolerance, step budget), then descend until
        `engaged()`, correcting with the measured part pose all the way."""
        for height, tol, budget in heights:
            for _ in range(budget):
                tcp, _ = self.world.tcp_pose()
                offset = tcp - end()
                goal = seat() + offset
                goal[2] += height
                yield from self.move(goal, budget=1)
                if np.linalg.norm(end()[:2] - seat()[:2]) < tol and np.linalg.norm(tcp - goal) < 0.004:
                    break
        for _ in range(30):
            if engaged():
                return
            tcp, _ = self.world.tcp_pose()
            offset = tcp - end()
            goal = seat() + offset
            goal[2] -= 0.003
            yield from self.move(goal, budget=1)

    def twist_in(
        self,
        grasp: Callable[[], np.ndarray],
        fraction: Callable[[], float],
        open_width: float = 0.05,
        cycles: int = 8,
        done: float = 0.995,
    ) -> Iterator[np.ndarray]:
        """Screw an engaged thread down in twist-release-regrasp cycles: turn the held part clockwise (seen
        from above) by TWIST while following its grasp point (`grasp()`, world) down the thread, open to
        `open_width`, turn back to TWIST_START and grip again, until `fraction()` reaches `done`."""
        for _cycle in range(cycles):
            if fraction() >= done:
                return
            yaw = self._yaw
            while yaw > TWIST_START - TWIST + 1e-6:
                yaw = max(yaw - 0.15, TWIST_START - TWIST)
                yield self.action(grasp(), yaw, CLOSED)
            yield from self.hold(2)
            if fraction() >= done:
                return
            yield from self.hold(3, grip=grip_for_width(open_width))
            yield from self.move(grasp(), yaw=TWIST_START, budget=15)
            yield from self.hold(5, grip=CLOSED)


class FixtureExpert(Expert):
    """Shared by the tasks whose tabletop is pushed into the fixture corner and whose parts screw on:
    the task (of type `task_type`) has `tabletop_id`, `fixture_mocap` and `threads`."""

    task_type: type

    def __init__(self, env: FurnitureEnv, push_shortfall=(0.0, 0.0), **kwargs):
        super().__init__(env, **kwargs)
        # How far (x, y, m) short of flush the push leaves the tabletop. Flush pushes put it within about
        # a centimetre of one pose, and a policy trained on those demos learns the socket's world position
        # rather than reading it from the state; demos with varied shortfalls break that shortcut.
        self.push_shortfall = np.asarray(push_shortfall, dtype=float)
        if self.push_shortfall.shape != (2,) or np.any(self.push_shortfall < 0):
            raise ValueError(f"push_shortfall must be two non-negative distances (m), got {push_shortfall}")
        if not isinstance(env.furniture_task, self.task_type):
            raise ValueError(
                f"{type(self).__name__} needs the {self.task_type.name} task, got {env.furniture_task.name}"
            )
        self.task = env.furniture_task

    # --- true state -------------------------------------------------------------------------
    def tabletop(self) -> tuple[np.ndarray, float]:
        d = self.world.data
        return d.xpos[self.task.tabletop_id].copy(), quat_yaw(d.xquat[self.task.tabletop_id])

    def corner(self) -> np.ndarray:
        return self.world.data.mocap_pos[self.task.fixture_mocap][:2].copy()

    def column_top(self, body: int, half_length: float) -> np.ndarray:
        """The upper end of a standing cylinder's axis (a leg is symmetric end to end)."""
        d = self.world.data
        axis = d.xmat[body].reshape(3, 3)[:, 2]
        axis = axis if axis[2] >= 0 else -axis
        return d.xpos[body] + half_length * axis

    def seat_world(self, site: int) -> np.ndarray:
        """A thread site's seat in the world frame."""
        threads, d = self.task.threads, self.world.data
        host = threads.hosts[site]
        return d.xpos[host] + d.xmat[host].reshape(3, 3) @ threads.site_pos[site]

    def end_world(self, part: int) -> np.ndarray:
        """A mating part's mating end in the world frame."""
        threads, d = self.task.threads, self.world.data
        body = threads.bodies[part]
        return d.xpos[body] + threads.parts[part].end * d.xmat[body].reshape(3, 3)[:, 2]

    # --- phases ---------------------------------------------------------------------------------
    def push_into_corner(
        self, collar: Callable[[], np.ndarray], half: float, sweep: float, square_up: bool
    ) -> Iterator[np.ndarray]:
        """Grip the tabletop by a collar (`collar()`, world), turn it square with the fixture walls if
        `square_up` (a square plate; its corners sweep a circle of radius `sweep`, so clear of the walls),
        and slide it flush into the fixture corner (`half`: the plate's half-width along x and y)."""
        centre, top_yaw = self.tabletop()
        hand_yaw = _wrap_quarter(top_yaw)
        above = collar()
        yield from self.move([above[0], above[1], 0.10], yaw=hand_yaw, grip=OPEN, tol=0.008)
        above = collar()
        yield from self.move([above[0], above[1], COLLAR_GRASP_HEIGHT], tol=0.004)
        yield from self.hold(6, grip=CLOSED)

        # The grip, in the plate's frame, fixes where the hand must be for any plate pose.
        centre, top_yaw = self.tabletop()
        tcp, _ = self.world.tcp_pose()
        grip_local = yaw_matrix(top_yaw)[:2, :2].T @ (tcp[:2] - centre[:2])
        grip_yaw = self._yaw - top_yaw
        corner = self.corner()
        final_yaw = top_yaw - _wrap_quarter(top_yaw) if square_up else top_yaw
        waypoints = [
            (np.minimum(centre[:2], corner - sweep), top_yaw),
            (np.minimum(centre[:2], corner - sweep), final_yaw),
            (corner - half - 0.015 - self.push_shortfall, final_yaw),
            (corner - half + 0.003 - self.push_shortfall, final_yaw),
        ]
        plate_xy, plate_yaw = centre[:2].copy(), top_yaw
        for goal_xy, goal_yaw in waypoints:
            n = int(
                np.ceil(max(np.linalg.norm(goal_xy - plate_xy) / 0.01, abs(goal_yaw - plate_yaw) / 0.08, 1))
            )
            for k in range(1, n + 1):
                xy = plate_xy + (goal_xy - plate_xy) * k / n
                yaw = plate_yaw + (goal_yaw - plate_yaw) * k / n
                hand = xy + yaw_matrix(yaw)[:2, :2] @ grip_local
                yield self.action([hand[0], hand[1], COLLAR_GRASP_HEIGHT], yaw + grip_yaw, CLOSED)
            plate_xy, plate_yaw = goal_xy, goal_yaw
        yield from self.hold(3)
        yield from self.hold(3, grip=OPEN)
        lift = self._target.copy()
        lift[2] = 0.10
        yield from self.move(lift, tol=0.01)

    def release(self, rise: float = 0.08) -> Iterator[np.ndarray]:
        yield from self.move(self._target + [0, 0, rise], grip=OPEN)


class OneLegExpert(FixtureExpert):
    task_type = OneLegTask
    task: OneLegTask

    def leg_top(self, leg: int) -> np.ndarray:
        return self.column_top(self.task.leg_ids[leg], pieces.LEG_HALF_LENGTH)

    def leg_bottom(self, leg: int) -> np.ndarray:
        d = self.world.data
        return 2 * d.xpos[self.task.leg_ids[leg]] - self.leg_top(leg)

    def leg_grasp(self, leg: int) -> np.ndarray:
        top = self.leg_top(leg)
        return np.array([top[0], top[1], top[2] - GRASP_BELOW_TOP])

    def socket_world(self, socket: int) -> np.ndarray:
        d = self.world.data
        rot = d.xmat[self.task.tabletop_id].reshape(3, 3)
        local = np.array([*pieces.SOCKETS[socket], pieces.FLOOR_TOP])
        return d.xpos[self.task.tabletop_id] + rot @ local

    # --- the script ---------------------------------------------------------------------------
    def script(self) -> Iterator[np.ndarray]:
        collar = int(np.argmin([np.linalg.norm(self.socket_world(j)[:2]) for j in range(4)]))
        yield from self.push_into_corner(
            lambda: self.socket_world(collar),
            pieces.TABLETOP_HALF,
            sweep=pieces.TABLETOP_HALF * np.sqrt(2) + 0.012,
            square_up=True,
        )
        socket = self.choose_socket()
        leg = self.choose_leg(socket)
        yield from self.pick(lambda: self.leg_grasp(leg))
        yield from self.seat(
            lambda: self.leg_bottom(leg),
            lambda: self.socket_world(socket),
            lambda: self.task.threads.engaged[leg] == socket,
        )
        yield from self.twist_in(
            lambda: self.leg_grasp(leg), lambda: self.task.threads.screw_fraction(self.world.data, socket)
        )
        yield from self.release()
        while True:
            yield from self.hold(1)

    def choose_socket(self) -> int:
        """The socket farthest from the fixture walls, so the fingers have room."""
        corner = self.corner()
        scores = [np.sum(self.socket_world(j)[:2] - corner) for j in range(4)]
        return int(np.argmin(scores))

    def choose_leg(self, socket: int) -> int:
        target = self.socket_world(socket)[:2]
        dists = [np.linalg.norm(self.leg_top(i)[:2] - target) for i in range(pieces.N_LEGS)]
        return int(np.argmin(dists))


class RoundTableExpert(FixtureExpert):
    task_type = RoundTableTask
    task: RoundTableTask

    def leg_grasp(self) -> np.ndarray:
        top = self.column_top(self.task.leg_id, rt.LEG_HALF_LENGTH)
        return np.array([top[0], top[1], top[2] - GRASP_BELOW_TOP])

    def base_grasp(self) -> np.ndarray:
        """Over the base's hub as over a tabletop collar: the pads hold the hub clear of the disc."""
        d = self.world.data
        axis = d.xmat[self.task.base_id].reshape(3, 3)[:, 2]
        return d.xpos[self.task.base_id] + (rt.BASE_HALF + rt.BASE_HUB_HEIGHT + PAD_CLEARANCE) * axis

    def fraction(self, site: int) -> float:
        return self.task.threads.screw_fraction(self.world.data, site)

    def script(self) -> Iterator[np.ndarray]:
        task, threads = self.task, self.task.threads
        # The hand grips the tabletop's hub (the leg's thread site) to push the plate; a disc needs no
        # squaring.
        yield from self.push_into_corner(
            lambda: self.seat_world(0), rt.TABLETOP_RADIUS, sweep=rt.TABLETOP_RADIUS + 0.012, square_up=False
        )
        yield from self.pick(self.leg_grasp)
        yield from self.seat(
            lambda: self.end_world(task.LEG),
            lambda: self.seat_world(0),
            lambda: threads.engaged[task.LEG] == 0,
        )
        yield from self.twist_in(self.leg_grasp, lambda: self.fraction(0))
        yield from self.release()
        yield from self.pick(self.base_grasp, width=0.065)
        # The leg's top end meets the cap 2.7 cm up the base's hole: hover with the disc clear of it.
        clear = rt.BASE_SEAT + rt.BASE_HALF + 0.008
        yield from self.seat(
            lambda: self.end_world(task.BASE),
            lambda: self.seat_world(1),
            lambda: threads.engaged[task.BASE] == 1,
            heights=((clear + 0.03, 0.004, 60), (clear, 0.002, 40)),
        )
        yield from self.twist_in(self.base_grasp, lambda: self.fraction(1), open_width=0.065)
        yield from self.release()
        while True:
            yield from self.hold(1)


class LampExpert(Expert):
    """Pick the standing bulb, seat it in the base's socket and screw it down (twist-release-regrasp),
    then pick the hood by its knob and lower it over the bulb until it rests on the base."""

    def __init__(self, env: FurnitureEnv, **kwargs):
        super().__init__(env, **kwargs)
        if not isinstance(env.furniture_task, LampTask):
            raise ValueError(f"LampExpert needs the lamp task, got {env.furniture_task.name}")
        self.task: LampTask = env.furniture_task

    # --- true state -------------------------------------------------------------------------
    def _on_body(self, body: int, local) -> np.ndarray:
        d = self.world.data
        return d.xpos[body] + d.xmat[body].reshape(3, 3) @ np.asarray(local, dtype=float)

    def bulb_top(self) -> np.ndarray:
        return self._on_body(self.task.bulb_id, [0.0, 0.0, lamp.BULB_END])

    def bulb_bottom(self) -> np.ndarray:
        return self._on_body(self.task.bulb_id, [0.0, 0.0, -lamp.BULB_END])

    def socket_seat(self) -> np.ndarray:
        return self._on_body(self.task.base_id, lamp.BULB_SITE.pos)

    def base_top(self) -> np.ndarray:
        return self._on_body(self.task.base_id, [0.0, 0.0, lamp.BASE_HALF_HEIGHT])

    def knob_top(self) -> np.ndarray:
        return self._on_body(self.task.hood_id, [0.0, 0.0, lamp.HOOD_TOP])

    def hood_rim(self) -> np.ndarray:
        return self.world.data.xpos[self.task.hood_id].copy()

    def bulb_grasp(self) -> np.ndarray:
        return self.bulb_top() - [0.0, 0.0, LAMP_BULB_GRASP_BELOW_TOP]

    # --- the script ---------------------------------------------------------------------------
    def script(self) -> Iterator[np.ndarray]:
        threads = self.task.threads
        yield from self.pick(self.bulb_grasp, carry=LAMP_BULB_CARRY, width=0.055)
        yield from self.seat(self.bulb_bottom, self.socket_seat, lambda: threads.engaged[0] == 0)
        cycles = int(np.ceil(lamp.BULB_SITE.spin / TWIST)) + 3
        yield from self.twist_in(
            self.bulb_grasp, lambda: threads.screw_fraction(self.world.data, 0), cycles=cycles
        )
        yield from self.hold(3, grip=OPEN)
        yield from self.move(self._target + [0, 0, 0.06], tol=0.01)

        yield from self.pick(
            lambda: self.knob_top() - [0.0, 0.0, LAMP_KNOB_GRASP_BELOW_TOP],
            carry=LAMP_HOOD_CARRY,
            width=0.05,
            yaw=self._yaw,
        )
        yield from self.seat(self.hood_rim, self.base_top, self.task.hood_seated, heights=LAMP_HOOD_STAGES)
        yield from self.hold(4, grip=OPEN)
        yield from self.move(self._target + [0, 0, 0.08], tol=0.01)
        while True:
            yield from self.hold(1)


class ReachExpert(Expert):
    def __init__(self, env: FurnitureEnv, **kwargs):
        super().__init__(env, **kwargs)
        if not isinstance(env.furniture_task, ReachTask):
            raise ValueError(f"ReachExpert needs the reach task, got {env.furniture_task.name}")
        self.task: ReachTask = env.furniture_task

    def script(self) -> Iterator[np.ndarray]:
        yield from self.move(self.task.target(), yaw=0.0, grip=OPEN, tol=0.003, budget=1000)
        while True:
            yield from self.hold(1)


def _wrap_quarter(angle: float) -> float:
    """An angle modulo 90 degrees, in [-45, 45) degrees: a square looks the same every quarter turn."""
    return (angle + np.pi / 4) % (np.pi / 2) - np.pi / 4


EXPERTS = {
    "one_leg": OneLegExpert,
    "round_table": RoundTableExpert,
    "lamp": LampExpert,
    "reach": ReachExpert,
}


def make_expert(env: FurnitureEnv, **kwargs) -> Expert:
    """The task's expert; `kwargs` go to its constructor (e.g. `push_shortfall` for the fixture tasks)."""
    name = env.furniture_task.name
    if name not in EXPERTS:
        raise ValueError(f"No scripted expert for task {name!r}; experts exist for: {', '.join(EXPERTS)}")
    return EXPERTS[name](env, **kwargs)
