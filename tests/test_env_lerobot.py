"""The furniture env through LeRobot: config parsing, make_env, the batched vector env, and datasets."""

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import preprocess_observation

from lerobot_korr.envs import GYM_ID, BatchedVectorEnv, FurnitureEnvConfig, make_vector_env
from lerobot_korr.envs.vector import FurnitureEnvFactory
from lerobot_korr.scripts.collect_demos import COLLECT_RECORD, CollectConfig, collect

REPO = Path(__file__).resolve().parents[1]


@dataclass
class _EnvOnly:
    env: EnvConfig


def test_cli_flags_build_the_furniture_config():
    cfg = draccus.parse(
        _EnvOnly,
        args=["--env.type=furniture", "--env.task=one_leg", "--env.randomness=med", "--env.disturbance=true"],
    )
    assert isinstance(cfg.env, FurnitureEnvConfig)
    assert (cfg.env.task, cfg.env.randomness, cfg.env.disturbance, cfg.env.fps) == (
        "one_leg",
        "med",
        True,
        10,
    )
    assert cfg.env.features["agent_pos"].shape == (16,)
    assert cfg.env.features["environment_state"].shape == (42,)
    assert cfg.env.features_map["agent_pos"] == "observation.state"


@pytest.mark.parametrize("path", sorted((REPO / "configs" / "env").glob("*.json")), ids=lambda p: p.stem)
def test_ready_env_configs_parse(path):
    cfg = draccus.parse(_EnvOnly, config_path=str(path), args=[])
    expected = json.loads(path.read_text())["env"]
    assert isinstance(cfg.env, FurnitureEnvConfig)
    for key in ("task", "randomness", "disturbance", "episode_length"):
        assert getattr(cfg.env, key) == expected[key]


def test_config_refuses_unknown_names():
    with pytest.raises(ValueError, match="valid tasks: one_leg, round_table, lamp, reach"):
        FurnitureEnvConfig(task="chair")
    with pytest.raises(ValueError, match="valid levels"):
        FurnitureEnvConfig(randomness="extreme")
    with pytest.raises(ValueError, match="Unknown render_quality 'nice'; valid: fast, pretty"):
        FurnitureEnvConfig(render_quality="nice")


@pytest.mark.parametrize(("flag", "shadowsize"), [([], 0), (["--env.render_quality=pretty"], 1024)])
def test_render_quality_flag_reaches_every_env_of_make_env(flag, shadowsize):
    cfg = draccus.parse(_EnvOnly, args=["--env.type=furniture", "--env.task=reach", *flag]).env
    for vec in (make_env(cfg, n_envs=1)["furniture"][0], make_vector_env(cfg, num_envs=2, num_workers=0)):
        assert [world.model.vis.quality.shadowsize for world in vec.get_attr("world")] == [shadowsize] * (
            vec.num_envs
        )
        vec.close()


def test_collect_refuses_an_unknown_render_quality_before_writing(tmp_path):
    cfg = CollectConfig(
        task="reach", num_episodes=1, root=str(tmp_path / "ds"), images=True, render_quality="hd"
    )
    with pytest.raises(ValueError, match="Unknown render_quality 'hd'"):
        collect(cfg)
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize(("task", "env_dim"), [("one_leg", 42), ("round_table", 28), ("lamp", 28)])
def test_lerobot_make_env_builds_a_working_vector_env(task, env_dim):
    cfg = make_env_config("furniture", task=task, randomness="low", episode_length=5)
    assert cfg.features["environment_state"].shape == (env_dim,)
    envs = make_env(cfg, n_envs=2)
    vec = envs["furniture"][0]
    obs, info = vec.reset(seed=[0, 1])
    batch = preprocess_observation(obs)
    assert batch["observation.state"].shape == (2, 16)
    assert batch["observation.environment_state"].shape == (2, env_dim)
    assert list(vec.call("task")) == [task, task]
    assert vec.call("_max_episode_steps")[0] == 5
    action = np.concatenate([obs["agent_pos"][:, :9], -np.ones((2, 1))], axis=1)
    for _ in range(5):
        obs, reward, terminated, truncated, info = vec.step(action)
    assert truncated.all() and not info["is_success"].any()
    vec.close()
    assert GYM_ID in gym.registry


def _reach_actions(obs: dict, rng: np.random.Generator) -> np.ndarray:
    n = len(obs["agent_pos"])
    return np.concatenate(
        [obs["agent_pos"][:, :3] + rng.normal(0, 0.01, (n, 3)), obs["agent_pos"][:, 3:9], np.ones((n, 1))],
        axis=1,
    ).astype(np.float32)


def test_batched_vector_env_matches_single_envs_and_autoresets():
    cfg = FurnitureEnvConfig(task="reach", episode_length=6)
    local = make_vector_env(cfg, num_envs=3, num_workers=0)
    # The caller steps envs 0-1 and one subprocess env 2; then two subprocesses and an idle caller.
    shared = make_vector_env(cfg, num_envs=3, num_workers=2)
    remote = BatchedVectorEnv([FurnitureEnvFactory(cfg.gym_kwargs)] * 3, num_workers=2, step_in_caller=False)
    assert (len(shared._procs), len(remote._procs)) == (1, 2)
    reference = gym.make(GYM_ID, **cfg.gym_kwargs)
    try:
        obs_l, _ = local.reset(seed=10)
        for vec in (shared, remote):
            obs, _ = vec.reset(seed=10)
            np.testing.assert_array_equal(obs_l["environment_state"], obs["environment_state"])
        obs_r, _ = reference.reset(seed=12)
        np.testing.assert_array_equal(obs_l["environment_state"][2], obs_r["environment_state"])
        rng = np.random.default_rng(0)
        for step in range(1, 8):
            action = _reach_actions(obs_l, rng)
            obs_l, r_l, te_l, tr_l, info_l = local.step(action)
            for vec in (shared, remote):
                obs, r, te, tr, info = vec.step(action)
                for key in obs_l:
                    np.testing.assert_array_equal(obs_l[key], obs[key])
                np.testing.assert_array_equal(
                    info["final_obs"]["agent_pos"], info_l["final_obs"]["agent_pos"]
                )
                assert (r == r_l).all() and (tr == tr_l).all() and (te == te_l).all()
            ref_obs, *_ = reference.step(action[2])
            if step < 6:
                np.testing.assert_array_equal(obs_l["agent_pos"][2], ref_obs["agent_pos"])
            if step == 6:
                # Same-step autoreset: the finished episode's last observation is kept in final_obs.
                assert tr_l.all() and info_l["_final_obs"].all()
                np.testing.assert_array_equal(info_l["final_obs"]["agent_pos"][2], ref_obs["agent_pos"])
                assert not np.array_equal(obs_l["agent_pos"][2], ref_obs["agent_pos"])
        assert shared.call("task") == remote.call("task") == ("reach", "reach", "reach")
    finally:
        for env in (local, shared, remote, reference):
            env.close()


def test_non_finite_actions_are_refused_before_any_env_moves():
    cfg = FurnitureEnvConfig(task="reach")
    vec = make_vector_env(cfg, num_envs=3, num_workers=2)
    fresh = make_vector_env(cfg, num_envs=3, num_workers=0)
    try:
        obs, _ = vec.reset(seed=3)
        fresh.reset(seed=3)
        action = _reach_actions(obs, np.random.default_rng(1))
        bad = action.copy()
        bad[2, 0] = np.nan
        with pytest.raises(ValueError, match=r"NaN or infinite values for envs \[2\]"):
            vec.step(bad)
        # Nothing moved: the next good step matches an env that never saw the bad batch.
        after, *_ = vec.step(action)
        expected, *_ = fresh.step(action)
        np.testing.assert_array_equal(after["agent_pos"], expected["agent_pos"])
    finally:
        vec.close()
        fresh.close()


def test_worker_errors_surface_with_their_cause():
    cfg = FurnitureEnvConfig(task="reach")
    vec = BatchedVectorEnv([FurnitureEnvFactory(cfg.gym_kwargs)] * 2, num_workers=1, step_in_caller=False)
    try:
        vec.reset(seed=0)
        with pytest.raises(RuntimeError, match="worker failed(.|\n)*no_such_attribute"):
            vec.call("no_such_attribute")
    finally:
        vec.close()


def test_an_error_in_the_callers_share_keeps_the_workers_in_step():
    cfg = FurnitureEnvConfig(task="reach")
    vec = make_vector_env(cfg, num_envs=2, num_workers=2)
    try:
        obs, _ = vec.reset(seed=0)
        with pytest.raises(AttributeError, match="no_such_attribute"):
            vec.call("no_such_attribute")
        # The worker's reply to the failed call was consumed, so the next answers are the right ones.
        assert vec.call("task") == ("reach", "reach")
        obs, *_ = vec.step(_reach_actions(obs, np.random.default_rng(0)))
        assert obs["agent_pos"].shape == (2, 16)
    finally:
        vec.close()


def test_expert_dataset_round_trip(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_korr.envs.furniture_env import FurnitureEnv

    root = tmp_path / "demos"
    cfg = CollectConfig(
        task="reach", num_episodes=3, seed=5, repo_id="local/reach_test", root=str(root), num_workers=1
    )
    summary = collect(cfg)
    assert summary["success_rate"] == 1.0 and summary["kept"] == 3 and summary["dropped"] == 0
    with pytest.raises(FileExistsError, match="overwrite"):
        collect(cfg)

    ds = LeRobotDataset("local/reach_test", root=root)
    assert ds.num_episodes == 3 and ds.num_frames == summary["frames"]
    assert ds.meta.info.codebase_version == "v3.0"
    assert ds.features["observation.environment_state"]["shape"] == (42,)
    first = ds[0]
    env = FurnitureEnv(task="reach")
    obs, _ = env.reset(seed=5)
    np.testing.assert_allclose(first["observation.state"].numpy(), obs["agent_pos"], atol=1e-6)
    np.testing.assert_allclose(
        first["observation.environment_state"].numpy(), obs["environment_state"], atol=1e-6
    )
    last = ds[ds.meta.episodes["dataset_to_index"][0] - 1]
    assert bool(last["next.success"]) and bool(last["next.done"])
    assert first["task"] == env.task_description
    # The rewards' shaping is recorded beside LeRobot's metadata, for learners that replay them.
    record = json.loads((root / COLLECT_RECORD).read_text())
    assert record["reward_shaping"] == 0.0 and record["task"] == "reach" and record["seed"] == 5


def test_execution_noise_comes_in_held_bursts_and_touches_only_the_position():
    from lerobot_korr.scripts.collect_demos import ExecutionNoise

    action = np.arange(10, dtype=np.float32)
    noise = ExecutionNoise(0.01, steps=5, every=10, seed=3)
    out = np.stack([noise(action) for _ in range(3000)])
    np.testing.assert_array_equal(out[:, 3:], np.broadcast_to(action[3:], (3000, 7)))
    offsets = out[:, :3] - action[:3]
    noisy = np.any(offsets != 0, axis=1)
    # A burst holds one offset for 5 steps; between bursts one starts with probability 1/10 a step.
    starts = np.flatnonzero(noisy & ~np.r_[False, noisy[:-1]])
    for start in starts[:-1]:
        length = np.argmin(noisy[start:]) if not noisy[start:].all() else len(noisy) - start
        assert length % 5 == 0
        for block in range(start, start + length, 5):
            np.testing.assert_array_equal(offsets[block : block + 5], np.broadcast_to(offsets[block], (5, 3)))
    assert 0.2 < noisy.mean() < 0.45  # 5 / (5 + 10) on average
    assert 0.007 < offsets[noisy].std() < 0.013
    again = ExecutionNoise(0.01, steps=5, every=10, seed=3)
    np.testing.assert_array_equal(np.stack([again(action) for _ in range(3000)]), out)
    assert ExecutionNoise(0.0, steps=5, every=10, seed=3)(action) is action
    with pytest.raises(ValueError, match="action_noise"):
        ExecutionNoise(-0.01, steps=5, every=10, seed=3)


def test_noisy_collection_records_the_experts_action_not_the_executed_one(monkeypatch):
    from lerobot_korr.scripts import collect_demos

    # The worker's globals are set here in the test process: restored afterwards.
    monkeypatch.setattr(collect_demos, "_WORKER_ENV", collect_demos._WORKER_ENV)
    monkeypatch.setattr(collect_demos, "_WORKER_NOISE", collect_demos._WORKER_NOISE)
    collect_demos._init_worker(collect_demos._env_kwargs(CollectConfig(task="reach")), (0.01, 5, 4))
    env = collect_demos._WORKER_ENV
    executed = []
    step = env.step
    monkeypatch.setattr(env, "step", lambda a: (executed.append(np.array(a)), step(a))[1])
    episode = collect_demos.run_episode(5)
    executed = np.stack(executed)
    assert episode["success"] and len(executed) == len(episode["action"])
    np.testing.assert_array_equal(executed[:, 3:], episode["action"][:, 3:])
    moved = np.any(executed[:, :3] != episode["action"][:, :3], axis=1)
    assert moved.any() and not moved.all()
    clean, _ = env.reset(seed=5)  # the scene is the seed's own: noise has a stream of its own
    np.testing.assert_allclose(episode["state"][0], clean["agent_pos"], atol=1e-6)


def test_failed_episodes_are_dropped_unless_kept(tmp_path):
    # With a 3-step cap the reach expert cannot arrive: every episode fails.
    cfg = CollectConfig(
        task="reach",
        num_episodes=2,
        episode_length=3,
        repo_id="local/fail",
        root=str(tmp_path / "a"),
        num_workers=1,
    )
    summary = collect(cfg)
    assert summary["success_rate"] == 0.0 and summary["kept"] == 0 and summary["dropped"] == 2
    kept = collect(CollectConfig(**{**cfg.__dict__, "root": str(tmp_path / "b"), "keep_failed": True}))
    assert kept["kept"] == 2 and kept["frames"] == 6


def test_plugin_discovery_registers_the_env_type_in_a_fresh_process():
    # Only LeRobot's own loader runs: the installed distribution's name prefix must be enough.
    code = (
        "import sys\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "assert 'lerobot_korr' not in sys.modules\n"
        "register_third_party_plugins()\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "assert 'furniture' in EnvConfig.get_known_choices(), EnvConfig.get_known_choices()\n"
        "assert 'korr' in PreTrainedConfig.get_known_choices()\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.slow
@pytest.mark.parametrize(("task", "env_dim"), [("one_leg", 42), ("round_table", 28), ("lamp", 28)])
def test_stock_lerobot_eval_runs_a_diffusion_policy_on_async_furniture_envs(tmp_path, task, env_dim):
    from policy_fixtures import make_diffusion_base

    base = make_diffusion_base(tmp_path / "dp", env_dim=env_dim)
    out = tmp_path / "eval"
    cli = Path(sys.executable).parent / "lerobot-eval"
    subprocess.run(
        [
            str(cli),
            f"--policy.path={base}",
            "--policy.device=cpu",
            "--env.type=furniture",
            f"--env.task={task}",
            "--env.episode_length=10",
            "--eval.n_episodes=4",
            "--eval.batch_size=4",
            "--eval.use_async_envs=true",
            f"--output_dir={out}",
        ],
        check=True,
        timeout=600,
        cwd=tmp_path,
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 4
    # A random policy never assembles the table: the env reports failure rather than LeRobot's default.
    assert info["overall"]["pc_success"] == 0.0
    assert list((out / "videos").rglob("*.mp4"))


def test_dataset_with_camera_images(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "with_images"
    cfg = CollectConfig(
        task="reach",
        num_episodes=1,
        repo_id="local/reach_images",
        root=str(root),
        images=True,
        image_width=64,
        image_height=48,
        num_workers=1,
    )
    summary = collect(cfg)
    ds = LeRobotDataset("local/reach_images", root=root)
    frame = ds[summary["frames"] - 1]
    assert frame["observation.image"].shape == (3, 48, 64)
    assert float(frame["observation.image"].std()) > 0.02


@pytest.mark.slow
def test_round_table_expert_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "round_table"
    cfg = CollectConfig(
        task="round_table", num_episodes=1, repo_id="local/round_table_test", root=str(root), num_workers=1
    )
    summary = collect(cfg)
    assert summary["success_rate"] == 1.0 and summary["kept"] == 1
    ds = LeRobotDataset("local/round_table_test", root=root)
    assert ds.features["observation.environment_state"]["shape"] == (28,)
    assert ds.features["action"]["shape"] == (10,)
    last = ds[ds.num_frames - 1]
    assert bool(last["next.success"]) and bool(last["next.done"])
