"""The screw thread: a leg engages only when seated, and descends only by being turned."""

import mujoco
import numpy as np
import pytest

from lerobot_korr.envs import pieces
from lerobot_korr.envs.furniture_env import FurnitureEnv
from lerobot_korr.envs.thread import THREAD_PITCH, THREAD_TRAVEL


def _seat_leg(env: FurnitureEnv, leg: int, socket: int, offset=(0.0, 0.0), lift: float = 0.0) -> None:
    """Teleport a leg upright onto a socket's floor (plus an offset), with the arm out of the way."""
    task, data = env.furniture_task, env.world.data
    top = data.xpos[task.tabletop_id]
    rot = data.xmat[task.tabletop_id].reshape(3, 3)
    local = np.array([*(pieces.SOCKETS[socket] + offset), pieces.FLOOR_TOP + pieces.LEG_HALF_LENGTH + lift])
    adr = task.leg_qpos[leg]
    data.qpos[adr : adr + 3] = top + rot @ local
    data.qpos[adr + 3 : adr + 7] = data.xquat[task.tabletop_id]
    mujoco.mj_forward(env.world.model, data)
    task.after_step()


def _apply(env: FurnitureEnv, leg: int, wrench, seconds: float) -> None:
    data = env.world.data
    body = env.furniture_task.leg_ids[leg]
    for _ in range(int(seconds / env.world.model.opt.timestep)):
        data.xfrc_applied[body] = wrench
        mujoco.mj_step(env.world.model, data)
    data.xfrc_applied[body] = 0.0


@pytest.fixture
def env():
    """The tabletop squared up in the fixture corner, as the task's first phase leaves it."""
    env = FurnitureEnv(randomness="low")
    env.reset(seed=0)
    task, data = env.furniture_task, env.world.data
    corner = data.mocap_pos[task.fixture_mocap][:2]
    adr = task.tabletop_qpos
    data.qpos[adr : adr + 2] = corner - pieces.TABLETOP_HALF - 0.0005
    data.qpos[adr + 3 : adr + 7] = [1, 0, 0, 0]
    mujoco.mj_forward(env.world.model, data)
    return env


def test_seated_leg_engages_and_off_axis_or_raised_leg_does_not(env):
    threads = env.furniture_task.threads
    _seat_leg(env, leg=1, socket=2, lift=0.01)
    assert threads.engaged[1] == -1  # 1 cm above the floor: not seated
    _seat_leg(env, leg=1, socket=2, offset=(0.006, 0.0))
    assert threads.engaged[1] == -1  # 6 mm off the axis
    _seat_leg(env, leg=1, socket=2)
    assert threads.engaged[1] == 2
    # Engaging writes the current pose into the weld: nothing jumps.
    before = env.world.data.xpos[env.furniture_task.leg_ids[1]].copy()
    mujoco.mj_step(env.world.model, env.world.data, nstep=50)
    np.testing.assert_allclose(env.world.data.xpos[env.furniture_task.leg_ids[1]], before, atol=1.5e-3)


def test_pressing_down_does_not_screw_but_turning_does(env):
    threads, data = env.furniture_task.threads, env.world.data
    _seat_leg(env, leg=0, socket=1)
    assert threads.engaged[0] == 1
    z0 = data.qpos[threads.slide_qpos[1]]
    end0, _ = threads.end_in_site(data, 0, 1)
    _apply(env, 0, [0, 0, -50.0, 0, 0, 0], seconds=1.0)  # a hard 50 N push, no twist
    # Neither turned nor descended (in either direction): under 0.5 % of a turn and 0.2 mm, 4 % of the travel.
    assert abs(threads.screw_fraction(data, 1)) < 0.005
    assert abs(data.qpos[threads.slide_qpos[1]] - z0) < 0.04 * THREAD_TRAVEL
    end, _ = threads.end_in_site(data, 0, 1)
    assert abs(end[2] - end0[2]) < 0.04 * THREAD_TRAVEL  # the leg itself, not only the nut
    assert not env.furniture_task.is_success()
    # Counter-clockwise (unscrewing) torque at the top stop does nothing either: the thread does not turn
    # backwards past its stop.
    _apply(env, 0, [0, 0, 0, 0, 0, 0.5], seconds=0.5)
    assert abs(threads.screw_fraction(data, 1)) < 0.005
    assert abs(data.qpos[threads.slide_qpos[1]] - z0) < 0.04 * THREAD_TRAVEL
    assert not env.furniture_task.is_success()
    # A clockwise twist turns the thread, and the leg descends by the pitch per turn.
    _apply(env, 0, [0, 0, 0, 0, 0, -0.4], seconds=1.0)
    turned = -data.qpos[threads.spin_qpos[1]]
    descent = -(data.qpos[threads.slide_qpos[1]] - z0)
    assert turned > 1.0
    assert descent == pytest.approx(turned / (2 * np.pi) * THREAD_PITCH, rel=0.15)


def test_full_turn_with_pose_in_tolerance_is_success(env):
    threads, data = env.furniture_task.threads, env.world.data
    _seat_leg(env, leg=3, socket=0)
    assert not env.furniture_task.is_success()
    for _ in range(12):
        _apply(env, 3, [0, 0, 0, 0, 0, -0.5], seconds=0.25)
        if threads.screw_fraction(data, 0) > 0.95:
            break
    assert threads.screw_fraction(data, 0) > 0.95
    assert env.furniture_task.assembled_leg() == (3, 0)
    assert env.furniture_task.is_success()
