"""Collect scripted-expert demonstrations in the furniture world and write them as a LeRobot dataset.

    lerobot-korr-collect --task=one_leg --randomness=low --num_episodes=50 \\
        --repo_id=local/furniture_one_leg_low --root=outputs/datasets/furniture_one_leg_low

Episodes run in parallel worker processes (one env each, seeds `seed .. seed+N-1`); the main process
writes them in seed order, so the dataset is the same for any number of workers. Only successful
episodes are kept unless `--keep_failed=true`. Read it back offline with
`LeRobotDataset(repo_id, root=root)` or `lerobot-train --dataset.repo_id=... --dataset.root=...`.
"""

import json
import logging
import multiprocessing as mp
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import draccus
import numpy as np
from tqdm import tqdm

from lerobot_korr.envs.furniture_env import ACTION_DIM, AGENT_POS_DIM

AGENT_POS_NAMES = [
    *("tcp_x", "tcp_y", "tcp_z"),
    *(f"tcp_rot6d_{i}" for i in range(6)),
    *("tcp_vx", "tcp_vy", "tcp_vz", "tcp_wx", "tcp_wy", "tcp_wz"),
    "gripper_width",
]
ACTION_NAMES = [*("x", "y", "z"), *(f"rot6d_{i}" for i in range(6)), "gripper"]
# Under the dataset root: the collection's settings that LeRobot's metadata has no field for.
COLLECT_RECORD = "meta/korr_collect.json"


@dataclass
class CollectConfig:
    # Furniture task (one_leg, round_table, reach) and randomness level (low, med, high).
    task: str = "one_leg"
    randomness: str = "low"
    # Disturbance forces on the parts while the expert works.
    disturbance: bool = False
    num_episodes: int = 50
    # Episode cap in control steps; None takes the task's (700 for one_leg, 1000 for round_table).
    episode_length: int | None = None
    # Episode i is reset with seed `seed + i`.
    seed: int = 0
    repo_id: str = "local/furniture_one_leg_low"
    # Where the dataset is written; default: LeRobot's cache ($HF_LEROBOT_HOME/<repo_id>).
    root: str | None = None
    # Replace an existing dataset at `root`.
    overwrite: bool = False
    # Keep failed episodes too (by default they are dropped and counted).
    keep_failed: bool = False
    # Also record the front camera as `observation.image`.
    images: bool = False
    image_width: int = 128
    image_height: int = 128
    # "fast" (no shadows or anti-aliasing) or "pretty" (12x the cost a frame when OpenGL runs on the CPU,
    # results/bench_render_2core.txt). A policy should see images of the quality it is evaluated with.
    render_quality: str = "fast"
    # The env's progress shaping (docs/world.md#reward-shaping) in the recorded `next.reward`; 0 records the
    # sparse success reward. A learner that puts the demos in its replay needs the weight its own env uses
    # (written to meta/korr_collect.json, checked by --td3.demo_datasets).
    reward_shaping: float = 0.0
    # Parallel worker processes; default: all cores.
    num_workers: int | None = None
    # DART-style noise (Laskey et al., 2017): now and then the env executes the expert's gripper position
    # plus an offset (each component drawn with this standard deviation in metres, held for
    # `action_noise_steps` control steps, a burst starting on average every `action_noise_every` steps)
    # while the dataset records the expert's own action. The expert's actions are absolute targets and it
    # tracks measured poses, so the demos then show the way back from the small errors a learned policy
    # makes, not only the expert's own path. (Noise on every step stalls the expert: its moves end on
    # millimetre tolerances.) 0 records the expert acting alone.
    action_noise: float = 0.0
    action_noise_steps: int = 10
    action_noise_every: int = 40
    # The fixture tasks (one_leg, round_table): each episode the expert stops the tabletop's push short of
    # flush in the fixture corner by an offset drawn uniformly from [0, push_shortfall] m along x and along
    # y (its own stream per episode seed), then assembles there. Flush pushes leave the tabletop within
    # about a centimetre of one pose, and a policy trained on them inserts where the socket usually is
    # instead of where it is now. 0: always flush.
    push_shortfall: float = 0.0


def _features(cfg: CollectConfig, n_env_state: int, state_names: list[str]) -> dict:
    features = {
        "observation.state": {"dtype": "float32", "shape": (AGENT_POS_DIM,), "names": AGENT_POS_NAMES},
        "observation.environment_state": {"dtype": "float32", "shape": (n_env_state,), "names": state_names},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ACTION_NAMES},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if cfg.images:
        features["observation.image"] = {
            "dtype": "video",
            "shape": (cfg.image_height, cfg.image_width, 3),
            "names": ["height", "width", "channels"],
        }
    return features


def write_collect_record(root: Path, record: dict) -> None:
    """What the dataset's rewards were recorded under, beside LeRobot's own metadata."""
    path = root / COLLECT_RECORD
    path.write_text(json.dumps(record, indent=2) + "\n")


def _env_kwargs(cfg: CollectConfig) -> dict:
    return {
        "task": cfg.task,
        "randomness": cfg.randomness,
        "disturbance": cfg.disturbance,
        "episode_length": cfg.episode_length,
        "obs_type": "pixels_state" if cfg.images else "state",
        "observation_width": cfg.image_width,
        "observation_height": cfg.image_height,
        "render_quality": cfg.render_quality,
        "reward_shaping": cfg.reward_shaping,
    }


class ExecutionNoise:
    """Offset bursts on the executed position: a burst holds one Gaussian offset (`std` per axis) for
    `steps` steps; between bursts one starts with probability 1/`every` a step."""

    def __init__(self, std: float, steps: int, every: int, seed: int) -> None:
        if std < 0 or steps < 1 or every < 1:
            raise ValueError(
                "action_noise must be >= 0 and action_noise_steps, action_noise_every >= 1, "
                f"got {std}, {steps} and {every}"
            )
        self.std, self.steps, self.every = std, steps, every
        # Its own stream per episode seed: the env's randomness is untouched, so the same seeds give the
        # same initial scenes with or without noise.
        self.rng = np.random.default_rng([seed, 0x4E4F495345])
        self.offset, self.left = np.zeros(3), 0

    def __call__(self, action: np.ndarray) -> np.ndarray:
        if self.std == 0:
            return action
        if self.left == 0 and self.rng.random() < 1.0 / self.every:
            self.offset, self.left = self.std * self.rng.standard_normal(3), self.steps
        if self.left == 0:
            return action
        self.left -= 1
        executed = action.copy()
        executed[:3] += self.offset
        return executed


def push_shortfall(max_shortfall: float, seed: int) -> np.ndarray:
    """The episode's (x, y) push shortfall, uniform in [0, max_shortfall]; its own stream per episode seed,
    apart from the env's and the execution noise's."""
    if max_shortfall < 0:
        raise ValueError(f"push_shortfall must be >= 0 (m), got {max_shortfall}")
    if max_shortfall == 0:
        return np.zeros(2)
    return np.random.default_rng([seed, 0x5055534820]).uniform(0.0, max_shortfall, size=2)


NO_NOISE = (0.0, 1, 1)  # ExecutionNoise's (std, steps, every) that leaves every action as it is
_WORKER_ENV = None
_WORKER_NOISE = NO_NOISE
_WORKER_SHORTFALL = 0.0


def _init_worker(env_kwargs: dict, noise: tuple[float, int, int] = NO_NOISE, shortfall: float = 0.0) -> None:
    global _WORKER_ENV, _WORKER_NOISE, _WORKER_SHORTFALL
    from lerobot_korr.envs.furniture_env import FurnitureEnv

    _WORKER_ENV = FurnitureEnv(**env_kwargs)
    _WORKER_NOISE = noise
    _WORKER_SHORTFALL = shortfall


def run_episode(seed: int) -> dict:
    """One expert episode in this worker's env: per-step arrays and whether it succeeded."""
    from lerobot_korr.envs.experts import make_expert

    env = _WORKER_ENV
    obs, info = env.reset(seed=seed)
    options = {"push_shortfall": push_shortfall(_WORKER_SHORTFALL, seed)} if _WORKER_SHORTFALL else {}
    expert = make_expert(env, **options)
    expert.reset()
    noise = ExecutionNoise(*_WORKER_NOISE, seed=seed)
    steps: dict[str, list] = {
        k: [] for k in ("state", "env_state", "image", "action", "reward", "done", "step_success")
    }
    done = False
    while not done:
        action = expert.act()
        steps["state"].append(obs["agent_pos"])
        steps["env_state"].append(obs["environment_state"])
        if "pixels" in obs:
            steps["image"].append(obs["pixels"])
        obs, reward, terminated, truncated, info = env.step(noise(action))
        done = terminated or truncated
        steps["action"].append(action)
        steps["reward"].append(reward)
        steps["done"].append(done)
        steps["step_success"].append(info["is_success"])
    return {"seed": seed, "success": bool(info["is_success"]), **{k: np.asarray(v) for k, v in steps.items()}}


def collect(cfg: CollectConfig) -> dict:
    """Run the expert and write the dataset; returns a summary (success rate, kept, dropped, root)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_korr.envs.furniture_env import FurnitureEnv

    if cfg.num_episodes < 1:
        raise ValueError(f"num_episodes must be at least 1, got {cfg.num_episodes}")
    noise = (cfg.action_noise, cfg.action_noise_steps, cfg.action_noise_every)
    ExecutionNoise(*noise, seed=0)  # refuses bad values before any work
    push_shortfall(cfg.push_shortfall, seed=0)  # refuses a negative one before any work
    if cfg.push_shortfall:
        from lerobot_korr.envs.experts import EXPERTS, FixtureExpert

        fixture_tasks = [name for name, expert in EXPERTS.items() if issubclass(expert, FixtureExpert)]
        if cfg.task not in fixture_tasks:
            raise ValueError(
                f"push_shortfall applies to the tasks with a fixture push ({', '.join(fixture_tasks)}), "
                f"not {cfg.task!r}"
            )
    probe = FurnitureEnv(**_env_kwargs(cfg))  # validates task and level before any work
    bodies = probe.furniture_task.state_bodies
    description = probe.task_description
    probe.close()
    state_names = [f"{b}_{c}" for b in bodies for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]

    from lerobot.utils.constants import HF_LEROBOT_HOME

    root = Path(cfg.root) if cfg.root else HF_LEROBOT_HOME / cfg.repo_id
    if root.exists():
        if not cfg.overwrite:
            raise FileExistsError(f"{root} already exists; pass --overwrite=true to replace it")
        shutil.rmtree(root)
    dataset = LeRobotDataset.create(
        repo_id=cfg.repo_id,
        fps=10,
        features=_features(cfg, 7 * len(bodies), state_names),
        root=root,
        robot_type="franka_panda",
        use_videos=True,
    )

    workers = cfg.num_workers or os.cpu_count() or 1
    seeds = range(cfg.seed, cfg.seed + cfg.num_episodes)
    successes, kept = 0, 0
    ctx = mp.get_context("forkserver")
    with ctx.Pool(
        workers, initializer=_init_worker, initargs=(_env_kwargs(cfg), noise, cfg.push_shortfall)
    ) as pool:
        bar = tqdm(
            pool.imap(run_episode, seeds), total=cfg.num_episodes, desc=f"expert {cfg.task}/{cfg.randomness}"
        )
        for episode in bar:
            successes += episode["success"]
            if episode["success"] or cfg.keep_failed:
                _write_episode(dataset, episode, description)
                kept += 1
            bar.set_postfix(success=f"{successes / (bar.n + 1):.0%}", kept=kept)
    dataset.finalize()
    write_collect_record(
        root, {k: getattr(cfg, k) for k in ("task", "randomness", "disturbance", "reward_shaping", "seed")}
    )
    return {
        "success_rate": successes / cfg.num_episodes,
        "episodes": cfg.num_episodes,
        "kept": kept,
        "dropped": cfg.num_episodes - kept,
        "frames": dataset.meta.total_frames,
        "root": str(dataset.root),
    }


def _write_episode(dataset, episode: dict, description: str) -> None:
    for t in range(len(episode["action"])):
        frame = {
            "observation.state": episode["state"][t].astype(np.float32),
            "observation.environment_state": episode["env_state"][t].astype(np.float32),
            "action": episode["action"][t].astype(np.float32),
            "next.reward": np.array([episode["reward"][t]], dtype=np.float32),
            "next.done": np.array([episode["done"][t]], dtype=bool),
            "next.success": np.array([episode["step_success"][t]], dtype=bool),
            "task": description,
        }
        if len(episode["image"]):
            frame["observation.image"] = episode["image"][t]
        dataset.add_frame(frame)
    dataset.save_episode()


@draccus.wrap()
def collect_cli(cfg: CollectConfig) -> None:
    summary = collect(cfg)
    print(
        f"Expert success rate on {cfg.task}/{cfg.randomness}"
        f"{' with disturbances' if cfg.disturbance else ''}"
        f"{f' with {cfg.action_noise * 1000:g} mm execution noise' if cfg.action_noise else ''}"
        f"{f' with pushes up to {cfg.push_shortfall * 1000:g} mm short' if cfg.push_shortfall else ''}: "
        f"{summary['success_rate']:.1%} "
        f"({summary['episodes']} episodes, seeds {cfg.seed}-{cfg.seed + cfg.num_episodes - 1})"
    )
    print(
        f"Kept {summary['kept']} episodes ({summary['frames']} frames), dropped {summary['dropped']} "
        f"{'(none: --keep_failed=true)' if cfg.keep_failed else 'failed ones'}"
    )
    print(f"LeRobot dataset written to {summary['root']} (repo_id {cfg.repo_id})")


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("MUJOCO_GL", "egl")
    collect_cli()


if __name__ == "__main__":
    main()
