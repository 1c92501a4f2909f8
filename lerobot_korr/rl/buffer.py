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


class RolloutBuffer:
    """Stores x_t, a_base_t, the pre-scale residual sample, a_exe_t, log pi(residual), V(x_t), r_t, done_t.

    `x_next` and `dynamics_mask` (for the Koopman loss on (x_t, a_exe_t, x_{t+1})) are derived in `finish`
    from the next row, so they are only valid within an episode: where `done_t`, the next row is the first
    observation of a new episode and the transition is masked out.
    """

    def __init__(self, num_steps: int, num_envs: int, state_dim: int, action_dim: int) -> None:
        self.num_steps, self.num_envs = num_steps, num_envs
        self.state_dim, self.action_dim = state_dim, action_dim
        shape = (num_steps, num_envs)
        self.x = torch.zeros(*shape, state_dim)
        self.a_base = torch.zeros(*shape, action_dim)
        self.residual = torch.zeros(*shape, action_dim)
        self.a_exe = torch.zeros(*shape, action_dim)
        self.log_prob = torch.zeros(shape)
        self.value = torch.zeros(shape)
        self.reward = torch.zeros(shape)
        self.done = torch.zeros(shape)
        self.x_next = torch.zeros(*shape, state_dim)
        self.dynamics_mask = torch.zeros(shape)
        self.advantages = torch.zeros(shape)
        self.returns = torch.zeros(shape)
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
        self.x[t] = x.detach().cpu()
        self.a_base[t] = a_base.detach().cpu()
        self.residual[t] = residual.detach().cpu()
        self.a_exe[t] = a_exe.detach().cpu()
        self.log_prob[t] = log_prob.detach().cpu()
        self.value[t] = value.detach().cpu()
        self.reward[t] = reward.detach().cpu()
        self.done[t] = done.detach().cpu().to(self.done.dtype)
        self.step += 1

    def finish(self, x_last: Tensor, next_value: Tensor, gamma: float, gae_lambda: float) -> None:
        """Close the rollout: `x_last`/`next_value` are the state and value after the last row."""
        if self.step != self.num_steps:
            raise RuntimeError(f"buffer holds {self.step} of {self.num_steps} steps")
        self.x_next[:-1] = self.x[1:]
        self.x_next[-1] = x_last.detach().cpu()
        self.dynamics_mask = 1.0 - self.done
        self.advantages, self.returns = compute_gae(
            self.reward, self.value, self.done, next_value.detach().cpu(), gamma, gae_lambda
        )

    def reset(self) -> None:
        self.step = 0

    def minibatches(
        self, num_minibatches: int, generator: torch.Generator | None = None
    ) -> Iterator[Minibatch]:
        """One epoch over the flattened buffer in a random order."""
        total = self.num_steps * self.num_envs
        size = total // num_minibatches
        order = torch.randperm(total, generator=generator)
        flat = {
            "x": self.x.reshape(total, self.state_dim),
            "a_base": self.a_base.reshape(total, self.action_dim),
            "residual": self.residual.reshape(total, self.action_dim),
            "a_exe": self.a_exe.reshape(total, self.action_dim),
            "x_next": self.x_next.reshape(total, self.state_dim),
            "dynamics_mask": self.dynamics_mask.reshape(total),
            "log_prob": self.log_prob.reshape(total),
            "value": self.value.reshape(total),
            "advantages": self.advantages.reshape(total),
            "returns": self.returns.reshape(total),
        }
        for start in range(0, size * num_minibatches, size):
            rows = order[start : start + size]
            yield Minibatch(**{name: tensor[rows] for name, tensor in flat.items()})
