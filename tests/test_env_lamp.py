"""The lamp task: its env contract, the bulb's thread (push, twist, stop), the hood's seat, the sparse
reward per assembly, the expert, and the task through LeRobot."""

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import preprocess_observation

from lerobot_korr.envs import FurnitureEnvConfig
from lerobot_korr.envs import lamp_pieces as lamp
from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import FurnitureEnv
from lerobot_korr.envs.tasks import TASKS

STATE_WIDTH = 7 * 4  # base, bulb, hood, fixture


@pytest.fixture
def env():
    env = FurnitureEnv(task="lamp", randomness="low")
    env.reset(seed=0)
    return env


def _seat_bulb(env: FurnitureEnv, lift: float = 0.0, beside: float = 0.0) -> None:
    """Teleport the bulb upright onto the socket floor (raised by `lift`, or `beside` the base on the
    table), the arm out of the way, and let the task look for engagement."""
    task, data = env.furniture_task, env.world.data
    rot = data.xmat[task.base_id].reshape(3, 3)
    local = np.array([0.0, 0.0, lamp.SOCKET_FLOOR_TOP + lamp.BULB_END + lift])
    pos = data.xpos[task.base_id] + rot @ local
    if beside:
        pos = np.array([pos[0], pos[1] - beside, lamp.BULB_END])
    task.set_free_pose(lamp.BULB_BODY, pos, data.xquat[task.base_id])
    mujoco.mj_forward(env.world.model, data)
    task.after_step()


def _apply(env: FurnitureEnv, body: int, wrench, seconds: float) -> None:
    data = env.world.data
    for _ in range(int(seconds / env.world.model.opt.timestep)):
        data.xfrc_applied[body] = wrench
        mujoco.mj_step(env.world.model, data)
        env.furniture_task.after_step()
    data.xfrc_applied[body] = 0.0


def _screw_down(env: FurnitureEnv) -> None:
    task = env.furniture_task
    for _ in range(40):
        _apply(env, task.bulb_id, [0, 0, 0, 0, 0, -0.3], seconds=0.25)
        if task.threads.screw_fraction(env.world.data, 0) > 0.99:
            return


def _drop_hood(env: FurnitureEnv, height: float) -> None:
    """The hood upright over the socket axis, its rim `height` above the base's top; then let it settle."""
    task, data = env.furniture_task, env.world.data
    rot = data.xmat[task.base_id].reshape(3, 3)
    pos = data.xpos[task.base_id] + rot @ np.array([0.0, 0.0, lamp.BASE_HALF_HEIGHT + height])
    task.set_free_pose(lamp.HOOD_BODY, pos, data.xquat[task.base_id])
    mujoco.mj_forward(env.world.model, data)
    _apply(env, task.hood_id, np.zeros(6), seconds=1.0)


def test_check_env_and_the_state_layout():
    env = FurnitureEnv(task="lamp", obs_type="pixels_state", observation_width=64, observation_height=48)
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=3)
    assert obs["agent_pos"].shape == (16,) and obs["environment_state"].shape == (STATE_WIDTH,)
    assert not info["is_success"] and env.episode_length == 1000 and env.task == "lamp"
    assert env.action_space.shape == (10,) and obs["pixels"].std() > 5
    rows = obs["environment_state"].reshape(4, 7)
    assert env.furniture_task.state_bodies == ("lamp_base", "lamp_bulb", "lamp_hood", "fixture")
    for row, body in zip(rows, env.furniture_task.state_bodies, strict=True):
        bid = env.world.model.body(body).id
        np.testing.assert_allclose(row[:3], env.world.data.xpos[bid], atol=1e-6)
        np.testing.assert_allclose(row[3:], env.world.data.xquat[bid], atol=1e-6)
    # The parts start on the table: the base and the hood's rim on it, the bulb standing.
    assert rows[0, 2] == pytest.approx(lamp.BASE_HALF_HEIGHT, abs=1e-4)
    assert rows[1, 2] == pytest.approx(lamp.BULB_END, abs=1e-4) and rows[2, 2] == pytest.approx(0.0, abs=1e-4)


@pytest.mark.parametrize("level", ["low", "med", "high"])
def test_placement_keeps_the_parts_apart_and_follows_the_level(level):
    env = FurnitureEnv(task="lamp", randomness=level)
    spread = []
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        xy = obs["environment_state"].reshape(4, 7)[:3, :2]
        assert np.linalg.norm(xy[1] - xy[2]) >= 0.10
        assert np.linalg.norm(xy[0] - xy[1]) >= 0.13 and np.linalg.norm(xy[0] - xy[2]) >= 0.13
        # Nothing starts inside anything: the first physics step moves no part by more than a millimetre.
        before = obs["environment_state"].reshape(4, 7)[:3, :3].copy()
        mujoco.mj_step(env.world.model, env.world.data, nstep=25)
        np.testing.assert_allclose(
            env.world.data.xpos[env.furniture_task.state_body_ids[:3]], before, atol=1e-3
        )
        spread.append(xy[1])
    assert np.ptp(np.array(spread), axis=0).min() > {"low": 0.01, "med": 0.04, "high": 0.06}[level]


def test_same_seed_same_trajectory_and_different_seed_differs():
    def rollout(seed):
        env = FurnitureEnv(task="lamp")
        obs, _ = env.reset(seed=seed)
        expert = make_expert(env)
        expert.reset()
        states = []
        for _ in range(40):
            obs, *_ = env.step(expert.act())
            states.append(np.concatenate([obs["agent_pos"], obs["environment_state"]]))
        return np.array(states)

    a, b, c = rollout(4), rollout(4), rollout(5)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_disturbances_push_the_parts_seeded():
    def rollout(disturbance):
        env = FurnitureEnv(task="lamp", randomness="med", disturbance=disturbance)
        obs, _ = env.reset(seed=2)
        hold = np.concatenate([obs["agent_pos"][:9], [-1.0]]).astype(np.float32)
        return np.array([env.step(hold)[0]["environment_state"] for _ in range(10)])

    calm, shaken, again = rollout(False), rollout(True), rollout(True)
    assert np.abs(calm[-1, :21] - shaken[-1, :21]).max() > 1e-4
    np.testing.assert_array_equal(shaken, again)
    np.testing.assert_array_equal(calm[:, 21:], shaken[:, 21:])  # the fixture never moves


def test_the_bulb_engages_only_when_seated_in_the_socket(env):
    threads = env.furniture_task.threads
    _seat_bulb(env, lift=0.01)
    assert threads.engaged[0] == -1  # 1 cm above the floor
    _seat_bulb(env, beside=0.12)
    assert threads.engaged[0] == -1  # standing on the table beside the base
    _seat_bulb(env)
    assert threads.engaged[0] == 0
    before = env.world.data.xpos[env.furniture_task.bulb_id].copy()
    mujoco.mj_step(env.world.model, env.world.data, nstep=50)
    np.testing.assert_allclose(env.world.data.xpos[env.furniture_task.bulb_id], before, atol=1.5e-3)


def test_push_does_not_screw_twist_does_and_the_stops_hold(env):
    task, data = env.furniture_task, env.world.data
    threads = task.threads
    _seat_bulb(env)
    end0, _ = threads.end_in_site(data, 0, 0)
    _apply(env, task.bulb_id, [0, 0, -100.0, 0, 0, 0], seconds=1.0)  # a hard push, no twist
    assert threads.screw_fraction(data, 0) < 0.02
    assert not task.bulb_screwed() and not task.is_success()
    # The push only strained the thread's stiff coupling (2 mm at 100 N); let go, the bulb is where it was.
    _apply(env, task.bulb_id, np.zeros(6), seconds=0.3)
    assert threads.end_in_site(data, 0, 0)[0][2] - end0[2] > -0.0007
    assert threads.screw_fraction(data, 0) < 0.02 and not task.is_success()
    # Unscrewing torque at the top stop turns nothing and lifts nothing.
    _apply(env, task.bulb_id, [0, 0, 0, 0, 0, 0.5], seconds=0.5)
    assert threads.screw_fraction(data, 0) > -0.01
    assert threads.end_in_site(data, 0, 0)[0][2] < end0[2] + 0.001
    # A clockwise twist turns it, and it descends by the pitch per turn.
    _apply(env, task.bulb_id, [0, 0, 0, 0, 0, -0.3], seconds=0.2)
    turned = threads.screw_fraction(data, 0) * lamp.BULB_SITE.spin
    descent = end0[2] - threads.end_in_site(data, 0, 0)[0][2]
    assert 1.0 < turned < 0.9 * lamp.BULB_SITE.spin
    assert descent == pytest.approx(turned / (2 * np.pi) * lamp.BULB_THREAD_PITCH, rel=0.15)
    # Screwed down: two full turns, the bottom stop holds against more twisting, and backing it off undoes it.
    _screw_down(env)
    _apply(env, task.bulb_id, [0, 0, 0, 0, 0, -0.5], seconds=0.5)
    assert threads.screw_fraction(data, 0) == pytest.approx(1.0, abs=0.01)
    assert end0[2] - threads.end_in_site(data, 0, 0)[0][2] == pytest.approx(lamp.BULB_THREAD_TRAVEL, abs=1e-3)
    assert task.bulb_screwed()
    _apply(env, task.bulb_id, [0, 0, 0, 0, 0, 0.3], seconds=0.5)
    assert threads.screw_fraction(data, 0) < 0.9 and not task.bulb_screwed()


def test_hood_over_a_bulb_not_screwed_down_does_not_seat(env):
    task = env.furniture_task
    _seat_bulb(env)
    _drop_hood(env, height=0.03)
    rim, _ = task.hood_in_base()
    # The bulb holds the hood up by what the thread has yet to travel, less the clearance.
    assert rim[2] == pytest.approx(lamp.BULB_THREAD_TRAVEL - lamp.HOOD_CLEARANCE, abs=1e-3)
    assert not task.hood_seated() and not task.is_success()
    # Pressing the hood down hard does not drive the bulb down the thread.
    _apply(env, task.hood_id, [0, 0, -60.0, 0, 0, 0], seconds=1.0)
    assert task.threads.screw_fraction(env.world.data, 0) < 0.02
    _apply(env, task.hood_id, np.zeros(6), seconds=0.5)
    assert not task.hood_seated() and not task.is_success()


def test_hood_seats_over_a_screwed_bulb_and_the_reward_counts_each_assembly(env):
    task = env.furniture_task
    _seat_bulb(env)
    _screw_down(env)
    assert task.bulb_screwed() and not task.is_success()
    assert task.reward(False) == 1.0  # the bulb's assembly, once
    assert task.reward(False) == 0.0
    _drop_hood(env, height=0.03)
    rim, axis_cos = task.hood_in_base()
    assert abs(rim[2]) < 5e-4 and axis_cos > 0.999
    assert task.hood_seated() and task.is_success()
    assert task.reward(True) == 1.0
    # A hood on the table next to the base is not seated.
    task.set_free_pose(lamp.HOOD_BODY, env.world.data.xpos[task.base_id] + [0, -0.15, -0.02], [1, 0, 0, 0])
    mujoco.mj_forward(env.world.model, env.world.data)
    assert not task.hood_seated()


def test_the_arm_cannot_drive_the_bulb_through_the_base():
    """Parts do not pass through each other at the speeds the controller commands: the bulb, carried by
    the expert, rammed down at full speed onto the base's plate beside the socket."""
    env = FurnitureEnv(task="lamp", randomness="low")
    env.reset(seed=0)
    expert = make_expert(env)
    expert.reset()
    for action in expert.pick(expert.bulb_grasp, carry=0.22):
        env.step(action)
    beside = expert.socket_seat() + [0.0, 0.0, lamp.BASE_HALF_HEIGHT] + [0.03, 0.0, 0.0]
    offset = expert.world.tcp_pose()[0] - expert.bulb_bottom()
    for action in expert.move(beside + offset + [0, 0, 0.03], budget=60):
        env.step(action)
    tcp = env.world.tcp_pose()[0]
    ram = expert.action([tcp[0], tcp[1], 0.005], expert._yaw, 1.0)
    data = env.world.data
    for _ in range(15):
        env.step(ram)
        assert max([-data.contact[i].dist for i in range(data.ncon)] + [0.0]) < 0.004
    task = env.furniture_task
    assert task.threads.engaged[0] == -1 and not task.is_success()


def test_expert_completes_the_lamp():
    env = FurnitureEnv(task="lamp", randomness="low")
    obs, info = env.reset(seed=0)
    expert = make_expert(env)
    expert.reset()
    rewards = []
    for _ in range(env.episode_length):
        obs, reward, terminated, truncated, info = env.step(expert.act())
        rewards.append(reward)
        if terminated or truncated:
            break
    assert info["is_success"] and terminated and not truncated
    assert sum(rewards) == 2.0 and rewards[-1] == 1.0  # the bulb earlier, the hood on the last step
    task = env.furniture_task
    # Two full turns of real turning, several regrasps, and the bulb at the bottom of its thread.
    assert task.threads.screw_fraction(env.world.data, 0) > 0.99
    assert task.bulb_screwed() and task.hood_seated()


@pytest.mark.slow
# med only: the issue asks the lamp expert for low and med; at high it is unmeasured (seed 3 fails).
@pytest.mark.parametrize(("level", "seed"), [("med", 1), ("med", 2), ("med", 3)])
def test_expert_completes_the_lamp_at_wider_randomness(level, seed):
    env = FurnitureEnv(task="lamp", randomness=level)
    env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    for _ in range(env.episode_length):
        *_, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
    assert info["is_success"]


def test_unknown_task_names_the_valid_ones_including_lamp():
    assert "lamp" in TASKS
    with pytest.raises(ValueError, match=r"valid tasks: .*lamp"):
        FurnitureEnv(task="lamps")
    with pytest.raises(ValueError, match=r"valid tasks: .*lamp"):
        FurnitureEnvConfig(task="lamps")


def test_lerobot_factory_builds_lamp_envs():
    cfg = make_env_config("furniture", task="lamp", randomness="med", episode_length=3)
    assert cfg.features["environment_state"].shape == (STATE_WIDTH,)
    vec = make_env(cfg, n_envs=2)["furniture"][0]
    obs, _ = vec.reset(seed=[0, 1])
    batch = preprocess_observation(obs)
    assert batch["observation.environment_state"].shape == (2, STATE_WIDTH)
    assert list(vec.call("task")) == ["lamp", "lamp"]
    action = np.concatenate([obs["agent_pos"][:, :9], -np.ones((2, 1))], axis=1)
    for _ in range(3):
        obs, reward, terminated, truncated, info = vec.step(action)
    assert truncated.all() and not info["is_success"].any() and not reward.any()
    vec.close()
