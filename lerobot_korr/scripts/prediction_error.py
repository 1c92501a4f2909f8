"""`lerobot-korr-prediction-error`: how far ahead each refined policy's dynamics model predicts well.

    lerobot-korr-prediction-error --policies='[results/korr/best, results/resip_mlp/best]' \\
        --env.task=one_leg --env.randomness=low --seed=300000 --n_episodes=10 --horizon=20 \\
        --output=results/prediction_error.json --plot=results/prediction_error.png

The rollouts are held-out episodes of `rollout_policy` (default: the first policy), all models are scored
on the same ones, so they must share one base (its normalization defines the state and action spaces).
For each model and horizon k the record holds the mean and std over rollouts of the k-step MSE and of the
MSE relative to the targets' variance (see `lerobot_korr/rl/prediction.py`); the plot shows the latter,
mean +- std over rollouts, as the paper's Fig. 4b does with MSE.
"""

from __future__ import annotations

import logging
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import draccus
import numpy as np
import torch
from tqdm import tqdm

from lerobot_korr.envs.configs import FurnitureEnvConfig
from lerobot_korr.scripts.evaluate import load_policy


@dataclass
class PredictionErrorConfig:
    # korr saves whose dynamics model is scored (dynamics=koopman or mlp), local folders or Hub ids.
    policies: list[str] = field(default_factory=list)
    # The policy that drives the held-out rollouts; default: the first of `policies`.
    rollout_policy: str | None = None
    env: FurnitureEnvConfig = field(default_factory=FurnitureEnvConfig)
    # Rollout i is reset with seed `seed + i`: keep it apart from training, demos and evaluation seeds.
    seed: int = 300_000
    n_episodes: int = 10
    # Longest prediction horizon k, in env steps.
    horizon: int = 20
    num_envs: int = 5
    num_workers: int = 2
    device: str = "cpu"
    output: Path | None = None
    plot: Path | None = None
    torch_num_threads: int = 0


def _label(path: str, policy: Any) -> str:
    cfg = policy.config
    name = {"koopman": f"Koopman ({cfg.koopman_operator} A)", "mlp": "MLP dynamics"}[cfg.dynamics]
    return f"{name}: {path}"


def check_same_base(paths: list[str], policies: list[Any]) -> None:
    dirs = {Path(p.base_dir).resolve() for p in policies}
    if len(dirs) > 1:
        listed = "; ".join(f"{path}: {p.base_dir}" for path, p in zip(paths, policies, strict=True))
        raise ValueError(f"the policies refine different bases, so their state spaces differ: {listed}")


def record_rollouts(policy: Any, cfg: PredictionErrorConfig) -> tuple[list[Any], list[bool]]:
    from lerobot_korr.envs import make_vector_env
    from lerobot_korr.rl.prediction import TrajectoryRecorder
    from lerobot_korr.rl.rollout import evaluate

    num_envs = min(cfg.num_envs, cfg.n_episodes)
    vec_env = make_vector_env(cfg.env, num_envs=num_envs, num_workers=min(cfg.num_workers, num_envs))
    max_steps = int(vec_env.get_attr("episode_length")[0])
    recorder = TrajectoryRecorder()
    torch.manual_seed(cfg.seed)
    with tqdm(total=cfg.n_episodes, desc="held-out rollouts", unit="ep") as bar:
        try:
            stats = evaluate(
                policy,
                vec_env,
                num_envs,
                cfg.n_episodes,
                cfg.seed,
                cfg.device,
                max_steps,
                on_episode=lambda _: bar.update(1),
                on_step=recorder,
            )
        finally:
            vec_env.close()
    return recorder.trajectories(), stats.successes


def prediction_error(cfg: PredictionErrorConfig) -> dict[str, Any]:
    from lerobot_korr.rl.evaluation import git_revision, machine_description
    from lerobot_korr.rl.prediction import multistep_errors

    if not cfg.policies:
        raise ValueError("--policies names no policy: give the korr saves whose dynamics to score")
    if cfg.torch_num_threads > 0:
        torch.set_num_threads(cfg.torch_num_threads)
    policies = [load_policy(path, cfg.device) for path in cfg.policies]
    for path, policy in zip(cfg.policies, policies, strict=True):
        if getattr(policy.config, "dynamics", "none") not in ("koopman", "mlp"):
            raise ValueError(f"{path} has no dynamics model (dynamics={policy.config.dynamics!r})")
    rollout_path = cfg.rollout_policy or cfg.policies[0]
    driver = policies[0] if rollout_path == cfg.policies[0] else load_policy(rollout_path, cfg.device)
    check_same_base([*cfg.policies, rollout_path], [*policies, driver])

    t0 = time.perf_counter()
    trajectories, successes = record_rollouts(driver, cfg)
    models = []
    for path, policy in zip(cfg.policies, policies, strict=True):
        errors = multistep_errors(policy.dynamics, trajectories, cfg.horizon)
        models.append(
            {
                "policy": path,
                "label": _label(path, policy),
                "dynamics": policy.config.dynamics,
                "koopman_operator": getattr(policy.config, "koopman_operator", None),
                **{f"{key}_mean": v.mean(axis=0).tolist() for key, v in errors.items()},
                **{f"{key}_std": v.std(axis=0).tolist() for key, v in errors.items()},
                "rollouts_used": int(errors["mse"].shape[0]),
            }
        )
    return {
        "rollout_policy": rollout_path,
        "task": cfg.env.task,
        "randomness": cfg.env.randomness,
        "disturbance": cfg.env.disturbance,
        "seeds": [cfg.seed, cfg.seed + cfg.n_episodes - 1],
        "rollout_lengths": [int(t.states.shape[0]) for t in trajectories],
        "rollout_success": successes,
        "horizon": cfg.horizon,
        "models": models,
        "wall_s": round(time.perf_counter() - t0, 1),
        "command": shlex.join(["lerobot-korr-prediction-error", *sys.argv[1:]]),
        "git_revision": git_revision(Path(__file__).parent),
        "machine": machine_description(),
    }


def plot_prediction_error(record: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    k = np.arange(1, record["horizon"] + 1)
    for model in record["models"]:
        mean, std = np.array(model["relative_mse_mean"]), np.array(model["relative_mse_std"])
        ax.plot(k, mean, "o-", markersize=3, label=model["label"])
        ax.fill_between(k, np.maximum(mean - std, 1e-6), mean + std, alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("prediction horizon k (env steps)")
    ax.set_ylabel("k-step MSE / variance of targets")
    n = len(record["rollout_lengths"])
    ax.set_title(f"{record['task']} {record['randomness']}: {n} held-out rollouts (mean ± std)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}")
    fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    tmp.replace(path)
    return path


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    import lerobot_korr  # noqa: F401 - registers the korr policy and the furniture env

    cfg = draccus.parse(config_class=PredictionErrorConfig)
    try:
        record = prediction_error(cfg)
    except (FileNotFoundError, ValueError) as e:
        logging.error("%s", e)
        return 1
    for model in record["models"]:
        rel = model["relative_mse_mean"]
        print(f"{model['label']}: relative MSE k=1 {rel[0]:.3g}, k={record['horizon']} {rel[-1]:.3g}")
    if cfg.output is not None:
        from lerobot_korr.rl.evaluation import write_json_record

        print(f"record: {write_json_record(cfg.output, record)}")
    if cfg.plot is not None:
        print(f"plot: {plot_prediction_error(record, cfg.plot)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
