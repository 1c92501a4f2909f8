"""`lerobot-korr-eval`: the success rate of a policy on fixed seeds, with its 95 % confidence interval.

    lerobot-korr-eval --policy.path=policies/dp_one_leg_low --env.task=one_leg --env.randomness=low \\
        --seed=100000 --n_episodes=200 --output=results/base_one_leg_low.json

`--policy.path` is a `korr` save (local or Hub) or any LeRobot chunking checkpoint; a plain checkpoint
is wrapped in a fresh `korr`, whose zero-initialized residual reproduces it exactly, so bases and
refined policies are measured by the same code. Episode i runs on seed `seed + i`; the deterministic
residual (its mean) acts. The JSON output holds every episode's outcome, the command, the git
revision and the machine, so anyone can re-run a number and compare.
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
import torch
from tqdm import tqdm

from lerobot_korr.envs.configs import FurnitureEnvConfig

# KORRConfig's fields that say how the frozen base samples.
BASE_SAMPLING = ("base_noise_scheduler", "base_num_inference_steps", "base_initial_noise", "base_noise_seed")


@dataclass
class PolicyRef:
    # A korr save or a LeRobot chunking-policy checkpoint: local folder or Hub repo id.
    path: str = "policies/dp_one_leg_low"
    device: str = "cpu"
    # How a plain checkpoint's base samples (KORRConfig's fields of the same names; `None` keeps the
    # checkpoint's own). A korr save runs its base as it was refined, so these are refused for one.
    base_noise_scheduler: str | None = None
    base_num_inference_steps: int | None = None
    base_initial_noise: str | None = None
    base_noise_seed: int | None = None
    # How the base's denoiser runs ("eager" or "torchscript", KORRConfig.base_runtime), for a korr save
    # as well: the same weights and sampler, another rounding. `None` keeps the checkpoint's own.
    base_runtime: str | None = None

    def base_sampling(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in BASE_SAMPLING if getattr(self, name) is not None}


@dataclass
class EvalConfig:
    policy: PolicyRef = field(default_factory=PolicyRef)
    env: FurnitureEnvConfig = field(default_factory=FurnitureEnvConfig)
    # Episode i is reset with seed `seed + i`. Keep evaluation seeds apart from training data
    # (demonstrations use 1000+) and from the trainer's evaluation seeds.
    seed: int = 100_000
    n_episodes: int = 200
    # Envs stepped together (one batched base inference a step) over `num_workers` processes.
    num_envs: int = 8
    num_workers: int = 2
    # Where to write the JSON record; none prints only.
    output: Path | None = None
    torch_num_threads: int = 0
    # Step two groups of envs apart, one's physics running while the policy decides for the other
    # (docs/speed.md); needs num_workers >= 2 and num_envs >= 2, and runs best with --torch_num_threads=1
    # on 2 cores. The episodes are the same with a deterministic base; with a random one (DDPM) the noise
    # is drawn in another order, so off by default to keep records re-runnable as they were made.
    overlap: bool = False


def load_policy(
    path: str,
    device: str = "cpu",
    base_sampling: dict[str, Any] | None = None,
    base_runtime: str | None = None,
) -> Any:
    """A `KORRPolicy` for `path`: loaded if it is a korr save, else wrapped around the checkpoint, whose
    base samples as `base_sampling` (KORRConfig fields) says; its denoiser runs with `base_runtime`
    (`None`: the checkpoint's own)."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy

    local = Path(path)
    if local.exists() and not (local / "config.json").is_file():
        raise FileNotFoundError(f"{local} holds no config.json: it is not a LeRobot policy checkpoint")
    config = PreTrainedConfig.from_pretrained(path)
    if config.type == "korr":
        if base_sampling:
            raise ValueError(
                f"{path} is a korr save, which runs its base as it was refined; "
                f"--policy.{', --policy.'.join(base_sampling)} apply to a plain base checkpoint only"
            )
        policy = KORRPolicy.from_pretrained(path)
    else:
        policy = KORRPolicy(KORRConfig(base_policy_path=path, device=device, **(base_sampling or {})))
    if base_runtime is not None:
        policy.frozen_base.use_runtime(base_runtime)
        policy.config.base_runtime = base_runtime
    return policy.to(device).eval()


def run_episodes(policy: Any, env_cfg: FurnitureEnvConfig, cfg: EvalConfig) -> dict[str, Any]:
    """Every episode's outcome on seeds seed..seed+n-1: the trainer's evaluation loop, with a progress bar."""
    from lerobot_korr.envs import make_vector_env
    from lerobot_korr.rl.features import check_env_spaces
    from lerobot_korr.rl.rollout import evaluate

    num_envs = min(cfg.num_envs, cfg.n_episodes)
    vec_env = make_vector_env(
        env_cfg, num_envs=num_envs, num_workers=min(cfg.num_workers, num_envs), overlap=cfg.overlap
    )
    max_steps = int(vec_env.get_attr("episode_length")[0])
    bar = tqdm(total=cfg.n_episodes, desc=f"eval {env_cfg.task}/{env_cfg.randomness}", unit="ep")
    successes = 0

    def on_episode(success: bool) -> None:
        nonlocal successes
        successes += success
        bar.update(1)
        bar.set_postfix(success=f"{successes / bar.n:.1%}")

    try:
        # Refuse a policy whose base was trained on other features before any episode runs.
        obs, _ = vec_env.reset(seed=cfg.seed)
        check_env_spaces(vec_env, obs, policy)
        stats = evaluate(
            policy,
            vec_env,
            num_envs,
            cfg.n_episodes,
            cfg.seed,
            cfg.policy.device,
            max_steps,
            on_episode,
            overlap=cfg.overlap,
        )
    finally:
        bar.close()
        vec_env.close()
    return {
        "successes": stats.successes,
        "lengths": stats.lengths,
        "returns": stats.returns,
        "max_steps": max_steps,
    }


def evaluate_policy(cfg: EvalConfig) -> dict[str, Any]:
    from lerobot_korr.rl.evaluation import git_revision, machine_description, wilson_interval

    if cfg.n_episodes < 1 or cfg.num_envs < 1:
        raise ValueError(f"n_episodes and num_envs must be positive, got {cfg.n_episodes} and {cfg.num_envs}")
    if cfg.torch_num_threads > 0:
        torch.set_num_threads(cfg.torch_num_threads)
    # The code that runs is the checkout as it is now (a long evaluation may see later commits land).
    revision = git_revision(Path(__file__).parent)
    policy = load_policy(
        cfg.policy.path, cfg.policy.device, cfg.policy.base_sampling(), cfg.policy.base_runtime
    )
    # The diffusion base draws noise from torch's generator: seed it so a record can be re-run exactly.
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    episodes = run_episodes(policy, cfg.env, cfg)
    wall = time.perf_counter() - t0
    n_success = int(sum(episodes["successes"]))
    low, high = wilson_interval(n_success, cfg.n_episodes)
    return {
        "policy": cfg.policy.path,
        "base_sampling": {name: getattr(policy.config, name) for name in BASE_SAMPLING},
        "base_runtime": policy.config.base_runtime,
        "task": cfg.env.task,
        "randomness": cfg.env.randomness,
        "disturbance": cfg.env.disturbance,
        "early_failure": cfg.env.early_failure,
        "success": n_success / cfg.n_episodes,
        "ci95": [low, high],
        "successes": n_success,
        "episodes": cfg.n_episodes,
        "seeds": [cfg.seed, cfg.seed + cfg.n_episodes - 1],
        "env_steps": int(sum(episodes["lengths"])),
        "wall_s": round(wall, 1),
        "overlap": cfg.overlap,
        "command": shlex.join(["lerobot-korr-eval", *sys.argv[1:]]),
        "git_revision": revision,
        "machine": machine_description(),
        "episode_success": episodes["successes"],
        "episode_length": episodes["lengths"],
        "episode_return": episodes["returns"],
    }


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    import lerobot_korr  # noqa: F401 - registers the korr policy and the furniture env

    cfg = draccus.parse(config_class=EvalConfig)
    try:
        record = evaluate_policy(cfg)
    except (FileNotFoundError, ValueError) as e:
        logging.error("%s", e)
        return 1
    lo, hi = record["ci95"]
    print(
        f"{record['task']}/{record['randomness']} {'w/' if record['disturbance'] else 'w/o'} disturbance: "
        f"success {record['successes']}/{record['episodes']} = {record['success']:.1%} "
        f"(95% CI {lo:.1%}-{hi:.1%}), seeds {record['seeds'][0]}-{record['seeds'][1]}"
    )
    if cfg.output is not None:
        from lerobot_korr.rl.evaluation import write_json_record

        print(f"record: {write_json_record(cfg.output, record)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
