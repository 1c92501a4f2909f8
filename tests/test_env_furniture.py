"""The furniture env's gymnasium contract, determinism, disturbances, the expert, and bad input."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import WORKSPACE_HIGH, WORKSPACE_LOW, FurnitureEnv
from lerobot_korr.envs.rotations import GRIPPER_DOWN, matrix_from_rot6d, rot6d_from_matrix, yaw_matrix
from lerobot_korr.envs.thread import THREAD_TRAVEL


def _hold_action(obs: dict) -> np.ndarray:
    return np.concatenate([obs["agent_pos"][:9], [-1.0]]).astype(np.float32)


def _rollout(env: FurnitureEnv, seed: int, steps: int) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    states = [np.concatenate([obs["agent_pos"], obs["environment_state"]])]
    for _ in range(steps):
        obs, *_ = env.step(expert.act())
        states.append(np.concatenate([obs["agent_pos"], obs["environment_state"]]))
    return np.array(states)


def test_check_env_passes():
    env = FurnitureEnv(obs_type="pixels_state", observation_width=64, observation_height=48)
    check_env(env, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    assert obs["agent_pos"].shape == (16,) and obs["environment_state"].shape == (42,)
    assert obs["pixels"].shape == (48, 64, 3) and obs["pixels"].dtype == np.uint8
    assert obs["pixels"].std() > 5  # a real picture, not a blank frame
    assert env.metadata["render_fps"] == 10 and env.task == "one_leg" and env.task_description


def test_observation_layout_matches_the_world():
    env = FurnitureEnv()
    obs, _ = env.reset(seed=3)
    tcp, rot = env.world.tcp_pose()
    np.testing.assert_allclose(obs["agent_pos"][:3], tcp, atol=1e-6)
    np.testing.assert_allclose(matrix_from_rot6d(obs["agent_pos"][3:9]), rot, atol=1e-5)
    assert obs["agent_pos"][15] == pytest.approx(0.08, abs=1e-3)  # gripper starts fully open
    state = obs["environment_state"].reshape(6, 7)
    for row, body in zip(state, env.furniture_task.state_bodies, strict=True):
        bid = env.world.model.body(body).id
        np.testing.assert_allclose(row[:3], env.world.data.xpos[bid], atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(row[3:]), 1.0, atol=1e-5)


@pytest.mark.parametrize("task", ["one_leg", "round_table"])
def test_same_seed_same_trajectory_and_different_seed_differs(task):
    env_a, env_b = FurnitureEnv(task=task), FurnitureEnv(task=task)
    a = _rollout(env_a, seed=7, steps=40)
    b = _rollout(env_b, seed=7, steps=40)
    np.testing.assert_array_equal(a, b)
    c = _rollout(env_b, seed=8, steps=40)
    assert np.abs(a - c).max() > 1e-3


def test_disturbances_change_trajectories_and_are_seeded():
    calm = _rollout(FurnitureEnv(disturbance=False), seed=2, steps=30)
    shaken = _rollout(FurnitureEnv(disturbance=True), seed=2, steps=30)
    shaken_again = _rollout(FurnitureEnv(disturbance=True), seed=2, steps=30)
    np.testing.assert_array_equal(calm[0], shaken[0])  # same initial state
    parts = slice(16, 16 + 35)  # tabletop and legs; the fixture never moves
    assert np.abs(calm[-1, parts] - shaken[-1, parts]).max() > 1e-4
    np.testing.assert_array_equal(shaken, shaken_again)


@pytest.mark.parametrize("seed", [0, 1])
def test_expert_completes_one_leg(seed):
    env = FurnitureEnv(randomness="low")
    obs, info = env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    assert not info["is_success"]
    steps = 0
    while steps < env.episode_length:
        obs, reward, terminated, truncated, info = env.step(expert.act())
        steps += 1
        assert "is_success" in info
        if terminated or truncated:
            break
    assert info["is_success"] and terminated and reward == 1.0
    assert steps < env.episode_length
    leg, socket = env.furniture_task.assembled_leg()
    # Screwing took real turning (a full turn, so several regrasps) and brought the leg down the thread.
    threads = env.furniture_task.threads
    assert env.world.data.qpos[threads.spin_qpos[socket]] < -0.95 * 2 * np.pi
    assert env.world.data.qpos[threads.slide_qpos[socket]] < -0.8 * THREAD_TRAVEL


def test_round_table_check_env_and_state_layout():
    env = FurnitureEnv(task="round_table")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=4)
    assert obs["agent_pos"].shape == (16,) and env.action_space.shape == (10,)
    assert env.furniture_task.state_bodies == ("tabletop", "leg", "base", "fixture")
    state = obs["environment_state"].reshape(4, 7)
    for row, body in zip(state, env.furniture_task.state_bodies, strict=True):
        bid = env.world.model.body(body).id
        np.testing.assert_allclose(row[:3], env.world.data.xpos[bid], atol=1e-6)
        np.testing.assert_allclose(row[3:], env.world.data.xquat[bid], atol=1e-6)
    assert env.episode_length == 1000 and env.task == "round_table"


def test_expert_completes_round_table_with_a_reward_per_assembly():
    env = FurnitureEnv(task="round_table", randomness="low")
    obs, info = env.reset(seed=0)
    expert = make_expert(env)
    expert.reset()
    rewarded = []
    for step in range(1, env.episode_length + 1):
        obs, reward, terminated, truncated, info = env.step(expert.act())
        assert "is_success" in info
        if reward:
            rewarded.append((step, reward, info["is_success"]))
        if terminated or truncated:
            break
    assert info["is_success"] and terminated and step < env.episode_length
    # The leg, then the base: one reward each, success (and termination) only with the second.
    assert [(r, s) for _, r, s in rewarded] == [(1.0, False), (1.0, True)] and rewarded[1][0] == step
    threads = env.furniture_task.threads
    for site in range(2):  # both took real turning, each part went down its thread
        assert env.world.data.qpos[threads.spin_qpos[site]] < -0.95 * 2 * np.pi
        assert env.world.data.qpos[threads.slide_qpos[site]] < -0.8 * THREAD_TRAVEL


def test_reach_expert_and_truncation_at_the_cap():
    env = FurnitureEnv(task="reach", episode_length=40)
    obs, _ = env.reset(seed=0)
    expert = make_expert(env)
    expert.reset()
    for _ in range(40):
        obs, reward, terminated, truncated, info = env.step(expert.act())
        if terminated:
            break
    assert info["is_success"] and reward == 1.0
    # Holding still never succeeds; the episode is truncated (not terminated) at the cap.
    obs, _ = env.reset(seed=0)
    for step in range(1, 41):
        obs, reward, terminated, truncated, info = env.step(_hold_action(obs))
        assert not terminated and truncated == (step == 40)


def test_unknown_task_and_level_list_valid_ones():
    with pytest.raises(ValueError, match="valid tasks: one_leg, round_table, lamp, reach"):
        FurnitureEnv(task="chair")
    with pytest.raises(ValueError, match="valid levels: low, med, high"):
        FurnitureEnv(randomness="extreme")


def test_render_quality_reaches_the_compiled_model_and_the_picture():
    frames = {}
    for quality, shadowsize, offsamples in (("fast", 0, 0), ("pretty", 1024, 4)):
        env = FurnitureEnv(obs_type="pixels_state", render_quality=quality)
        assert env.world.model.vis.quality.shadowsize == shadowsize
        assert env.world.model.vis.quality.offsamples == offsamples
        obs, _ = env.reset(seed=0)
        frames[quality] = obs["pixels"].astype(np.float64)
        np.testing.assert_array_equal(env.render(), obs["pixels"])
        env.close()
    assert frames["fast"].std() > 5 and frames["pretty"].std() > 5
    # Same scene and camera; the shadows under the arm and the parts make the difference.
    assert np.abs(frames["fast"] - frames["pretty"]).mean() > 1.0


def test_unknown_render_quality_lists_valid_ones():
    with pytest.raises(ValueError, match="Unknown render_quality 'ugly'; valid: fast, pretty"):
        FurnitureEnv(render_quality="ugly")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_is_refused_and_state_untouched(bad):
    env = FurnitureEnv()
    obs, _ = env.reset(seed=0)
    action = _hold_action(obs)
    env.step(action)
    qpos, qvel, time = env.world.data.qpos.copy(), env.world.data.qvel.copy(), env.world.data.time
    action[4] = bad
    with pytest.raises(ValueError, match="NaN or infinite"):
        env.step(action)
    np.testing.assert_array_equal(env.world.data.qpos, qpos)
    np.testing.assert_array_equal(env.world.data.qvel, qvel)
    assert env.world.data.time == time
    with pytest.raises(ValueError, match=r"shape \(10,\)"):
        env.step(action[:9])


def test_actions_outside_the_workspace_are_clipped():
    env = FurnitureEnv()
    obs, _ = env.reset(seed=0)
    far = np.concatenate([[5.0, -5.0, -1.0], rot6d_from_matrix(GRIPPER_DOWN), [7.0]]).astype(np.float32)
    for _ in range(25):
        obs, *_ = env.step(far)
    tcp = obs["agent_pos"][:3]
    assert np.all(tcp <= WORKSPACE_HIGH + 0.05) and np.all(tcp >= WORKSPACE_LOW - 0.05)
    assert obs["agent_pos"][15] < 0.005  # gripper command clipped to +1: closed


def test_ik_tracks_pose_targets():
    env = FurnitureEnv()
    env.reset(seed=0)
    target = np.array([0.5, -0.1, 0.15])
    rot = yaw_matrix(0.6) @ GRIPPER_DOWN
    action = np.concatenate([target, rot6d_from_matrix(rot), [-1.0]]).astype(np.float32)
    for _ in range(15):
        obs, *_ = env.step(action)
    np.testing.assert_allclose(obs["agent_pos"][:3], target, atol=2e-3)
    achieved = matrix_from_rot6d(obs["agent_pos"][3:9])
    angle = np.degrees(np.arccos(np.clip((np.trace(rot.T @ achieved) - 1) / 2, -1, 1)))
    assert angle < 1.0


def test_expert_push_shortfall_leaves_the_tabletop_short_and_still_assembles():
    def push(shortfall):
        env = FurnitureEnv(randomness="low")
        env.reset(seed=0)
        expert = make_expert(env, push_shortfall=shortfall)
        expert.reset()
        for _ in range(60):  # the push ends by step ~40, the leg is lifted at ~75
            env.step(expert.act())
        return env, expert, env.world.data.xpos[env.furniture_task.tabletop_id][:2].copy()

    _, _, flush = push((0.0, 0.0))
    env, expert, short = push((0.03, 0.01))
    # The flush push stops on the fixture's walls 3 mm before its target, the short one on its target.
    np.testing.assert_allclose(flush - short, [0.03, 0.01], atol=0.005)
    for _ in range(env.episode_length - 60):
        *_, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
    assert info["is_success"] and terminated
    with pytest.raises(ValueError, match="push_shortfall"):
        make_expert(env, push_shortfall=(-0.01, 0.0))


def test_push_shortfall_draws_are_seeded_and_bounded():
    from lerobot_korr.scripts.collect_demos import CollectConfig, collect, push_shortfall

    draws = np.stack([push_shortfall(0.05, seed) for seed in range(200)])
    assert draws.min() >= 0 and draws.max() <= 0.05 and draws.std() > 0.01
    np.testing.assert_array_equal(push_shortfall(0.05, 7), draws[7])
    np.testing.assert_array_equal(push_shortfall(0.0, 7), [0.0, 0.0])
    with pytest.raises(ValueError, match="push_shortfall applies to"):
        collect(CollectConfig(task="reach", push_shortfall=0.02, num_episodes=1))
    with pytest.raises(ValueError, match="push_shortfall must be >= 0"):
        collect(CollectConfig(task="one_leg", push_shortfall=-0.02, num_episodes=1))
