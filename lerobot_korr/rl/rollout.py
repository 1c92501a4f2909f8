"""Stepping the vector env with the frozen base and the residual: training rollouts and deterministic
evaluation. All policy calls are batched over the envs (one base inference per step for all of them).
With `overlap=True` the env groups step apart and the policy of one group runs while the physics of
another does (`lerobot_korr/rl/overlap.py`; the vector env from `make_vector_env(..., overlap=True)`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from torch import Tensor

from lerobot_korr.rl.buffer import RolloutBuffer
from lerobot_korr.rl.normalize import RewardNormalizer


class NonFiniteError(RuntimeError):
    """A NaN/inf observation or loss: training stops (after saving a checkpoint) instead of continuing."""


class RolloutInterrupted(Exception):
    """A stop was requested (Ctrl-C) in the middle of a rollout."""


def observation_to_batch(obs: Mapping[str, Any], device: torch.device | str) -> dict[str, Tensor]:
    """Raw vector-env observation (numpy, env keys) -> LeRobot batch (`observation.state`, ...) on `device`.
    The envs run on CPU workers; to a GPU the whole batch moves in one transfer."""
    arrays = {k: np.ascontiguousarray(v) for k, v in obs.items() if isinstance(v, np.ndarray)}
    batch = preprocess_observation(arrays)
    if torch.device(device).type == "cpu":
        return batch
    return batched_to_device(batch, device)


def batched_to_device(batch: Mapping[str, Tensor], device: torch.device | str) -> dict[str, Tensor]:
    """Move float32 tensors with one copy: packed into one buffer, moved, and split into views again
    (one copy per step instead of one per key, each with its own launch and synchronization)."""
    if not batch or any(v.dtype != torch.float32 for v in batch.values()):
        return {k: v.to(device) for k, v in batch.items()}
    packed = torch.cat([v.reshape(-1) for v in batch.values()]).to(device, non_blocking=True)
    parts = packed.split([v.numel() for v in batch.values()])
    return {k: part.view(v.shape) for (k, v), part in zip(batch.items(), parts, strict=True)}


def _select_rows(obs: Mapping[str, Any], rows: np.ndarray) -> dict[str, np.ndarray]:
    return {k: np.asarray(v)[rows] for k, v in obs.items() if isinstance(v, np.ndarray)}


def check_finite_observation(batch: Mapping[str, Tensor], where: str, first_env: int = 0) -> None:
    """Raise on NaN/inf; `first_env` is the env index of the batch's first row (a group of envs)."""
    for key, value in batch.items():
        if not torch.isfinite(value).all():
            bad = (~torch.isfinite(value)).reshape(value.shape[0], -1).any(dim=1).nonzero().flatten()
            envs = (bad + first_env).tolist()
            raise NonFiniteError(f"non-finite values in observation '{key}' of envs {envs} ({where})")


@dataclass
class EpisodeStats:
    """Episodes that finished during a rollout (or an evaluation)."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)

    @classmethod
    def merged(cls, parts: list[EpisodeStats]) -> EpisodeStats:
        """The episodes of several collections (e.g. every rank's), in order."""
        return cls(
            returns=[r for p in parts for r in p.returns],
            lengths=[n for p in parts for n in p.lengths],
            successes=[s for p in parts for s in p.successes],
        )

    @property
    def count(self) -> int:
        return len(self.returns)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else float("nan")

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns)) if self.returns else float("nan")

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths)) if self.lengths else float("nan")


class EpisodeCounters:
    """Each env's running return, length and success in its current episode, for a collector that steps
    a vector env across calls (PPO's rollouts, TD3's transitions)."""

    def __init__(self, num_envs: int) -> None:
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.lengths = np.zeros(num_envs, dtype=np.int64)
        self.successes = np.zeros(num_envs, dtype=bool)

    def reset(self) -> None:
        self.returns[:] = 0
        self.lengths[:] = 0
        self.successes[:] = False

    def step(self, reward: np.ndarray, success: np.ndarray, done: np.ndarray, stats: EpisodeStats) -> None:
        """Count one vector step; the episodes that ended there (`done`) go to `stats` and start over."""
        self.returns += reward
        self.lengths += 1
        self.successes |= success
        for env in np.flatnonzero(done):
            stats.returns.append(float(self.returns[env]))
            stats.lengths.append(int(self.lengths[env]))
            stats.successes.append(bool(self.successes[env]))
        self.returns[done] = 0
        self.lengths[done] = 0
        self.successes[done] = False


@torch.no_grad()
def policy_inputs(policy: Any, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """The state x and the base action of a raw observation batch (this advances the base's chunk queues)."""
    if hasattr(policy, "normalized_inputs"):
        # One pass of the base pre-processor for both.
        return policy.normalized_inputs(batch)
    return policy.state_vector(batch), policy.base_action(batch)


@torch.no_grad()
def policy_step(
    policy: Any,
    batch: dict[str, Tensor],
    deterministic: bool,
    inputs: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor, Any, Tensor, np.ndarray]:
    """One batched decision: state x, base action, residual sample/value, executed action, raw env action.
    `inputs` are this observation's (x, a_base) when already computed (`policy_inputs`)."""
    x, a_base = policy_inputs(policy, batch) if inputs is None else inputs
    noise = None if deterministic else _exploration_noise(policy, a_base)
    out = policy.get_action_and_value(x, a_base, deterministic=deterministic, noise=noise)
    a_exe = policy.executed_action(a_base, out.residual)
    env_action = policy.unnormalize_action(a_exe).detach().cpu().numpy().astype(np.float32)
    return x, a_base, out, a_exe, env_action


def _exploration_noise(policy: Any, a_base: Tensor) -> Tensor | None:
    # Policies without held noise draw their own.
    return policy.exploration_noise(a_base) if hasattr(policy, "exploration_noise") else None


class RolloutCollector:
    """Keeps the training vector env's current observation and the per-env episode counters across calls."""

    def __init__(
        self,
        vec_env: Any,
        policy: Any,
        num_envs: int,
        device: torch.device | str,
        gamma: float,
        gae_lambda: float,
        reward_normalizer: RewardNormalizer,
        truncation_as_done: bool = False,
        overlap: bool = False,
    ) -> None:
        """`truncation_as_done`: an episode cut at its cap ends there (no bootstrap), as ResiP's rollouts;
        otherwise its last step adds gamma * V of the episode's last observation. `overlap`: two env
        groups step apart, one's physics running while the policy decides for the other (the vector env
        must come from `make_vector_env(..., overlap=True)`); every buffer row is the sequential loop's."""
        self.vec_env, self.policy, self.num_envs = vec_env, policy, num_envs
        self.overlap = overlap
        self._groups: list[Any] | None = None
        self._policy_groups: Any = None
        if overlap:
            from lerobot_korr.rl.overlap import PolicyGroups, env_groups

            self._groups = env_groups(vec_env)
            self._policy_groups = PolicyGroups(policy, len(self._groups))
        self.device, self.gamma, self.gae_lambda = device, gamma, gae_lambda
        self.reward_normalizer = reward_normalizer
        self.truncation_as_done = truncation_as_done
        self.obs: Mapping[str, Any] | None = None
        # (x, a_base) of `obs`, computed at the end of the last rollout for its closing value: the next
        # step's decision uses them instead of advancing the base's queues a second time on one observation.
        self._pending: tuple[Tensor, Tensor] | None = None
        self.needs_reset = True
        self._episodes = EpisodeCounters(num_envs)

    def reset(self, seed: int | None) -> Mapping[str, Any]:
        self.obs, _ = self.vec_env.reset(seed=seed)
        self.policy.reset()
        if self._policy_groups is not None:
            self._policy_groups.reset()
        self._pending = None
        self.reward_normalizer.reset_returns()
        self._episodes.reset()
        self.needs_reset = False
        return self.obs

    def collect(
        self,
        buffer: RolloutBuffer,
        should_stop: Callable[[], bool] = lambda: False,
        on_step: Callable[[int], None] | None = None,
    ) -> EpisodeStats:
        """Fill `buffer` with `buffer.num_steps` steps of every env and close it (x_next, GAE)."""
        if self.obs is None or self.needs_reset:
            raise RuntimeError("call reset() before collect()")
        if self.overlap:
            return self._collect_overlapped(buffer, should_stop, on_step)
        policy = self.policy
        stats = EpisodeStats()
        buffer.reset()
        for t in range(buffer.num_steps):
            if should_stop():
                raise RolloutInterrupted(f"stop requested at rollout step {t}")
            batch = observation_to_batch(self.obs, self.device)
            check_finite_observation(batch, f"rollout step {t}")
            inputs, self._pending = self._pending, None
            x, a_base, out, a_exe, env_action = policy_step(policy, batch, deterministic=False, inputs=inputs)
            # The env workers ignore SIGINT, so a Ctrl-C never fails this step: it is seen by should_stop.
            next_obs, reward, terminated, truncated, info = self.vec_env.step(env_action)
            step = (out.residual, out.log_prob, out.value)
            done = self._record(buffer, stats, t, x, a_base, a_exe, step, reward, terminated, truncated, info)
            if done.any():
                policy.reset(env_ids=np.nonzero(done)[0].tolist())
            self.obs = next_obs
            if on_step is not None:
                on_step(self.num_envs)

        batch = observation_to_batch(self.obs, self.device)
        check_finite_observation(batch, "end of rollout")
        with torch.no_grad():
            x_last, a_base_last = policy_inputs(policy, batch)
            next_value = policy.get_value(x_last, a_base_last)
        self._pending = (x_last, a_base_last)
        buffer.finish(x_last, next_value, self.gamma, self.gae_lambda)
        return stats

    def _record(
        self,
        buffer: RolloutBuffer,
        stats: EpisodeStats,
        t: int,
        x: Tensor,
        a_base: Tensor,
        a_exe: Tensor,
        sample: tuple[Tensor, Tensor, Tensor],
        reward: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        info: Mapping[str, Any],
    ) -> np.ndarray:
        """Step t's buffer row, reward normalization, truncation bootstrap and finished episodes (both
        loops); returns which envs' episodes ended."""
        policy = self.policy
        residual, log_prob, value = sample
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        done = terminated | truncated
        raw_reward = np.asarray(reward, dtype=np.float64)
        success = np.asarray(info.get("is_success", np.zeros(self.num_envs, dtype=bool)), dtype=bool)

        done_t = torch.from_numpy(done)
        reward_t = self.reward_normalizer(torch.from_numpy(raw_reward).float(), done_t).to(self.device)
        # Unless truncation counts as done, the cap is not failure: bootstrap with the value of the
        # episode's last observation (kept in `final_obs`, since the env has already reset that row).
        # An env whose physics diverged terminates (a failure), so it never bootstraps.
        bootstrap_rows = np.nonzero(truncated & ~terminated)[0]
        if bootstrap_rows.size and not self.truncation_as_done:
            final_obs = info["final_obs"]
            final_batch = observation_to_batch(_select_rows(final_obs, bootstrap_rows), self.device)
            check_finite_observation(final_batch, f"final observation at rollout step {t}")
            with torch.no_grad():
                final_value = policy.get_value(policy.state_vector(final_batch))
            reward_t[torch.from_numpy(bootstrap_rows).to(self.device)] += self.gamma * final_value

        buffer.add(x, a_base, residual, a_exe, log_prob, value, reward_t, done_t)

        self._episodes.step(raw_reward, success, done, stats)
        return done

    def _collect_overlapped(
        self,
        buffer: RolloutBuffer,
        should_stop: Callable[[], bool],
        on_step: Callable[[int], None] | None,
    ) -> EpisodeStats:
        """`collect` with the env groups stepping apart (`overlap.run_groups`); the same rows as `collect`."""
        from lerobot_korr.rl.overlap import merge_results, run_groups, split_rows

        policy, groups, policy_groups = self.policy, self._groups, self._policy_groups
        stats = EpisodeStats()
        buffer.reset()
        pending, self._pending = self._pending, None
        pending_parts = (
            [(pending[0][g.envs.start : g.envs.stop], pending[1][g.envs.start : g.envs.stop]) for g in groups]
            if pending is not None
            else [None] * len(groups)
        )
        decisions: dict[int, list[Any]] = {}
        results: dict[int, list[Any]] = {}

        def to_batch(g: int, t: int, obs: dict[str, np.ndarray]) -> dict[str, Tensor]:
            batch = observation_to_batch(obs, self.device)
            check_finite_observation(batch, f"rollout step {t}", first_env=groups[g].envs.start)
            return batch

        def decide(g: int, t: int, batch: dict[str, Tensor]) -> np.ndarray:
            inputs = pending_parts[g] if t == 0 else None
            x, a_base, out, a_exe, env_action = policy_step(policy, batch, deterministic=False, inputs=inputs)
            decisions.setdefault(t, [None] * len(groups))[g] = (
                x,
                a_base,
                a_exe,
                out.residual,
                out.log_prob,
                out.value,
            )
            return env_action

        def on_result(g: int, t: int, result: Any) -> None:
            results.setdefault(t, [None] * len(groups))[g] = result
            done = np.asarray(result[2], dtype=bool) | np.asarray(result[3], dtype=bool)
            if done.any():
                policy.reset(env_ids=np.nonzero(done)[0].tolist())

        def on_full_step(t: int) -> bool:
            parts = decisions.pop(t)
            x, a_base, a_exe, residual, log_prob, value = (torch.cat(p) for p in zip(*parts, strict=True))
            _, reward, terminated, truncated, info = merge_results(results.pop(t))
            self._record(
                buffer,
                stats,
                t,
                x,
                a_base,
                a_exe,
                (residual, log_prob, value),
                reward,
                terminated,
                truncated,
                info,
            )
            if on_step is not None:
                on_step(self.num_envs)
            return True

        obs_parts, stopped_at = run_groups(
            groups,
            policy_groups,
            split_rows(self.obs, groups),
            buffer.num_steps,
            to_batch,
            decide,
            on_result,
            on_full_step,
            before_step=lambda t: not should_stop(),
            asks_base=lambda g, t: not (t == 0 and pending_parts[g] is not None),
        )
        self.obs = {k: np.concatenate([o[k] for o in obs_parts]) for k in obs_parts[0]}
        if stopped_at is not None:
            raise RolloutInterrupted(f"stop requested at rollout step {stopped_at}")

        closing = []
        for g, obs in enumerate(obs_parts):
            batch = observation_to_batch(obs, self.device)
            check_finite_observation(batch, "end of rollout", first_env=groups[g].envs.start)
            with policy_groups.active(g), torch.no_grad():
                closing.append(policy_inputs(policy, batch))
        x_last = torch.cat([c[0] for c in closing])
        a_base_last = torch.cat([c[1] for c in closing])
        with torch.no_grad():
            next_value = policy.get_value(x_last, a_base_last)
        self._pending = (x_last, a_base_last)
        buffer.finish(x_last, next_value, self.gamma, self.gae_lambda)
        return stats


@torch.no_grad()
def evaluate(
    policy: Any,
    vec_env: Any,
    num_envs: int,
    n_episodes: int,
    seed: int,
    device: torch.device | str,
    max_steps: int,
    on_episode: Callable[[bool], None] | None = None,
    on_step: Callable[[np.ndarray, Tensor, Tensor], None] | None = None,
    deterministic: bool = True,
    overlap: bool = False,
) -> EpisodeStats:
    """Success rate of the deterministic residual (its mean) over episodes on seeds seed..seed+n-1;
    `deterministic=False` samples the residual as training rollouts do.

    Envs are run in rounds of `num_envs`; each counts its first episode only. An episode still running
    after `max_steps` counts as a failure. The returned episodes are in seed order, so episode i is seed
    `seed + i`; `on_episode(success)` is called as each one ends (for a progress bar), and
    `on_step(episodes, x, a_exe)` at every step with the normalized state and executed action of all envs
    and each env's episode index (-1 once its counted episode has ended), to record trajectories.
    `overlap`: two env groups step apart (`lerobot_korr/rl/overlap.py`; the vector env from
    `make_vector_env(..., overlap=True)`), with the same per-env episodes and callbacks.
    """
    stats = EpisodeStats()
    groups = policy_groups = None
    if overlap:
        from lerobot_korr.rl.overlap import PolicyGroups, env_groups

        groups = env_groups(vec_env)
        policy_groups = PolicyGroups(policy, len(groups))
    for round_index in range(math.ceil(n_episodes / num_envs)):
        wanted = min(num_envs, n_episodes - round_index * num_envs)
        obs, _ = vec_env.reset(seed=seed + round_index * num_envs)
        policy.reset()
        active = np.zeros(num_envs, dtype=bool)
        active[:wanted] = True
        ep_return = np.zeros(num_envs)
        ep_success = np.zeros(num_envs, dtype=bool)
        ep_length = np.full(num_envs, max_steps)
        if overlap:
            _evaluate_round_overlapped(
                policy,
                groups,
                policy_groups,
                obs,
                device,
                max_steps,
                deterministic,
                round_index * num_envs,
                (active, ep_return, ep_success, ep_length),
                on_episode,
                on_step,
            )
        for step in range(0 if overlap else max_steps):
            batch = observation_to_batch(obs, device)
            check_finite_observation(batch, f"evaluation step {step}")
            x, _, _, a_exe, env_action = policy_step(policy, batch, deterministic=deterministic)
            if on_step is not None:
                episodes = np.where(active, round_index * num_envs + np.arange(num_envs), -1)
                on_step(episodes, x, a_exe)
            obs, reward, terminated, truncated, info = vec_env.step(env_action)
            done = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
            ep_return[active] += np.asarray(reward, dtype=np.float64)[active]
            success = np.asarray(info.get("is_success", np.zeros(num_envs, dtype=bool)), dtype=bool)
            ep_success[active] |= success[active]
            for env in np.nonzero(done & active)[0]:
                ep_length[env] = step + 1
                if on_episode is not None:
                    on_episode(bool(ep_success[env]))
            active &= ~done
            if done.any():
                policy.reset(env_ids=np.nonzero(done)[0].tolist())
            if not active.any():
                break
        if on_episode is not None:
            for env in np.nonzero(active)[0]:
                on_episode(bool(ep_success[env]))
        stats.returns.extend(float(r) for r in ep_return[:wanted])
        stats.lengths.extend(int(n) for n in ep_length[:wanted])
        stats.successes.extend(bool(s) for s in ep_success[:wanted])
    return stats


def _evaluate_round_overlapped(
    policy: Any,
    groups: list[Any],
    policy_groups: Any,
    obs: Mapping[str, Any],
    device: torch.device | str,
    max_steps: int,
    deterministic: bool,
    first_episode: int,
    tallies: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    on_episode: Callable[[bool], None] | None,
    on_step: Callable[[np.ndarray, Tensor, Tensor], None] | None,
) -> None:
    """One round of `evaluate` with the env groups stepping apart: `tallies` (active, return, success,
    length per env) are updated as the sequential round updates them, step by step in env order."""
    from lerobot_korr.rl.overlap import merge_results, run_groups, split_rows

    active, ep_return, ep_success, ep_length = tallies
    num_envs = active.shape[0]
    policy_groups.reset()
    decisions: dict[int, list[Any]] = {}
    results: dict[int, list[Any]] = {}

    def to_batch(g: int, step: int, group_obs: dict[str, np.ndarray]) -> dict[str, Tensor]:
        batch = observation_to_batch(group_obs, device)
        check_finite_observation(batch, f"evaluation step {step}", first_env=groups[g].envs.start)
        return batch

    def decide(g: int, step: int, batch: dict[str, Tensor]) -> np.ndarray:
        x, _, _, a_exe, env_action = policy_step(policy, batch, deterministic=deterministic)
        parts = decisions.setdefault(step, [None] * len(groups))
        parts[g] = (x, a_exe)
        if on_step is not None and all(p is not None for p in parts):
            # Every group has decided this step, so the previous step's episodes are all accounted for.
            episodes = np.where(active, first_episode + np.arange(num_envs), -1)
            on_step(episodes, torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]))
        return env_action

    def on_result(g: int, step: int, result: Any) -> None:
        results.setdefault(step, [None] * len(groups))[g] = result
        done = np.asarray(result[2], dtype=bool) | np.asarray(result[3], dtype=bool)
        if done.any():
            policy.reset(env_ids=np.nonzero(done)[0].tolist())

    def on_full_step(step: int) -> bool:
        decisions.pop(step, None)
        _, reward, terminated, truncated, info = merge_results(results.pop(step))
        done = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        ep_return[active] += np.asarray(reward, dtype=np.float64)[active]
        success = np.asarray(info.get("is_success", np.zeros(num_envs, dtype=bool)), dtype=bool)
        ep_success[active] |= success[active]
        for env in np.nonzero(done & active)[0]:
            ep_length[env] = step + 1
            if on_episode is not None:
                on_episode(bool(ep_success[env]))
        np.logical_and(active, ~done, out=active)  # in place: the caller's tally
        return bool(active.any())

    run_groups(
        groups, policy_groups, split_rows(obs, groups), max_steps, to_batch, decide, on_result, on_full_step
    )
