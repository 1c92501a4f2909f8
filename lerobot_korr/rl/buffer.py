"""The on-policy rollout buffer: one iteration's (T, N) transitions, in the base policy's normalized space."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_korr.rl.ppo import compute_gae


@dataclass
class Minibatch:
    """Flat rows of the buffer for one PPO/dynamics update step."""

    x: Tensor
    a_base: Tensor
    residual: Tensor
    a_exe: Tensor
    x_next: Tensor
    dynamics_mask: Tensor
    log_prob: Tensor
    value: Tensor
    advantages: Tensor
    returns: Tensor
    # Rows of this minibatch over all ranks (this rank holds `size` of them).
    global_size: int

    @property
    def size(self) -> int:
        return int(self.log_prob.shape[0])


class RolloutBuffer:
    """Stores x_t, a_base_t, the pre-scale residual sample, a_exe_t, log pi(residual), V(x_t), r_t, done_t.

    `x_next` and `dynamics_mask` (for the Koopman loss on (x_t, a_exe_t, x_{t+1})) are derived in `finish`
    from the next row, so they are only valid within an episode: where `done_t`, the next row is the first
    observation of a new episode and the transition is masked out.

    In a run over several processes each rank's buffer holds the columns `env_offset ...
    env_offset + num_envs - 1` of the `total_envs` envs; the tensors live on `device` (the policy's), so
    neither the rollout nor the update copies them back and forth.
    """

    def __init__(
        self,
        num_steps: int,
        num_envs: int,
        state_dim: int,
        action_dim: int,
        device: torch.device | str = "cpu",
        env_offset: int = 0,
        total_envs: int | None = None,
    ) -> None:
        self.num_steps, self.num_envs = num_steps, num_envs
        self.state_dim, self.action_dim = state_dim, action_dim
        self.env_offset, self.total_envs = env_offset, num_envs if total_envs is None else total_envs
        if not 0 <= env_offset <= self.total_envs - num_envs:
            last = env_offset + num_envs - 1
            raise ValueError(f"envs {env_offset}..{last} are not among the {self.total_envs} envs")
        self.device = torch.device(device)
        shape = (num_steps, num_envs)

        def zeros(*size: int) -> Tensor:
            return torch.zeros(*size, device=self.device)

        self.x = zeros(*shape, state_dim)
        self.a_base = zeros(*shape, action_dim)
        self.residual = zeros(*shape, action_dim)
        self.a_exe = zeros(*shape, action_dim)
        self.log_prob = zeros(*shape)
        self.value = zeros(*shape)
        self.reward = zeros(*shape)
        self.done = zeros(*shape)
        self.x_next = zeros(*shape, state_dim)
        self.dynamics_mask = zeros(*shape)
        self.advantages = zeros(*shape)
        self.returns = zeros(*shape)
        self.step = 0

    def add(
        self,
        x: Tensor,
        a_base: Tensor,
        residual: Tensor,
        a_exe: Tensor,
        log_prob: Tensor,
        value: Tensor,
        reward: Tensor,
        done: Tensor,
    ) -> None:
        if self.step >= self.num_steps:
            raise IndexError(f"buffer is full ({self.num_steps} steps)")
        t = self.step
        self.x[t] = x.detach()
        self.a_base[t] = a_base.detach()
        self.residual[t] = residual.detach()
        self.a_exe[t] = a_exe.detach()
        self.log_prob[t] = log_prob.detach()
        self.value[t] = value.detach()
        self.reward[t] = reward.detach()
        self.done[t] = done.detach().to(self.done.dtype)
        self.step += 1

    def finish(self, x_last: Tensor, next_value: Tensor, gamma: float, gae_lambda: float) -> None:
        """Close the rollout: `x_last`/`next_value` are the state and value after the last row."""
        if self.step != self.num_steps:
            raise RuntimeError(f"buffer holds {self.step} of {self.num_steps} steps")
        self.x_next[:-1] = self.x[1:]
        self.x_next[-1] = x_last.detach()
        self.dynamics_mask = 1.0 - self.done
        self.advantages, self.returns = compute_gae(
            self.reward, self.value, self.done, next_value.detach().to(self.device), gamma, gae_lambda
        )

    def reset(self) -> None:
        self.step = 0

    def minibatches(
        self, num_minibatches: int, generator: torch.Generator | None = None
    ) -> Iterator[Minibatch]:
        """One epoch in a random order over the (T, total_envs) rows of all ranks' buffers, flattened step
        by step; yields this buffer's rows of each minibatch. Every rank draws the order from an identically
        seeded generator, so the ranks' minibatches together are those of one buffer holding every env."""
        total = self.num_steps * self.total_envs
        size = total // num_minibatches
        order = torch.randperm(total, generator=generator)
        local = self.num_steps * self.num_envs
        flat = {
            "x": self.x.reshape(local, self.state_dim),
            "a_base": self.a_base.reshape(local, self.action_dim),
            "residual": self.residual.reshape(local, self.action_dim),
            "a_exe": self.a_exe.reshape(local, self.action_dim),
            "x_next": self.x_next.reshape(local, self.state_dim),
            "dynamics_mask": self.dynamics_mask.reshape(local),
            "log_prob": self.log_prob.reshape(local),
            "value": self.value.reshape(local),
            "advantages": self.advantages.reshape(local),
            "returns": self.returns.reshape(local),
        }
        for start in range(0, size * num_minibatches, size):
            rows = order[start : start + size]
            if self.num_envs != self.total_envs:
                step, env = rows // self.total_envs, rows % self.total_envs - self.env_offset
                mine = (env >= 0) & (env < self.num_envs)
                rows = step[mine] * self.num_envs + env[mine]
            rows = rows.to(self.device)
            yield Minibatch(**{name: tensor[rows] for name, tensor in flat.items()}, global_size=size)
