#!/usr/bin/env python
"""`lerobot-korr-quickstart`: the README's main job, on a short budget.

    lerobot-korr-quickstart                # the committed base on one_leg low, 33,600 training env steps
    lerobot-korr-quickstart --env_steps=112000 --eval_episodes=64 --output_dir=outputs/quick2

1. evaluates the base on fixed seeds, through a fresh `korr` around it (its residual's last layer starts
   at zero, so it acts exactly as the base);
2. refines it with `lerobot-korr-train`'s loop (`configs/train/korr_one_leg_low.yaml`) for `env_steps`
   training env steps, keeping the best of its evaluations (on the trainer's own eval seeds);
3. evaluates that best refined policy on the same seeds as the base;
4. prints both success rates, where the refined policy and the training curve went, and the command of
   the full experiment, and writes them to `<output_dir>/quickstart.json`.

Run it again with the same `--output_dir` to continue an interrupted run (Ctrl-C saves a checkpoint):
the training resumes from its last checkpoint and both evaluations run again.
Exit status: 0 when done, 130 when stopped by Ctrl-C, 1 on an error (missing base, bad config).
"""

import json
import logging
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import draccus
import numpy as np
import torch
from tqdm import tqdm

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_BASE = REPO_ROOT / "policies" / "dp_one_leg_low"
DEFAULT_TRAIN_CONFIG = REPO_ROOT / "configs" / "train" / "korr_one_leg_low.yaml"
TRAIN_DIR = "train"
RESULTS_FILE = "quickstart.json"
EXIT_INTERRUPTED = 130


@dataclass
class QuickstartConfig:
    # The LeRobot diffusion checkpoint directory to refine; default: the repository's committed base,
    # policies/dp_one_leg_low.
    base_policy_path: str | None = None
    # The `lerobot-korr-train` config file (env, policy and PPO settings); default: the repository's
    # configs/train/korr_one_leg_low.yaml.
    train_config: str | None = None
    # Training budget in env steps, rounded up to whole iterations (num_envs x steps_per_iteration each).
    # 33,600 is 3 iterations of the train config: with the committed base and the evaluations below the
    # job took 6 minutes on 2 cores, 10 with the install (results/quickstart_fresh_clone_2core.txt).
    env_steps: int = 33_600
    # Evaluations during training, evenly spaced, the last after the final iteration; the best one's policy
    # is the refined policy. They use the train config's eval seeds, not `eval_seed`.
    train_evaluations: int = 1
    # Episodes of the base and of the refined policy, on seeds eval_seed .. eval_seed + eval_episodes - 1
    # (held out from training and from its evaluations), and of each training evaluation. Each evaluation
    # of 16 took about a minute on 2 cores with the committed base; 16 episodes tell a
    # working pipeline from a broken one, not one policy from another (the 95 % interval of 1/16 is 1-28 %).
    eval_episodes: int = 16
    eval_seed: int = 2_000_000
    # Parallel envs for those two evaluations.
    eval_num_envs: int = 16
    # The run directory: the training run goes to <output_dir>/train, the summary to quickstart.json.
    output_dir: str = "outputs/quickstart"
    # Overrides of the train config (None keeps the file's value).
    num_envs: int | None = None
    num_workers: int | None = None
    # Step the envs in two groups apart, one's physics running while the policy decides for the other
    # (docs/speed.md): in the two evaluations where there are 2 env workers and 2 envs at least, and in
    # the training run where it is PPO's with 2 env workers (its `overlap`). Off until a quiet
    # machine measures it faster: on a loaded 2-core machine it was not
    # (results/bench_train_overlap_2core.txt).
    overlap: bool = False

    def __post_init__(self) -> None:
        for name in ("env_steps", "train_evaluations", "eval_episodes", "eval_num_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


class QuickstartError(RuntimeError):
    """A problem with the quickstart's inputs, reported in one line."""


def base_path(cfg: QuickstartConfig) -> Path:
    path = Path(cfg.base_policy_path).expanduser().resolve() if cfg.base_policy_path else DEFAULT_BASE
    if not path.is_dir():
        raise QuickstartError(
            f"No base policy at {path}: the quickstart refines a LeRobot diffusion checkpoint directory "
            "(the repository's is policies/dp_one_leg_low); pass --base_policy_path=<checkpoint dir>"
        )
    if not (path / "config.json").is_file():
        raise QuickstartError(f"{path} is not a LeRobot checkpoint directory (it has no config.json)")
    return path


def train_config(cfg: QuickstartConfig, base: Path) -> tuple[Any, Path, int]:
    """The `lerobot-korr-train` config: the file, the base, the budget, the run dir (resumed if it holds
    a checkpoint), and evaluations spaced over the short run; with the file's path and the env steps of
    the full run it describes."""
    import lerobot_korr  # noqa: F401  (registers the `korr` policy and the `furniture` env with draccus)
    from lerobot_korr.rl.checkpoint import last_checkpoint
    from lerobot_korr.rl.config import KORRTrainConfig, env_episode_length

    path = Path(cfg.train_config).expanduser() if cfg.train_config else DEFAULT_TRAIN_CONFIG
    if not path.is_file():
        raise QuickstartError(f"No train config at {path}; pass --train_config=<lerobot-korr-train yaml>")
    run_dir = Path(cfg.output_dir) / TRAIN_DIR
    args = [f"--policy.base_policy_path={base}", f"--output_dir={run_dir}"]
    args += [
        f"--{name}={getattr(cfg, name)}"
        for name in ("num_envs", "num_workers")
        if getattr(cfg, name) is not None
    ]
    train_cfg = draccus.parse(KORRTrainConfig, config_path=str(path), args=args)
    steps = train_cfg.steps_per_iteration or env_episode_length(train_cfg.env)
    if steps is None:
        raise QuickstartError(f"{path} sets no steps_per_iteration and its env has no episode_length")
    # What the file itself runs: the full experiment, whose command the quickstart prints at the end.
    full_env_steps = train_cfg.num_iterations * train_cfg.num_envs * steps
    train_cfg.num_iterations = max(1, math.ceil(cfg.env_steps / (train_cfg.num_envs * steps)))
    # The base is evaluated here, on held-out seeds; the trainer's own evaluations only pick the best.
    train_cfg.eval.at_start = False
    train_cfg.eval.n_episodes = cfg.eval_episodes
    train_cfg.eval.with_disturbance = False
    train_cfg.eval.select_best_by = "clean"
    train_cfg.eval.freq = max(1, math.ceil(train_cfg.num_iterations / cfg.train_evaluations))
    # The training run overlaps too where its learner and workers allow (PPO with 2 env workers).
    train_cfg.overlap = cfg.overlap and train_cfg.overlap_refusal() is None
    train_cfg.resume = last_checkpoint(run_dir) is not None
    if not train_cfg.resume and run_dir.is_dir() and any(run_dir.iterdir()):
        raise QuickstartError(
            f"{run_dir} holds no checkpoint to continue from; remove it or pass another --output_dir"
        )
    return train_cfg, path, full_env_steps


class ProgressEnv:
    """A vector env that advances a progress bar by the env steps it takes (its groups' too)."""

    def __init__(self, vec_env: Any, bar: tqdm) -> None:
        self.vec_env, self.bar = vec_env, bar

    def __getattr__(self, name: str) -> Any:
        return getattr(self.vec_env, name)

    def step(self, action: np.ndarray) -> Any:
        out = self.vec_env.step(action)
        self.bar.update(len(action))
        return out

    def split_groups(self, n_groups: int = 2) -> list[Any]:
        return [ProgressGroup(group, self.bar) for group in self.vec_env.split_groups(n_groups)]


class ProgressGroup:
    """An env group (`BatchedVectorEnv.split_groups`) that advances a progress bar by its env steps."""

    def __init__(self, group: Any, bar: tqdm) -> None:
        self.group, self.bar = group, bar

    def __getattr__(self, name: str) -> Any:
        return getattr(self.group, name)

    def step_wait(self) -> Any:
        out = self.group.step_wait()
        self.bar.update(self.group.num_envs)
        return out


def evaluate_on_seeds(policy: Any, train_cfg: Any, cfg: QuickstartConfig, label: str) -> dict[str, Any]:
    """Success of the deterministic policy over `eval_episodes` episodes on the fixed seeds."""
    from lerobot_korr.envs import make_vector_env
    from lerobot_korr.rl.config import env_episode_length, replace_env
    from lerobot_korr.rl.rollout import evaluate

    num_envs = min(cfg.eval_num_envs, cfg.eval_episodes)
    max_steps = int(env_episode_length(train_cfg.env) or 10 * train_cfg.steps_per_iteration) + 1
    rounds = math.ceil(cfg.eval_episodes / num_envs)
    workers = min(train_cfg.num_workers, num_envs)
    overlap = cfg.overlap and workers >= 2
    # Both policies are measured to the full episode cap, whatever the training config's early_failure.
    eval_env = replace_env(train_cfg.env, early_failure=False)
    vec_env = make_vector_env(eval_env, num_envs=num_envs, num_workers=workers, overlap=overlap)
    # The same diffusion noise stream for both policies, so the seeds are all that differs between runs.
    torch.manual_seed(cfg.eval_seed)
    bar = tqdm(total=rounds * num_envs * max_steps, unit="step", desc=f"eval {label}", dynamic_ncols=True)
    try:
        device = getattr(policy.config, "device", None) or "cpu"
        stats = evaluate(
            policy,
            ProgressEnv(vec_env, bar),
            num_envs,
            cfg.eval_episodes,
            cfg.eval_seed,
            device,
            max_steps,
            overlap=overlap,
        )
    finally:
        bar.total = bar.n  # episodes that all end early finish the evaluation before the cap
        bar.close()
        vec_env.close()
    return {
        "success_rate": stats.success_rate,
        "successes": int(sum(stats.successes)),
        "episodes": stats.count,
        "mean_episode_length": stats.mean_length,
    }


def shown(path: Path) -> str:
    """A path as the user would type it here: relative to the current directory when inside it."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def full_experiment_command(train_config_path: Path, base: Path) -> str:
    return (
        f"lerobot-korr-train --config_path={shown(train_config_path)} "
        f"--policy.base_policy_path={shown(base)} --output_dir=outputs/{Path(train_config_path).stem}"
    )


def quickstart(cfg: QuickstartConfig) -> dict[str, Any]:
    """Evaluate the base, refine it, evaluate the refined policy; returns the summary (also written to
    `<output_dir>/quickstart.json`), with `interrupted: true` if training was stopped by Ctrl-C."""
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.checkpoint import BEST_DIR, PRETRAINED_DIR
    from lerobot_korr.rl.metrics import CURVE_PNG, METRICS_CSV
    from lerobot_korr.rl.trainer import train

    base = base_path(cfg)
    train_cfg, train_config_path, full_env_steps = train_config(cfg, base)
    run_dir = Path(train_cfg.output_dir)
    env = train_cfg.env
    task = f"{getattr(env, 'task', env.type)}/{getattr(env, 'randomness', '')}".rstrip("/")
    if train_cfg.resume:
        logging.info("Continuing the training run in %s", run_dir)

    base_policy = KORRPolicy(train_cfg.policy)
    base_policy.eval()
    base_eval = evaluate_on_seeds(base_policy, train_cfg, cfg, "base")
    del base_policy

    result = train(train_cfg)
    summary: dict[str, Any] = {
        "task": task,
        "base_policy_path": shown(base),
        "eval_seeds": [cfg.eval_seed, cfg.eval_seed + cfg.eval_episodes - 1],
        "base": base_eval,
        "training": {
            "run_dir": shown(run_dir),
            "iterations": result.iterations,
            "env_steps": result.env_steps,
            "training_curve": shown(run_dir / CURVE_PNG),
            "metrics": shown(run_dir / METRICS_CSV),
        },
        "interrupted": result.interrupted,
        "full_experiment": {
            "command": full_experiment_command(train_config_path, base),
            "env_steps": full_env_steps,
        },
    }
    if not result.interrupted:
        refined_dir = run_dir / BEST_DIR / PRETRAINED_DIR
        if not refined_dir.is_dir():
            raise QuickstartError(f"The training run wrote no best policy to {refined_dir}")
        refined = KORRPolicy.from_pretrained(refined_dir)
        refined.eval()
        summary["refined"] = {
            "path": shown(refined_dir),
            **evaluate_on_seeds(refined, train_cfg, cfg, "refined"),
        }
        best_info = json.loads((run_dir / BEST_DIR / "eval_info.json").read_text())
        summary["refined"]["training_iteration"] = best_info.get("iteration")
    Path(cfg.output_dir).mkdir(parents=True, exist_ok=True)
    from lerobot_korr.rl.evaluation import write_json_record

    write_json_record(Path(cfg.output_dir) / RESULTS_FILE, summary)
    return summary


def report(summary: dict[str, Any], cfg: QuickstartConfig) -> str:
    def line(name: str, ev: dict[str, Any]) -> str:
        return f"  {name:<34} {ev['success_rate']:6.1%}  ({ev['successes']}/{ev['episodes']} episodes)"

    training = summary["training"]
    first, last = summary["eval_seeds"]
    lines = [f"KORR quickstart on {summary['task']}, success on seeds {first}-{last}:"]
    lines.append(line("base policy", summary["base"]))
    if "refined" in summary:
        refined = summary["refined"]
        lines.append(line(f"refined ({training['env_steps']:,} env steps)", refined))
        lines.append(
            f"Refined policy: {refined['path']} (best training evaluation, iteration "
            f"{refined['training_iteration']})"
        )
    lines.append(f"Training curve: {training['training_curve']} (metrics: {training['metrics']})")
    lines.append(f"Summary: {shown(Path(cfg.output_dir) / RESULTS_FILE)}")
    full = summary["full_experiment"]
    lines.append(f"The full experiment ({full['env_steps']:,} env steps):\n  {full['command']}")
    return "\n".join(lines)


@draccus.wrap()
def quickstart_cli(cfg: QuickstartConfig) -> int:
    summary = quickstart(cfg)
    if summary["interrupted"]:
        print(report(summary, cfg))
        logging.warning("Training was stopped; run the same command again to continue it.")
        return EXIT_INTERRUPTED
    print(report(summary, cfg))
    return 0


def main() -> int:
    from lerobot.utils.utils import init_logging

    from lerobot_korr.rl.checkpoint import CheckpointError
    from lerobot_korr.rl.features import FeatureMismatchError
    from lerobot_korr.rl.rollout import NonFiniteError

    init_logging()
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        return quickstart_cli()
    except KeyboardInterrupt:
        logging.warning("Stopped; run the same command again to continue.")
        return EXIT_INTERRUPTED
    except (QuickstartError, NonFiniteError, FeatureMismatchError, CheckpointError, FileExistsError) as e:
        logging.error("%s", e)
        return 1
    except ValueError as e:
        logging.error("%s", e)
        return 1


if __name__ == "__main__":
    sys.exit(main())
