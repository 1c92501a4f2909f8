"""Env throughput against bare physics, and vector envs against a single env, measured in one run.

    python benchmarks/bench_env.py [--steps 300] [--envs-per-worker 4]

Replays one expert episode's actions (one_leg, seed 0) so every variant does the same physics:
- bare: `mj_step` x 50 substeps per control step, with the recorded joint targets (no IK, no obs);
- env: `FurnitureEnv.step` (IK + physics + thread + observation);
- vector: `BatchedVectorEnv` with all cores as workers and several envs each, and gymnasium's
  AsyncVectorEnv with one env per process, for comparison.
Targets on 2 cores: env <= 1.5x bare; batched vector >= 1.6x single env.
Shared VMs are noisy, so the variants run interleaved for several rounds and the median is reported.
"""

import argparse
import os
import time

import gymnasium as gym
import mujoco
import numpy as np

from lerobot_korr.envs import GYM_ID, FurnitureEnvConfig, make_vector_env
from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import N_SUBSTEPS, FurnitureEnv


def record(steps: int) -> tuple[np.ndarray, np.ndarray]:
    env = FurnitureEnv()
    env.reset(seed=0)
    expert = make_expert(env)
    expert.reset()
    actions, ctrls = [], []
    for _ in range(steps):
        actions.append(expert.act())
        env.step(actions[-1])
        ctrls.append(env.world.data.ctrl.copy())
    return np.array(actions), np.array(ctrls)


def bench_bare(ctrls: np.ndarray) -> float:
    env = FurnitureEnv()
    env.reset(seed=0)
    model, data = env.world.model, env.world.data
    start = time.perf_counter()
    for ctrl in ctrls:
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data, nstep=N_SUBSTEPS)
        env.furniture_task.after_step()
    return len(ctrls) / (time.perf_counter() - start)


def bench_env(actions: np.ndarray) -> float:
    env = FurnitureEnv()
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    return len(actions) / (time.perf_counter() - start)


def bench_vector(vec, actions: np.ndarray) -> float:
    vec.reset(seed=[0] * vec.num_envs)
    batch = np.repeat(actions[:, None], vec.num_envs, axis=1)
    vec.step(batch[0])  # warm up the pipes
    start = time.perf_counter()
    for a in batch[1:]:
        vec.step(a)
    rate = (len(batch) - 1) * vec.num_envs / (time.perf_counter() - start)
    vec.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--envs-per-worker", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    actions, ctrls = record(args.steps)
    n_envs = cores * args.envs_per_worker
    cfg = FurnitureEnvConfig()
    runs: dict[str, list[float]] = {"bare": [], "single": [], "batched": [], "per_process": []}
    for _ in range(args.rounds):
        runs["bare"].append(bench_bare(ctrls))
        runs["single"].append(bench_env(actions))
        runs["batched"].append(bench_vector(make_vector_env(cfg, n_envs, num_workers=cores), actions))
        runs["per_process"].append(
            bench_vector(
                gym.vector.AsyncVectorEnv(
                    [lambda: gym.make(GYM_ID, **cfg.gym_kwargs)] * n_envs, context="forkserver"
                ),
                actions,
            )
        )
    bare, single, batched, per_process = (float(np.median(runs[k])) for k in runs)
    print(
        f"machine: {cores} cores; one_leg low, {args.steps} control steps of {N_SUBSTEPS} physics substeps, "
        f"median of {args.rounds} interleaved rounds"
    )
    print(f"bare mj_step (same sim time)        : {bare:8.1f} control steps/s")
    print(
        f"FurnitureEnv.step                   : {single:8.1f} steps/s   "
        f"cost {bare / single:.2f}x bare (target <= 1.5x)"
    )
    print(
        f"BatchedVectorEnv {n_envs} envs / {cores} workers: {batched:8.1f} steps/s   "
        f"{batched / single:.2f}x single "
        "(target >= 1.6x)"
    )
    print(
        f"AsyncVectorEnv {n_envs} envs / {n_envs} procs : {per_process:8.1f} steps/s   "
        f"{per_process / single:.2f}x single"
    )


if __name__ == "__main__":
    main()
