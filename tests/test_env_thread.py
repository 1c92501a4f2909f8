"""The screw threads: a part engages only when seated, and moves along the thread only by being turned.

one_leg: a leg in a tabletop socket. round_table: the leg in the tabletop's hub, then the base onto a
thread site on the leg's own end.
"""

import mujoco
import numpy as np
import pytest

from lerobot_korr.envs import pieces
from lerobot_korr.envs import round_table_pieces as rt
from lerobot_korr.envs.furniture_env import FurnitureEnv
from lerobot_korr.envs.thread import THREAD_PITCH, THREAD_TRAVEL


def _seat(env: FurnitureEnv, part: int, site: int, offset=(0.0, 0.0), lift: float = 0.0) -> None:
    """Teleport a mating part, aligned with a thread site's axis, so its mating end sits on the site's seat
    (plus an offset across the axis and a lift along it); the arm stays out of the way."""
    threads, data, model = env.furniture_task.threads, env.world.data, env.world.model
    host = threads.hosts[site]
    rot = data.xmat[host].reshape(3, 3)
    seat = data.xpos[host] + rot @ (threads.site_pos[site] + [*offset, lift])
    body = threads.bodies[part]
    joint = model.body_jntadr[body]
    adr, dof = model.jnt_qposadr[joint], model.jnt_dofadr[joint]
    data.qpos[adr : adr + 3] = seat - threads.parts[part].end * rot[:, 2]
    data.qpos[adr + 3 : adr + 7] = data.xquat[host]
    data.qvel[dof : dof + 6] = 0.0
    mujoco.mj_forward(model, data)
    env.furniture_task.after_step()


def _apply(env: FurnitureEnv, part: int, wrench, seconds: float) -> None:
    data = env.world.data
    body = env.furniture_task.threads.bodies[part]
    for _ in range(int(seconds / env.world.model.opt.timestep)):
        data.xfrc_applied[body] = wrench
        mujoco.mj_step(env.world.model, data)
    data.xfrc_applied[body] = 0.0


def _in_corner(task: str, half: float) -> FurnitureEnv:
    """The tabletop flush in the fixture corner, as the task's first phase leaves it."""
    env = FurnitureEnv(task=task, randomness="low")
    env.reset(seed=0)
    model, data = env.world.model, env.world.data
    corner = data.mocap_pos[env.furniture_task.fixture_mocap][:2]
    adr = model.jnt_qposadr[model.joint("tabletop_free").id]
    data.qpos[adr : adr + 2] = corner - half - 0.0005
    data.qpos[adr + 3 : adr + 7] = [1, 0, 0, 0]
    mujoco.mj_forward(model, data)
    return env


@pytest.fixture
def env():
    return _in_corner("one_leg", pieces.TABLETOP_HALF)


def _push_twist_stop(env: FurnitureEnv, part: int, site: int) -> None:
    """A seated, engaged part: a hard push and unscrewing torque at the stop do nothing; a clockwise twist
    turns it and it moves along the thread by the pitch per turn."""
    threads, data, task = env.furniture_task.threads, env.world.data, env.furniture_task
    z0 = data.qpos[threads.slide_qpos[site]]
    end0, _ = threads.end_in_site(data, part, site)
    _apply(env, part, [0, 0, -50.0, 0, 0, 0], seconds=1.0)  # a hard 50 N push, no twist
    # Neither turned nor descended (in either direction): under 0.5 % of a turn and 0.2 mm, 4 % of the travel.
    assert abs(threads.screw_fraction(data, site)) < 0.005
    assert abs(data.qpos[threads.slide_qpos[site]] - z0) < 0.04 * THREAD_TRAVEL
    end, _ = threads.end_in_site(data, part, site)
    assert abs(end[2] - end0[2]) < 0.04 * THREAD_TRAVEL  # the part itself, not only the nut
    assert not task.is_success()
    # Counter-clockwise (unscrewing) torque at the top stop does nothing either: the thread does not turn
    # backwards past its stop.
    _apply(env, part, [0, 0, 0, 0, 0, 0.5], seconds=0.5)
    assert abs(threads.screw_fraction(data, site)) < 0.005
    assert abs(data.qpos[threads.slide_qpos[site]] - z0) < 0.04 * THREAD_TRAVEL
    assert not task.is_success()
    # A clockwise twist turns the thread, and the part descends by the pitch per turn.
    _apply(env, part, [0, 0, 0, 0, 0, -0.4], seconds=1.0)
    turned = -data.qpos[threads.spin_qpos[site]]
    descent = -(data.qpos[threads.slide_qpos[site]] - z0)
    assert turned > 1.0
    assert descent == pytest.approx(turned / (2 * np.pi) * THREAD_PITCH, rel=0.15)
    end, _ = threads.end_in_site(data, part, site)
    assert end0[2] - end[2] == pytest.approx(descent, abs=3e-4)


def _screw_down(env: FurnitureEnv, part: int, site: int) -> None:
    threads, data = env.furniture_task.threads, env.world.data
    for _ in range(12):
        _apply(env, part, [0, 0, 0, 0, 0, -0.5], seconds=0.25)
        if threads.screw_fraction(data, site) > 0.95:
            break
    assert 0.95 < threads.screw_fraction(data, site) < 1.01  # and stopped at the end of the thread


def test_seated_leg_engages_and_off_axis_or_raised_leg_does_not(env):
    threads = env.furniture_task.threads
    _seat(env, part=1, site=2, lift=0.01)
    assert threads.engaged[1] == -1  # 1 cm above the floor: not seated
    _seat(env, part=1, site=2, offset=(0.006, 0.0))
    assert threads.engaged[1] == -1  # 6 mm off the axis
    _seat(env, part=1, site=2)
    assert threads.engaged[1] == 2
    # Engaging writes the current pose into the weld: nothing jumps.
    before = env.world.data.xpos[env.furniture_task.leg_ids[1]].copy()
    mujoco.mj_step(env.world.model, env.world.data, nstep=50)
    np.testing.assert_allclose(env.world.data.xpos[env.furniture_task.leg_ids[1]], before, atol=1.5e-3)


def test_pressing_down_does_not_screw_but_turning_does(env):
    _seat(env, part=0, site=1)
    assert env.furniture_task.threads.engaged[0] == 1
    _push_twist_stop(env, part=0, site=1)


def test_full_turn_with_pose_in_tolerance_is_success(env):
    _seat(env, part=3, site=0)
    assert not env.furniture_task.is_success()
    _screw_down(env, part=3, site=0)
    assert env.furniture_task.assembled_leg() == (3, 0)
    assert env.furniture_task.is_success()


def test_round_table_leg_then_base_push_twist_stop_and_rewards():
    env = _in_corner("round_table", rt.TABLETOP_RADIUS)
    task = env.furniture_task
    leg, base = task.LEG, task.BASE
    threads = task.threads
    # The base does not fit the tabletop's hub (then it goes back where it was, out of the way).
    start = env.world.data.qpos.copy()
    _seat(env, part=base, site=0)
    assert threads.engaged[base] == -1
    env.world.data.qpos[:] = start
    mujoco.mj_forward(env.world.model, env.world.data)
    _seat(env, part=leg, site=0, lift=0.01)
    assert threads.engaged[leg] == -1  # 1 cm above the hub's floor: not seated
    _seat(env, part=leg, site=0)
    assert threads.engaged[leg] == 0
    _push_twist_stop(env, part=leg, site=0)
    _screw_down(env, part=leg, site=0)
    assert task.assembled().tolist() == [True, False] and not task.is_success()
    assert task.reward(False) == 1.0 and task.reward(False) == 0.0  # once per assembly

    _seat(env, part=base, site=1, offset=(0.006, 0.0))
    assert threads.engaged[base] == -1  # 6 mm off the leg's axis
    _seat(env, part=base, site=1)
    assert threads.engaged[base] == 1
    _push_twist_stop(env, part=base, site=1)
    _screw_down(env, part=base, site=1)
    assert task.assembled().tolist() == [True, True] and task.is_success()
    assert task.reward(True) == 1.0
    # Turning the base did not unscrew the leg.
    assert threads.screw_fraction(env.world.data, 0) > 0.95
