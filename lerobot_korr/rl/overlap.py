"""Rollouts that overlap the policy with the physics (`RolloutCollector(overlap=True)`, `evaluate(...,
overlap=True)`).

The sequential loop decides every env's action, then steps every env, so the env workers wait while the
policy runs and the policy waits while they step. Here the vector env's workers are split into groups
(`BatchedVectorEnv.split_groups`, contiguous env ranges) that step apart: while one group's physics runs in
its worker, the calling process decides for another group, and the frozen base's chunks (the denoising,
the policy's dominant cost) are computed in background threads, one per group with its own sampler state
(`FrozenBase.thread_sampler`), so a group that waits for its chunk holds up neither the other groups'
decisions nor their physics, and two groups' chunks can be computed on two cores at once. Each group's
base query is one batched call for its envs that need a chunk. A group may run up to `MAX_LEAD` steps
ahead of the slowest.

Per env nothing changes: each group has its own rows of the base's chunk queues and observation
histories and of the held exploration noise (`PolicyGroups`, swapped in for the group's calls), so every
env sees the decisions, resets and autoresets of the sequential loop, and what is recorded per step (the
buffer row, reward normalization, episode statistics, callbacks) is done once every group has finished
that step, in env order. With a deterministic base and residual the trajectories are those of the
sequential loop (`tests/test_base_speed.py`); with random ones the random numbers are drawn in another
order, so the episodes are other samples of the same distribution.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from torch import Tensor

# How many steps a group may run ahead of the slowest group: enough to keep stepping through another
# group's base chunk (a few steps' physics), while the per-step records waiting for it stay few.
MAX_LEAD = 16
# KORRPolicy's held exploration noise, one row per sub-env of its last batch: per group, like the queues.
_PER_ENV_POLICY_ATTRIBUTES = ("_held_noise",)

StepResult = tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]


def env_groups(vec_env: Any, n_groups: int = 2) -> list[Any]:
    """The vector env's groups for an overlapped loop (cached on the env, so every loop reuses them)."""
    split = getattr(vec_env, "split_groups", None)
    if split is None:
        raise ValueError(
            f"overlap needs a vector env that steps groups of envs apart (BatchedVectorEnv made with "
            f"make_vector_env(..., overlap=True)); got {type(vec_env).__name__}"
        )
    cached = getattr(vec_env, "_overlap_groups", None)
    if cached is None or len(cached) != n_groups:
        cached = split(n_groups)
        vec_env._overlap_groups = cached
    return cached


def merge_results(results: Sequence[StepResult]) -> StepResult:
    """Group step results (in env order) as one vector step's."""
    obs = {k: np.concatenate([r[0][k] for r in results]) for k in results[0][0]}
    arrays = [np.concatenate([r[i] for r in results]) for i in (1, 2, 3)]
    infos = [r[4] for r in results]
    info: dict[str, Any] = {}
    for key, value in infos[0].items():
        if isinstance(value, np.ndarray):
            info[key] = np.concatenate([i[key] for i in infos])
        elif isinstance(value, dict):
            info[key] = {k: np.concatenate([i[key][k] for i in infos]) for k in value}
    return obs, arrays[0], arrays[1], arrays[2], info


def split_rows(obs: dict[str, Any], groups: Sequence[Any]) -> list[dict[str, np.ndarray]]:
    return [
        {k: np.asarray(v)[g.envs.start : g.envs.stop] for k, v in obs.items() if isinstance(v, np.ndarray)}
        for g in groups
    ]


class PolicyGroups:
    """Each env group's own per-env policy state, swapped in for that group's calls (`active(g)`): the
    base's chunk queues and observation histories (`FrozenBase.queue_state`) and the held exploration
    noise. The policy is one object; its per-env rows are the batch of whichever group it is called on."""

    def __init__(self, policy: Any, n_groups: int) -> None:
        base = getattr(policy, "frozen_base", None)
        if base is None or not hasattr(base, "queue_state"):
            raise ValueError(
                f"overlap needs a policy whose frozen base keeps per-group chunk queues (a KORRPolicy); "
                f"got {type(policy).__name__}"
            )
        self.policy, self.base = policy, base
        self.n_groups = n_groups
        self.reset()

    def reset(self) -> None:
        """Every group's state as after `policy.reset()`: empty queues, no held noise."""
        self.states: list[dict[str, Any] | None] = [None] * self.n_groups
        self.attributes: list[dict[str, Any]] = [
            {name: None for name in _PER_ENV_POLICY_ATTRIBUTES if hasattr(self.policy, name)}
            for _ in range(self.n_groups)
        ]

    @contextmanager
    def active(self, group: int) -> Iterator[None]:
        self.base.set_queue_state(self.states[group])
        for name, value in self.attributes[group].items():
            setattr(self.policy, name, value)
        try:
            yield
        finally:
            self.states[group] = self.base.queue_state()
            for name in self.attributes[group]:
                self.attributes[group][name] = getattr(self.policy, name)


class BaseThreads:
    """Background threads computing base chunks (`FrozenBase.predict_chunk`), one per env group with its
    own sampler state, so that the calling thread goes on deciding for, and stepping, the other groups
    meanwhile (torch releases the GIL in its kernels). Every job signals its end on `connection`, to be
    waited on with the env workers' pipes."""

    def __init__(self, base: Any, n_groups: int) -> None:
        self.base = base
        self.connection, self._signal = multiprocessing.Pipe(duplex=False)
        self._samplers = [base.thread_sampler() for _ in range(n_groups)]
        # A new thread starts with torch's default thread count, not the caller's (`set_num_threads`).
        threads = torch.get_num_threads()
        self._executors = [
            ThreadPoolExecutor(
                1, thread_name_prefix=f"korr-base-{g}", initializer=torch.set_num_threads, initargs=(threads,)
            )
            for g in range(n_groups)
        ]
        self._jobs: list[tuple[Tensor, Future] | None] = [None] * n_groups

    def busy(self, group: int | None = None) -> bool:
        if group is None:
            return any(job is not None for job in self._jobs)
        return self._jobs[group] is not None

    def submit(self, group: int, rows: Tensor, inputs: dict[str, Tensor]) -> None:
        sampler = self._samplers[group]

        def job() -> Tensor:
            try:
                with torch.no_grad():  # grad mode is per thread
                    return self.base.predict_chunk(inputs, sampler=sampler)
            finally:
                self._signal.send_bytes(b".")

        self._jobs[group] = (rows, self._executors[group].submit(job))

    def done(self, group: int) -> bool:
        job = self._jobs[group]
        return job is not None and job[1].done()

    def take(self, group: int) -> tuple[Tensor, Tensor]:
        """The finished job's (rows, chunk); its failure is raised here."""
        rows, future = self._jobs[group]
        self._jobs[group] = None
        while self.connection.poll():
            self.connection.recv_bytes()
        return rows, future.result()

    def close(self) -> None:
        for job in self._jobs:
            if job is not None:
                job[1].exception()  # wait for it; a failure was or would be raised by `take`
        self._jobs = [None] * len(self._jobs)
        for executor in self._executors:
            executor.shutdown(wait=True)
        self.connection.close()
        self._signal.close()


def run_groups(
    groups: Sequence[Any],
    policy_groups: PolicyGroups,
    obs: list[dict[str, np.ndarray]],
    num_steps: int,
    to_batch: Callable[[int, int, dict[str, np.ndarray]], dict[str, Tensor]],
    decide: Callable[[int, int, dict[str, Tensor]], np.ndarray],
    on_result: Callable[[int, int, StepResult], None],
    on_full_step: Callable[[int], bool],
    before_step: Callable[[int], bool] = lambda step: True,
    asks_base: Callable[[int, int], bool] = lambda group, step: True,
) -> tuple[list[dict[str, np.ndarray]], int | None]:
    """Step every group through `num_steps` steps, each on its own as far as the policy allows.

    to_batch(g, step, obs) -> the policy's batch of group g's observation (checked).
    decide(g, step, batch) -> group g's env actions at `step`; the group's policy state is active and a
        chunk the base thread computed for it is provided (`FrozenBase.provide_chunk`).
    on_result(g, step, result) -> group g's step result (its state active: reset its done rows there).
    on_full_step(step) -> called in order once every group has its result of `step`; False: no group
        decides a step after this one (an evaluation whose counted episodes have all ended).
    before_step(step) -> polled once per step, before the first group decides it; False stops the loop
        there (every group ends at that step).
    asks_base(g, step) -> False where the decision needs no new base query (inputs already computed).

    Returns every group's last observation and the step a stop ended at (None if none was asked). In-flight
    steps and the base thread are waited for on every exit, so the vector env is idle afterwards.
    """
    from lerobot_korr.envs.vector import wait_for_groups

    n = len(groups)
    base = policy_groups.base
    decided, finished = [0] * n, [0] * n
    limit, next_poll, completed, stopped_at = num_steps, 0, 0, None
    chunks: dict[int, tuple[Tensor, Tensor]] = {}  # group -> computed (rows, chunk)
    batches: dict[int, dict[str, Tensor]] = {}  # group -> batch of its next decision
    threads = BaseThreads(base, n)
    try:
        while True:
            progressed = False
            for g, group in enumerate(groups):
                if group.ready():
                    result = group.step_wait()
                    with policy_groups.active(g):
                        on_result(g, finished[g], result)
                    obs[g] = result[0]
                    finished[g] += 1
                    progressed = True
            while completed < min(min(finished), limit):
                if not on_full_step(completed):
                    limit = min(limit, completed + 1)
                completed += 1
                progressed = True
            for g in range(n):
                if threads.done(g):
                    chunks[g] = threads.take(g)
                    progressed = True
            slowest = min(finished)
            for g in sorted(range(n), key=lambda g: decided[g]):
                step = decided[g]
                if groups[g].in_flight or threads.busy(g) or step >= limit:
                    continue
                if step >= slowest + MAX_LEAD:
                    continue
                if step == next_poll:
                    next_poll += 1
                    if not before_step(step):
                        limit = stopped_at = step
                        continue
                if g not in batches:
                    batches[g] = to_batch(g, step, obs[g])
                if g not in chunks and asks_base(g, step):
                    with policy_groups.active(g):
                        request = base.chunk_request(base.normalize(batches[g]))
                    if request is not None:
                        threads.submit(g, *request)
                        progressed = True
                        continue
                with policy_groups.active(g):
                    if g in chunks:
                        base.provide_chunk(*chunks.pop(g))
                    actions = decide(g, step, batches.pop(g))
                groups[g].step_async(actions)
                decided[g] += 1
                progressed = True
            in_flight = any(group.in_flight for group in groups)
            if not in_flight and not threads.busy():
                if all(decided[g] >= limit for g in range(n)) and completed >= min(min(finished), limit):
                    return obs, stopped_at
                if not progressed:
                    raise RuntimeError(f"overlapped loop stalled at steps {decided} (finished {finished})")
            if not progressed:
                wait_for_groups(groups, [threads.connection] if threads.busy() else ())
    finally:
        for group in groups:
            group.drain()
        threads.close()
