"""Env throughput against bare physics, and vector envs against a single env, measured in one run.

    python benchmarks/bench_env.py [--steps 200] [--chunk 10] [--rounds 60] [--envs-per-worker 4]

Replays one expert episode's actions (one_leg, seed 0) so every variant does the same physics:
- bare: `mj_step` x 50 substeps per control step, with the recorded joint targets (no IK, no obs);
- env: `FurnitureEnv.step` (IK + physics + thread + observation);
- vector: `BatchedVectorEnv` on all cores (the calling process steps a share); for comparison the
  same with the caller only waiting, and gymnasium's AsyncVectorEnv with one env per process;
- ceiling: one single env per core in its own process, synchronized once per chunk, not per step
  (what the cores give with no handoff cost at all).
Targets on 2 cores: env <= 1.5x bare; batched vector >= 1.6x single env.

Shared VMs drift by tens of percent over seconds, so the variants take turns in short chunks (the
same `--chunk` control steps of the episode each, all variants in lockstep) and each ratio is the
median over rounds of the two rates measured back to back in that round.
"""

import argparse
import multiprocessing as mp
import os
import time
from collections.abc import Callable

import gymnasium as gym
import mujoco
import numpy as np

from lerobot_korr.envs import GYM_ID, FurnitureEnvConfig, make_vector_env
from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import N_SUBSTEPS, FurnitureEnv
from lerobot_korr.envs.tasks import TASKS
from lerobot_korr.envs.vector import BatchedVectorEnv, FurnitureEnvFactory


def record(steps: int, task: str = "one_leg") -> tuple[np.ndarray, np.ndarray]:
    env = FurnitureEnv(task=task)
    env.reset(seed=0)
    expert = make_expert(env)
    expert.reset()
    actions, ctrls = [], []
    for _ in range(steps):
        actions.append(expert.act())
        env.step(actions[-1])
        ctrls.append(env.world.data.ctrl.copy())
    return np.array(actions), np.array(ctrls)


class Bare:
    """Physics only: the recorded joint targets fed to `mj_step`, plus the thread's bookkeeping."""

    def __init__(self, ctrls: np.ndarray, task: str = "one_leg"):
        self.env, self.ctrls = FurnitureEnv(task=task), ctrls

    def reset(self) -> None:
        self.env.reset(seed=0)

    def run(self, start: int, n: int) -> float:
        model, data = self.env.world.model, self.env.world.data
        begin = time.perf_counter()
        for ctrl in self.ctrls[start : start + n]:
            data.ctrl[:] = ctrl
            mujoco.mj_step(model, data, nstep=N_SUBSTEPS)
            self.env.furniture_task.after_step()
        return n / (time.perf_counter() - begin)

    def close(self) -> None:
        self.env.close()


class Single:
    def __init__(self, actions: np.ndarray, task: str = "one_leg"):
        self.env, self.actions = FurnitureEnv(task=task), actions

    def reset(self) -> None:
        self.env.reset(seed=0)

    def run(self, start: int, n: int) -> float:
        begin = time.perf_counter()
        for action in self.actions[start : start + n]:
            self.env.step(action)
        return n / (time.perf_counter() - begin)

    def close(self) -> None:
        self.env.close()


class Vector:
    """Any gymnasium vector env, every env replaying the same actions."""

    def __init__(self, vec: gym.vector.VectorEnv, actions: np.ndarray):
        self.vec = vec
        self.batch = np.repeat(actions[:, None], vec.num_envs, axis=1)

    def reset(self) -> None:
        self.vec.reset(seed=[0] * self.vec.num_envs)

    def run(self, start: int, n: int) -> float:
        begin = time.perf_counter()
        for action in self.batch[start : start + n]:
            self.vec.step(action)
        return n * self.vec.num_envs / (time.perf_counter() - begin)

    def close(self) -> None:
        self.vec.close()


def _free_runner(conn, actions: np.ndarray) -> None:
    env = Single(actions)
    while (msg := conn.recv()) is not None:
        if msg == "reset":
            env.reset()
            conn.send(None)
        else:
            conn.send(env.run(*msg))
    env.close()


class FreeRunning:
    """The ceiling: one single env per core, each running its whole chunk with no per-step handoff."""

    def __init__(self, actions: np.ndarray, n_procs: int):
        ctx = mp.get_context("forkserver")
        self.conns, self.procs = [], []
        for _ in range(n_procs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_free_runner, args=(child, actions), daemon=True)
            proc.start()
            self.conns.append(parent)
            self.procs.append(proc)

    def _all(self, msg) -> None:
        for conn in self.conns:
            conn.send(msg)
        for conn in self.conns:
            conn.recv()

    def reset(self) -> None:
        self._all("reset")

    def run(self, start: int, n: int) -> float:
        begin = time.perf_counter()
        self._all((start, n))
        return n * len(self.conns) / (time.perf_counter() - begin)

    def close(self) -> None:
        for conn, proc in zip(self.conns, self.procs, strict=True):
            conn.send(None)
            proc.join(timeout=5)


def measure(variants: dict[str, object], steps: int, chunk: int, rounds: int) -> dict[str, list[float]]:
    rates: dict[str, list[float]] = {name: [] for name in variants}
    start = steps  # forces a reset before the first round
    for _ in range(rounds):
        if start + chunk > steps:
            for variant in variants.values():
                variant.reset()
            start = 0
        for name, variant in variants.items():
            rates[name].append(variant.run(start, chunk))
        start += chunk
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=200, help="length of the recorded expert segment")
    parser.add_argument("--chunk", type=int, default=10, help="control steps per variant per round")
    parser.add_argument("--rounds", type=int, default=60)
    parser.add_argument("--envs-per-worker", type=int, default=4)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args()
    if not 1 <= args.chunk <= args.steps:
        parser.error("--chunk must be between 1 and --steps")
    cores = os.cpu_count() or 1
    n_envs = cores * args.envs_per_worker
    cfg = FurnitureEnvConfig()
    actions, ctrls = record(args.steps)

    def gym_env() -> gym.Env:
        return gym.make(GYM_ID, **cfg.gym_kwargs)

    factories: list[Callable[[], gym.Env]] = [FurnitureEnvFactory(cfg.gym_kwargs) for _ in range(n_envs)]
    variants = {
        "bare": Bare(ctrls),
        "single": Single(actions),
        "batched": Vector(make_vector_env(cfg, n_envs, num_workers=cores), actions),
        "batched_idle_caller": Vector(
            BatchedVectorEnv(factories, num_workers=cores, step_in_caller=False), actions
        ),
        "per_process": Vector(gym.vector.AsyncVectorEnv([gym_env] * n_envs, context="forkserver"), actions),
        "free_running": FreeRunning(actions, cores),
    }
    for variant in variants.values():  # first steps pay for lazy allocations and pipe set-up
        variant.reset()
        variant.run(0, 2)
    try:
        rates = measure(variants, args.steps, args.chunk, args.rounds)
    finally:
        for variant in variants.values():
            variant.close()

    def rate(name: str) -> float:
        return float(np.median(rates[name]))

    def ratio(num: str, den: str) -> float:
        return float(np.median(np.array(rates[num]) / np.array(rates[den])))

    print(
        f"machine: {cores} cores; one_leg low, {args.rounds} rounds of {args.chunk} control steps "
        f"({N_SUBSTEPS} physics substeps each) per variant; medians over rounds"
    )
    rows = [
        ("bare mj_step (same sim time)", "bare", "control steps/s"),
        ("FurnitureEnv.step", "single", f"cost {ratio('bare', 'single'):.2f}x bare (target <= 1.5x)"),
        (
            f"BatchedVectorEnv {n_envs} envs, {cores} procs",
            "batched",
            f"{ratio('batched', 'single'):.2f}x single (target >= 1.6x)",
        ),
        (
            f"  same, {cores} workers + idle caller",
            "batched_idle_caller",
            f"{ratio('batched_idle_caller', 'single'):.2f}x single",
        ),
        (
            f"AsyncVectorEnv {n_envs} envs, {n_envs} procs",
            "per_process",
            f"{ratio('per_process', 'single'):.2f}x single",
        ),
        (
            f"ceiling: {cores} single envs, unsynchronized",
            "free_running",
            f"{ratio('free_running', 'single'):.2f}x single",
        ),
    ]
    for label, name, note in rows:
        unit = "" if name == "bare" else "steps/s  "
        print(f"{label:<42}: {rate(name):7.1f} {unit}{note}")
    spread = np.percentile(np.array(rates["batched"]) / np.array(rates["single"]), [25, 75])
    print(f"BatchedVectorEnv / single, middle half of the rounds: {spread[0]:.2f}-{spread[1]:.2f}x")
    print(f"BatchedVectorEnv reaches {ratio('batched', 'free_running'):.0%} of the ceiling")
    for task in args.tasks:
        task_actions, task_ctrls = record(args.steps, task)
        pair = {"bare": Bare(task_ctrls, task), "single": Single(task_actions, task)}
        for variant in pair.values():
            variant.reset()
            variant.run(0, 2)
        rates = measure(pair, args.steps, args.chunk, args.rounds)
        label = f"{task}: bare / FurnitureEnv.step"
        print(
            f"{label:<42}: {rate('bare'):7.1f} / {rate('single'):7.1f} steps/s  "
            f"cost {ratio('bare', 'single'):.2f}x bare (target <= 1.5x)"
        )


if __name__ == "__main__":
    main()
