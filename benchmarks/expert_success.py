"""Success rate of the scripted expert over a fixed range of seeds, per randomness level.

    python benchmarks/expert_success.py --task one_leg --levels low med high --episodes 100 \\
        --out results/expert_success.json

Seeds 0..N-1 for each level; episodes run in parallel processes (one env each).
"""

import argparse
import json
import multiprocessing as mp
import os
import platform
import subprocess
import time

import numpy as np
from tqdm import tqdm


def _episode(args: tuple[str, str, bool, int]) -> tuple[bool, int]:
    from lerobot_korr.envs.experts import make_expert
    from lerobot_korr.envs.furniture_env import FurnitureEnv

    task, level, disturbance, seed = args
    env = FurnitureEnv(task=task, randomness=level, disturbance=disturbance)
    env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    for step in range(1, env.episode_length + 1):
        _, _, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            return bool(info["is_success"]), step
    return False, env.episode_length


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="one_leg")
    parser.add_argument("--levels", nargs="+", default=["low", "med"])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--disturbance", action="store_true")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    revision = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    report = {
        "command": "python benchmarks/expert_success.py " + " ".join(os.sys.argv[1:]),
        "git_revision": revision,
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
        "task": args.task,
        "disturbance": args.disturbance,
        "levels": {},
    }
    ctx = mp.get_context("forkserver")
    with ctx.Pool(os.cpu_count() or 1) as pool:
        for level in args.levels:
            start = time.time()
            jobs = [(args.task, level, args.disturbance, seed) for seed in range(args.episodes)]
            results = list(tqdm(pool.imap(_episode, jobs), total=len(jobs), desc=level))
            success = np.array([r[0] for r in results])
            lengths = np.array([r[1] for r in results])
            report["levels"][level] = {
                "episodes": args.episodes,
                "seeds": f"0-{args.episodes - 1}",
                "success_rate": float(success.mean()),
                "failed_seeds": [int(s) for s in np.flatnonzero(~success)],
                "mean_steps_successful": float(lengths[success].mean()) if success.any() else None,
                "wall_s": round(time.time() - start, 1),
            }
            print(f"{args.task}/{level}: {success.mean():.1%} over {args.episodes} seeds")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
