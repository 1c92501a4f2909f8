"""Optional reward normalization: rewards divided by a running std of the discounted return."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from lerobot_korr.rl.ppo import moments


class RunningMeanStd:
    """Streaming mean/variance (parallel algorithm of Chan et al.), float64 for long runs."""

    def __init__(self, epsilon: float = 1e-4) -> None:
        self.mean = torch.zeros((), dtype=torch.float64)
        self.var = torch.ones((), dtype=torch.float64)
        self.count = torch.tensor(epsilon, dtype=torch.float64)

    def update(self, batch: Tensor, sum_over_ranks: Callable[[Tensor], Tensor] = lambda m: m) -> None:
        """Add a batch; with `sum_over_ranks`, the batch is every rank's share together."""
        batch_count, batch_sum, batch_squares = sum_over_ranks(moments(batch))
        batch_mean = batch_sum / batch_count
        batch_var = (batch_squares / batch_count - batch_mean**2).clamp_min(0.0)
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        self.var = m2 / total
        self.count = total


class RewardNormalizer:
    """gymnasium's `NormalizeReward` for a batch of envs: r / sqrt(Var[G] + eps), G the discounted return
    tracked per env and reset at episode ends. With `enabled=False` rewards pass through unchanged.

    In a run over several processes each rank tracks its own envs' returns, and `sum_over_ranks` makes the
    statistics those of all envs, identical on every rank."""

    def __init__(
        self,
        num_envs: int,
        gamma: float,
        clip: float,
        enabled: bool,
        epsilon: float = 1e-8,
        sum_over_ranks: Callable[[Tensor], Tensor] = lambda m: m,
    ) -> None:
        self.enabled, self.gamma, self.clip, self.epsilon = enabled, gamma, clip, epsilon
        self.sum_over_ranks = sum_over_ranks
        self.returns = torch.zeros(num_envs, dtype=torch.float64)
        self.stats = RunningMeanStd()

    def __call__(self, reward: Tensor, done: Tensor) -> Tensor:
        if not self.enabled:
            return reward
        self.returns = self.returns * self.gamma + reward.to(torch.float64)
        self.stats.update(self.returns, self.sum_over_ranks)
        scaled = reward.to(torch.float64) / torch.sqrt(self.stats.var + self.epsilon)
        self.returns = torch.where(done.bool(), torch.zeros_like(self.returns), self.returns)
        return scaled.clamp(-self.clip, self.clip).to(reward.dtype)

    def reset_returns(self) -> None:
        """Forget the partial returns (the envs were all reset)."""
        self.returns.zero_()

    def state_dict(self) -> dict[str, Tensor]:
        return {
            "returns": self.returns.clone(),
            "mean": self.stats.mean.clone(),
            "var": self.stats.var.clone(),
            "count": self.stats.count.clone(),
        }

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        if state["returns"].shape != self.returns.shape:
            raise ValueError(
                f"reward normalizer state is for {state['returns'].shape[0]} envs, this run has "
                f"{self.returns.shape[0]}"
            )
        self.returns = state["returns"].clone()
        self.stats.mean, self.stats.var = state["mean"].clone(), state["var"].clone()
        self.stats.count = state["count"].clone()
