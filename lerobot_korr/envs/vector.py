"""A vector env that runs several envs in each worker process.

gymnasium's AsyncVectorEnv puts one env in each process and pays a pipe round trip (~1 ms here) per
env per step; with a 2-4 ms physics step that overhead is large. Here each worker steps a slice of
the envs in turn and answers with one message, so a step costs one round trip per worker. The calling
process steps a slice of its own while the workers step theirs: it would otherwise sit idle waiting
for them, and on a 2-core machine that idle core is half the machine.

Semantics follow gymnasium's SAME_STEP autoreset (what LeRobot uses): where an episode ends, the
returned observation already belongs to the next episode, `info["final_obs"]` holds the finished
episode's last observation and `info["final_info"]["is_success"]` its success (rows valid where
`info["_final_obs"]` is set).

Groups (`split_groups`): without `step_in_caller`, the worker processes can be split into groups that
step apart from each other (`EnvGroup.step_async` / `step_wait`), so that a rollout decides the actions of
one group while another group's physics runs (`lerobot_korr/rl/rollout.py`, `overlap=True`).
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

EnvFactory = Callable[[], gym.Env]


def _stack(obs_list: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}


def _merge_steps(results: Sequence[tuple]) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
    """The slices' step results, in slice order, as one vector step's (obs, rewards, terminated,
    truncated, info) with gymnasium's same-step autoreset keys."""
    obs = {k: np.concatenate([r[0][k] for r in results]) for k in results[0][0]}
    rewards = np.concatenate([r[1] for r in results])
    terminated = np.concatenate([r[2] for r in results])
    truncated = np.concatenate([r[3] for r in results])
    success = np.concatenate([r[4] for r in results])
    final_obs = {k: np.concatenate([r[5][k] for r in results]) for k in results[0][5]}
    done = terminated | truncated
    info = {
        "is_success": success,
        "final_obs": final_obs,
        "_final_obs": done,
        "final_info": {"is_success": success & done},
        "_final_info": done,
    }
    return obs, rewards, terminated, truncated, info


def _check_actions(actions: np.ndarray, num_envs: int) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float32)
    if actions.ndim != 2 or actions.shape[0] != num_envs:
        raise ValueError(f"expected actions of shape ({num_envs}, action_dim), got {actions.shape}")
    bad = np.flatnonzero(~np.isfinite(actions).all(axis=1))
    if bad.size:
        # Checked before any env moves, so a bad batch leaves every episode where it was.
        raise ValueError(f"action contains NaN or infinite values for envs {bad.tolist()}")
    return actions


class _EnvSlice:
    """The envs one worker owns, stepped in turn with autoreset."""

    def __init__(self, factories: Sequence[EnvFactory]):
        self.envs = [f() for f in factories]

    def reset(self, seeds: Sequence[int | None], options: dict | None):
        results = [env.reset(seed=s, options=options) for env, s in zip(self.envs, seeds, strict=True)]
        obs = _stack([r[0] for r in results])
        success = np.array([bool(r[1].get("is_success", False)) for r in results])
        return obs, success

    def step(self, actions: np.ndarray):
        obs_list, final_obs_list = [], []
        rewards = np.zeros(len(self.envs))
        terminated = np.zeros(len(self.envs), dtype=bool)
        truncated = np.zeros(len(self.envs), dtype=bool)
        success = np.zeros(len(self.envs), dtype=bool)
        for i, (env, action) in enumerate(zip(self.envs, actions, strict=True)):
            obs, rewards[i], terminated[i], truncated[i], info = env.step(action)
            success[i] = bool(info.get("is_success", False))
            final_obs_list.append(obs)
            if terminated[i] or truncated[i]:
                obs, _ = env.reset()
            obs_list.append(obs)
        return _stack(obs_list), rewards, terminated, truncated, success, _stack(final_obs_list)

    def call(self, name: str, args: tuple, kwargs: dict) -> list[Any]:
        out = []
        for env in self.envs:
            attr = env.get_wrapper_attr(name)
            out.append(attr(*args, **kwargs) if callable(attr) else attr)
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _dispatch(envs: _EnvSlice, cmd: str, payload: Any) -> Any:
    if cmd == "reset":
        return envs.reset(*payload)
    if cmd == "step":
        return envs.step(payload)
    if cmd == "call":
        return envs.call(*payload)
    raise ValueError(f"unknown command {cmd!r}")


def _worker(conn, factories: Sequence[EnvFactory]) -> None:
    # Ctrl-C, and the SIGTERM of `kill -- -<pgid>` or of a session's end, go to a whole process group.
    # The worker leaves its parent's group so that the parent decides how to stop: a trainer finishes
    # with a checkpoint, then closes its envs. A parent that dies closes the pipe, and the worker leaves.
    os.setpgrp()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        envs = _EnvSlice(factories)
    except Exception:  # noqa: BLE001 - report any construction failure to the parent
        conn.send(("error", traceback.format_exc()))
        conn.close()
        return
    try:
        conn.send(("ok", None))
        while True:
            cmd, payload = conn.recv()
            if cmd == "close":
                conn.send(("ok", None))
                break
            try:
                reply = ("ok", _dispatch(envs, cmd, payload))
            except Exception:  # noqa: BLE001 - the parent re-raises with the worker's traceback
                reply = ("error", traceback.format_exc())
            conn.send(reply)
    except (EOFError, ConnectionError):
        pass  # the parent is gone
    finally:
        envs.close()
        conn.close()


class BatchedVectorEnv(VectorEnv):
    """`num_envs` envs spread over `num_workers` processes that step them in parallel.

    With `step_in_caller` (the default) the calling process is one of those `num_workers` and
    `num_workers - 1` subprocesses are started; without it, `num_workers` subprocesses step every env
    and the caller only waits. 0 or 1 worker with `step_in_caller` steps everything in this process.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        env_fns: Sequence[EnvFactory],
        num_workers: int = 2,
        context: str = "forkserver",
        step_in_caller: bool = True,
    ):
        if len(env_fns) < 1:
            raise ValueError("BatchedVectorEnv needs at least one env factory")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.num_envs = len(env_fns)
        self.num_workers = min(num_workers, self.num_envs)
        self.step_in_caller = step_in_caller or self.num_workers == 0
        probe = env_fns[0]()
        self.single_observation_space = probe.observation_space
        self.single_action_space = probe.action_space
        self.metadata = {**probe.metadata, "autoreset_mode": AutoresetMode.SAME_STEP}
        self.render_mode = probe.render_mode
        probe.close()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.closed = False
        self._groups: list[EnvGroup] = []

        n_slices = max(self.num_workers, 1)
        bounds = np.linspace(0, self.num_envs, n_slices + 1).round().astype(int)
        self._slices = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        # The caller's slice comes first, so env i is the same env whichever process steps it.
        remote_slices = self._slices[1:] if self.step_in_caller else self._slices
        ctx = mp.get_context(context)
        self._conns, self._procs = [], []
        for sl in remote_slices:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, list(env_fns[sl])), daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
        try:
            self._local = _EnvSlice(env_fns[self._slices[0]]) if self.step_in_caller else None
        except BaseException:
            self.close(terminate=True)
            raise
        for conn in self._conns:
            self._unwrap(conn.recv())

    def _unwrap(self, reply: tuple[str, Any]) -> Any:
        """A worker's result, or its failure raised here with the worker's traceback."""
        status, result = reply
        if status == "error":
            self.close(terminate=True)
            raise RuntimeError(f"A furniture env worker failed:\n{result}")
        return result

    def _broadcast(self, cmd: str, payloads: Sequence[Any]) -> list[Any]:
        """Run `cmd` on every slice (payload i for slice i); the caller steps its own slice meanwhile."""
        remote = payloads[1:] if self._local is not None else payloads
        for conn, payload in zip(self._conns, remote, strict=True):
            conn.send((cmd, payload))
        results, local_error = [], None
        if self._local is not None:
            try:
                results.append(_dispatch(self._local, cmd, payloads[0]))
            except BaseException as error:  # noqa: BLE001 - re-raised once the workers have answered
                local_error = error
        # Every worker answers before anything is raised (Ctrl-C included), so the pipes stay in step.
        replies = [conn.recv() for conn in self._conns]
        if local_error is not None:
            raise local_error
        return results + [self._unwrap(reply) for reply in replies]

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict | None = None):
        self._check_no_group_in_flight("reset")
        if seed is None or isinstance(seed, int | np.integer):
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"got {len(seeds)} seeds for {self.num_envs} envs")
        results = self._broadcast("reset", [(seeds[sl], options) for sl in self._slices])
        obs = {k: np.concatenate([r[0][k] for r in results]) for k in results[0][0]}
        return obs, {"is_success": np.concatenate([r[1] for r in results])}

    def step(self, actions: np.ndarray):
        self._check_no_group_in_flight("step")
        actions = _check_actions(actions, self.num_envs)
        return _merge_steps(self._broadcast("step", [actions[sl] for sl in self._slices]))

    def split_groups(self, n_groups: int = 2) -> list[EnvGroup]:
        """The envs in `n_groups` groups of whole worker processes (contiguous env ranges, in order) that
        step independently of each other; needs every env in a subprocess (`step_in_caller=False`), and a
        worker at least in each group. While a group is in flight, `step`, `reset` and `call` are refused."""
        if self._local is not None:
            raise ValueError(
                "split_groups needs every env in a worker process (step_in_caller=False, e.g. "
                "make_vector_env(..., overlap=True)): the calling process decides while the groups step"
            )
        if not 1 <= n_groups <= len(self._conns):
            raise ValueError(
                f"split_groups({n_groups}) needs 1 to {len(self._conns)} groups (a worker process at least "
                f"in each; this env has {len(self._conns)})"
            )
        bounds = np.linspace(0, len(self._conns), n_groups + 1).round().astype(int)
        groups = [
            EnvGroup(self, self._slices[a:b], self._conns[a:b])
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]
        self._groups.extend(groups)
        return groups

    def _check_no_group_in_flight(self, what: str) -> None:
        stepping = sum(g.in_flight for g in self._groups)
        if stepping:
            raise RuntimeError(f"{what} while {stepping} env group(s) are stepping: step_wait first")

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        self._check_no_group_in_flight(f"call({name!r})")
        results = self._broadcast("call", [(name, args, kwargs)] * len(self._slices))
        return tuple(x for r in results for x in r)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        return self.call(name)

    def render(self):
        return self.call("render")

    def close(self, terminate: bool = False, **kwargs: Any) -> None:
        if getattr(self, "closed", True):
            return
        self.closed = True
        # A group still stepping answers first; its reply is read so that the close command's comes next.
        for group in getattr(self, "_groups", ()):
            group.drain()
        if getattr(self, "_local", None) is not None:
            self._local.close()
        for conn, proc in zip(self._conns, self._procs, strict=True):
            if not terminate and proc.is_alive():
                try:
                    conn.send(("close", None))
                    conn.recv()
                except (BrokenPipeError, EOFError):
                    pass
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
            conn.close()


class EnvGroup:
    """Some of a `BatchedVectorEnv`'s worker processes, stepped apart from the others (`split_groups`).

    `envs` is its range of env indices; `step_async(actions)` sends the actions of those envs (rows in
    `envs` order) and returns at once; `step_wait()` returns that step's (obs, rewards, terminated,
    truncated, info) for them, as `BatchedVectorEnv.step` would; `ready()` says whether it would return
    without waiting; `connections` are the pipes to wait on (`wait_for_groups`).
    """

    def __init__(self, vec: BatchedVectorEnv, slices: Sequence[slice], conns: Sequence[Any]) -> None:
        self.vec = vec
        self.envs = range(slices[0].start, slices[-1].stop)
        self._offsets = [(sl.start - self.envs.start, sl.stop - self.envs.start) for sl in slices]
        self.connections = list(conns)
        self.in_flight = False

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    def _name(self) -> str:
        return f"envs {self.envs.start}-{self.envs.stop - 1}"

    def step_async(self, actions: np.ndarray) -> None:
        if self.in_flight:
            raise RuntimeError(f"{self._name()} are already stepping: step_wait first")
        if self.vec.closed:
            raise RuntimeError("the vector env is closed")
        actions = _check_actions(actions, self.num_envs)
        for conn, (a, b) in zip(self.connections, self._offsets, strict=True):
            conn.send(("step", actions[a:b]))
        self.in_flight = True

    def ready(self) -> bool:
        return self.in_flight and all(conn.poll() for conn in self.connections)

    def step_wait(self) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
        if not self.in_flight:
            raise RuntimeError(f"{self._name()} are not stepping: step_async first")
        # Every worker of the group answers before a failure is raised, so the pipes stay in step.
        replies = [conn.recv() for conn in self.connections]
        self.in_flight = False
        return _merge_steps([self.vec._unwrap(reply) for reply in replies])

    def drain(self) -> None:
        """Read and drop the replies of a step in flight (closing, or leaving after an error elsewhere)."""
        if not self.in_flight:
            return
        self.in_flight = False
        for conn in self.connections:
            try:
                conn.recv()
            except (EOFError, OSError):
                pass


def wait_for_groups(
    groups: Sequence[EnvGroup], others: Sequence[Any] = (), timeout: float | None = None
) -> None:
    """Block until a reply of an in-flight group arrives or one of the `others` connections (a thread's
    completion pipe, say) is readable, or `timeout` seconds pass; at once if a group is `ready()`. A group
    of several workers may still be short of replies: the caller checks `ready()` again."""
    if any(g.ready() for g in groups):
        return
    pending = [conn for g in groups if g.in_flight for conn in g.connections if not conn.poll()]
    if pending or others:
        multiprocessing.connection.wait([*pending, *others], timeout=timeout)


class FurnitureEnvFactory:
    """A picklable env constructor (worker processes are started fresh, so lambdas would not travel)."""

    def __init__(self, kwargs: dict[str, Any]):
        self.kwargs = kwargs

    def __call__(self) -> gym.Env:
        from lerobot_korr.envs.furniture_env import FurnitureEnv

        return FurnitureEnv(**self.kwargs)


def make_vector_env(
    env_cfg, num_envs: int, num_workers: int | None = None, overlap: bool = False
) -> BatchedVectorEnv:
    """`num_envs` furniture envs from a `FurnitureEnvConfig` over `num_workers` processes (the caller
    included); `num_workers` defaults to all cores. With `overlap` all `num_workers` are subprocesses and
    the caller only decides, so that the env splits into groups (`split_groups`) whose physics runs while
    the caller computes another group's actions; that needs 2 workers and 2 envs at least."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    workers = (os.cpu_count() or 1) if num_workers is None else num_workers
    if overlap and min(workers, num_envs) < 2:
        raise ValueError(
            f"overlap needs 2 env worker processes and 2 envs at least (a group each), got "
            f"num_workers={workers} and num_envs={num_envs}"
        )
    return BatchedVectorEnv(
        [FurnitureEnvFactory(env_cfg.gym_kwargs) for _ in range(num_envs)],
        num_workers=workers,
        step_in_caller=not overlap,
    )
