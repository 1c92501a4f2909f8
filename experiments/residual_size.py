"""How far PPO moved a refined residual: the size of its mean against its exploration noise, along the
policy's own deterministic rollouts.

PPO's trust region (the clipped ratio, the KL stop) is measured in the sampled residual's own units: with
a fixed std s, a mean shift d changes a sample's log-ratio by about (d / s) N(0, 1), so the clip at 0.2
holds each update to a shift of a fraction of s. A residual whose mean is still a fraction of its std
after the whole budget has changed the executed action by less than its own exploration noise, which the
config keeps small because the base fails under more (results/exploration_noise_one_leg_low.md).

    python experiments/residual_size.py \\
        --policies=runs/resip_vs_korr/resip/checkpoints/000090/pretrained_model \\
        --seed=300000 --n_episodes=2 --output=results/resip_vs_korr/residual_size.json

For each policy and action group (position, rotation, gripper): the mean over visited states of
|residual mean| / std, its 95th percentile, and the executed change `action_scale * |residual mean|` in
normalized action units.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lerobot_korr.envs.furniture_env import ACTION_PARTS


def residual_size(path: str, seed: int, n_episodes: int, episode_length: int | None = None) -> dict:
    """The residual's deterministic mean on every step of episodes seed..seed+n-1 of the policy at `path`."""
    import torch

    from lerobot_korr.envs.furniture_env import FurnitureEnv
    from lerobot_korr.rl.rollout import observation_to_batch, policy_step
    from lerobot_korr.scripts.evaluate import load_policy

    policy = load_policy(path)
    std = policy.actor_log_std.exp().detach().cpu().numpy()
    env = FurnitureEnv(task="one_leg", randomness="low", episode_length=episode_length)
    means = []
    try:
        for episode in range(n_episodes):
            obs, _ = env.reset(seed=seed + episode)
            policy.reset()
            torch.manual_seed(seed + episode)
            for _ in range(env.episode_length):
                batch = observation_to_batch({k: np.asarray(v)[None] for k, v in obs.items()}, "cpu")
                _, _, out, _, action = policy_step(policy, batch, deterministic=True)
                means.append(out.residual[0].detach().cpu().numpy())
                obs, _, terminated, truncated, _ = env.step(action[0])
                if terminated or truncated:
                    break
    finally:
        env.close()
    size = np.abs(np.stack(means))
    ratio = size / std
    scale = float(policy.config.action_scale)
    parts = ACTION_PARTS.items()
    return {
        "policy": path,
        "steps": len(means),
        "std": {name: float(std[part].mean()) for name, part in parts},
        "mean_over_std": {name: float(ratio[:, part].mean()) for name, part in parts},
        "p95_over_std": {name: float(np.percentile(ratio[:, part], 95)) for name, part in parts},
        "executed_change": {name: float(scale * size[:, part].mean()) for name, part in parts},
    }


def main(argv: list[str] | None = None) -> int:
    from lerobot_korr.rl.evaluation import git_revision, machine_description, write_json_record

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policies", required=True, help="comma-separated korr saves")
    parser.add_argument("--seed", type=int, default=300_000)
    parser.add_argument("--n_episodes", type=int, default=2)
    parser.add_argument(
        "--env.episode_length", dest="episode_length", type=int, default=None, help="default: the task's"
    )
    parser.add_argument("--output", type=Path, required=True)
    # One thread: beside a training run on 2 cores, torch's default two threads cost more than they give.
    parser.add_argument("--torch_num_threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.n_episodes < 1:
        parser.error(f"--n_episodes must be positive, got {args.n_episodes}")
    import torch
    from tqdm import tqdm

    torch.set_num_threads(args.torch_num_threads)
    t0 = time.perf_counter()
    paths = args.policies.split(",")
    policies = [
        residual_size(p, args.seed, args.n_episodes, args.episode_length)
        for p in tqdm(paths, desc="residual size", unit="policy")
    ]
    record = {
        "policies": policies,
        "seeds": [args.seed, args.seed + args.n_episodes - 1],
        "wall_s": round(time.perf_counter() - t0, 1),
        "git_revision": git_revision(Path(__file__).parent),
        "machine": machine_description(),
    }
    write_json_record(args.output, record)
    for p in policies:
        sizes = ", ".join(f"{name} {value:.2f}" for name, value in p["mean_over_std"].items())
        print(f"{p['policy']}: |mean|/std {sizes} over {p['steps']} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
